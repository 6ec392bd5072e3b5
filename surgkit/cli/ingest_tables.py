"""surgkit ingest grace / jigsaws / csv (see docs/INGEST.md)."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer


_OUT = typer.Option(..., "-o", "--out", help="Output surgkit HDF5 file.")
_FORCE = typer.Option(False, "--force", help="Overwrite an existing output file.")
_NAN = typer.Option(False, "--allow-nan", help="Keep NaN/empty numeric cells (and empty label cells as unlabelled) "
                                                 "instead of refusing the file.")
_LEVEL = typer.Option(None, "--compression-level", min=0, max=9,
                      help="gzip level of the HDF5 datasets, 0-9 (default 0: uncompressed, fastest; see docs/INGEST.md).")
_JSON = typer.Option(False, "--json", help="Print the summary as JSON on stdout instead of text.")


def _report(summary: dict, as_json: bool) -> None:
    import sys

    from surgkit.cli._common import write_json

    for w in summary.get("warnings", []):
        print(f"warning: {w}", file=sys.stderr)
    if as_json:
        write_json(summary, None)
        return
    eps = summary["episodes"]
    frames = sum(e["frames"] for e in eps)
    typer.echo(f"wrote {summary['out']}: {len(eps)} episodes, {frames} frames")
    for e in eps:
        counts = "; ".join(f"{name} " + " ".join(f"{k}={v}" for k, v in c.items() if v)
                           for name, c in e["label_counts"].items())
        typer.echo(f"  {e['id']}: {e['frames']} frames" + (f"  [{counts}]" if counts else ""))


def _level(kw: dict, level: Optional[int]) -> dict:
    if level is not None:
        kw["compression_level"] = level
    return kw


def grace_cmd(
    files: List[Path] = typer.Argument(..., help="GRACE CSV files (userU_T.csv), or folders of them."),
    out: Path = _OUT,
    force: bool = _FORCE,
    allow_nan: bool = _NAN,
    compression_level: Optional[int] = _LEVEL,
    as_json: bool = _JSON,
) -> None:
    """GRACE dVRK suturing CSVs (36 columns, per-arm gestures): one episode per file."""
    from surgkit.data.readers.grace import ingest_grace

    _report(ingest_grace(files, out, **_level({"force": force, "allow_nan": allow_nan}, compression_level)), as_json)


def jigsaws_cmd(
    root: Path = typer.Argument(..., help="JIGSAWS folder: the root, a task folder, or a flat folder like other_tasks/."),
    out: Path = _OUT,
    task: str = typer.Option("Suturing", "--task", help="Task: Suturing, Knot_Tying or Needle_Passing."),
    trial: Optional[List[str]] = typer.Option(None, "--trial", help="Only this trial (B001 or Suturing_B001); repeatable."),
    labelled_only: bool = typer.Option(False, "--labelled-only", help="Skip trials without a transcription."),
    video: Optional[Path] = typer.Option(None, "--video", help="Folder of endoscope videos: <trial>_capture1.avi -> images/left, _capture2.avi -> images/right (docs/VIDEO.md)."),
    force: bool = _FORCE,
    allow_nan: bool = _NAN,
    compression_level: Optional[int] = _LEVEL,
    as_json: bool = _JSON,
) -> None:
    """JIGSAWS kinematics (76 columns) + transcriptions (G1-G15) + meta file (skill, GRS)."""
    from surgkit.data.readers.jigsaws import ingest_jigsaws

    kw = {"task": task, "force": force, "allow_nan": allow_nan, "trials": trial, "labelled_only": labelled_only,
          "video_dir": video}
    _report(ingest_jigsaws(root, out, **_level(kw, compression_level)), as_json)


def csv_cmd(
    files: List[Path] = typer.Argument(..., help="CSV files; each becomes one episode (unless the map splits them)."),
    map_file: Path = typer.Option(..., "--map", help="TOML mapping of columns to streams, time and labels."),
    out: Path = _OUT,
    force: bool = _FORCE,
    allow_nan: bool = _NAN,
    compression_level: Optional[int] = _LEVEL,
    as_json: bool = _JSON,
) -> None:
    """Any CSV, with a TOML map from columns to streams (with units), time and labels."""
    from surgkit.data.readers.csvmap import ingest_csv

    _report(ingest_csv(files, map_file, out, **_level({"force": force, "allow_nan": allow_nan}, compression_level)),
            as_json)
