"""surgkit ingest dvrk-bag / dvrk-csv / images."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer



def _print_episodes(out: Path, rows: list[dict]) -> None:
    for r in rows:
        counts = ", ".join(f"{t}={n}" for t, n in r["message_counts"].items())
        typer.echo(f"{r['id']}: {r['frames']} frames, {r['duration_s']:.2f} s at {r['rate_hz']:g} Hz "
                   f"({len(r['streams'])} streams; messages {counts})")
    typer.echo(f"wrote {out} ({len(rows)} episode{'s' if len(rows) != 1 else ''})")


def dvrk_bag(
    bags: List[Path] = typer.Argument(..., help="ROS1 .bag files or ROS2 bag folders; one episode each (id = file stem)."),
    out: Path = typer.Option(..., "-o", "--out", help="Output surgkit HDF5 file."),
    rate: float = typer.Option(100.0, "--rate", help="Uniform clock to resample every topic onto, in Hz."),
    topics: Optional[str] = typer.Option(None, "--topics", help="Comma-separated topics to read (default: every supported topic)."),
    allow_nan: bool = typer.Option(False, "--allow-nan", help="Drop messages containing NaN instead of refusing the bag."),
    max_gap: Optional[float] = typer.Option(None, "--max-gap", metavar="S", help="Refuse a recording with a gap of more than S seconds between two messages of a topic (gaps are listed in the episode's topics attribute either way)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing output file."),
) -> None:
    """Read dVRK bags (PoseStamped/TransformStamped, TwistStamped, JointState topics) onto one clock."""
    from surgkit.data.readers.dvrk_bag import ingest_bags

    rows = ingest_bags(bags, out, rate_hz=rate, topics=[topics] if topics else None, force=force,
                       allow_nan=allow_nan, max_gap_s=max_gap)
    _print_episodes(out, rows)


def dvrk_csv(
    files: List[Path] = typer.Argument(..., help="CSV exports named <recording>__<TOPIC>.csv (or folders of them); files of one recording form one episode."),
    out: Path = typer.Option(..., "-o", "--out", help="Output surgkit HDF5 file."),
    rate: float = typer.Option(100.0, "--rate", help="Uniform clock to resample every topic onto, in Hz."),
    arm: Optional[str] = typer.Option(None, "--arm", help="Arm (e.g. psm2) for files whose names carry none."),
    allow_nan: bool = typer.Option(False, "--allow-nan", help="Drop rows containing NaN instead of refusing the file."),
    max_gap: Optional[float] = typer.Option(None, "--max-gap", metavar="S", help="Refuse a recording with a gap of more than S seconds between two messages of a topic (gaps are listed in the episode's topics attribute either way)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing output file."),
) -> None:
    """Read CSV exports of dVRK topics, resampled exactly like dvrk-bag."""
    from surgkit.data.readers.dvrk_csv import ingest_csvs

    rows = ingest_csvs(files, out, rate_hz=rate, force=force, allow_nan=allow_nan, arm=arm, max_gap_s=max_gap)
    _print_episodes(out, rows)


def images(
    folder: Path = typer.Argument(..., help="Folder of images (jpg, png, bmp, tif, webp); one episode, frames in name order."),
    labels: str = typer.Option(..., "--labels", help="Label format: coco, voc, keypoints (CSV file,x,y,visible) or none."),
    out: Path = typer.Option(..., "-o", "--out", help="Output surgkit HDF5 file."),
    ann: Optional[Path] = typer.Option(None, "--ann", help="COCO JSON, VOC XML folder, or keypoint CSV (defaults: FOLDER/annotations.json, XMLs beside the images or in ../Annotations, FOLDER/keypoints.csv)."),
    depth_dir: Optional[Path] = typer.Option(None, "--depth-dir", help="Folder of depth maps matched by file stem: 16-bit PNG in mm or .npy in m."),
    size: Optional[str] = typer.Option(None, "--size", help="Resize every image to WxH and store it as PNG (boxes and keypoints scaled); default keeps each file's bytes and size."),
    classes: Optional[str] = typer.Option(None, "--classes", help="Comma-separated class names; any other class is an error (default: classes as found)."),
    episode: str = typer.Option("images", "--episode", help="Episode id."),
    allow_nan: bool = typer.Option(False, "--allow-nan", help="Accept NaN keypoints (unlabelled) and non-finite depth (stored as 0)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing output file."),
) -> None:
    """Read a labelled image folder with boxes or keypoints and optional depth; JPEG/PNG files are stored byte-identical, image by image."""
    from surgkit.data.readers.images import ingest_images

    cls = [c.strip() for c in classes.split(",") if c.strip()] if classes else None
    r = ingest_images(folder, out, labels, force=force, ann=ann, depth_dir=depth_dir, size=size,
                      classes=cls, episode_id=episode, allow_nan=allow_nan)
    h, w = r["stored_hw"]
    extra = f", {r['keypoints_labelled']} labelled keypoints" if r["keypoints_labelled"] else ""
    sizes = f"at {w}x{h}" if r["sizes"] == 1 else f"at their own sizes ({r['sizes']} sizes, up to {w}x{h})"
    enc = ", ".join(f"{n} {k}" for k, n in r["encodings"].items())
    typer.echo(f"{r['id']}: {r['images']} images ({enc}) stored {sizes}, {r['boxes']} boxes, "
               f"classes {r['classes']}{extra}{', with depth' if r['depth'] else ''}")
    typer.echo(f"wrote {out}")
