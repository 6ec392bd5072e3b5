"""surgkit bench video."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer



def bench_video_cmd(
    video: Path = typer.Argument(..., help="Video file to ingest (e.g. a JIGSAWS capture .avi)."),
    clip_frac: float = typer.Option(0.1, "--clip-frac", help="Length of the short clip, as a fraction of the video, for the peak-RSS comparison."),
    size: Optional[str] = typer.Option(None, "--size", help="Resize to WxH while ingesting (default: keep the size)."),
    json_out: Optional[Path] = typer.Option(None, "--json-out", help="Write the results as JSON here (default: stdout)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing --json-out."),
) -> None:
    """Video ingest frames/s against bare OpenCV decoding, and peak RSS of the full video vs a short clip."""
    from surgkit.bench.video import bench_video
    from surgkit.cli._common import write_json

    if json_out is not None and str(json_out) != "-":
        from surgkit.core.fileio import check_output

        check_output(json_out, force)  # refuse before the (long) benchmark, not after it
    r = bench_video(video, clip_frac=clip_frac, size=size)
    write_json(r, json_out, force=force)
    if json_out is not None:
        typer.echo(f"{r['frames']} frames: ingest {r['ingest_fps']:g} frames/s vs bare decode "
                   f"{r['bare_decode_fps']:g} frames/s ({r['ingest_vs_bare']:.3f}x); peak RSS full "
                   f"{r['rss']['full']['peak_rss_mb']:g} MB vs {r['rss']['clip']['frames']}-frame clip "
                   f"{r['rss']['clip']['peak_rss_mb']:g} MB (ratio {r['rss_ratio_full_vs_clip']:.2f})")
