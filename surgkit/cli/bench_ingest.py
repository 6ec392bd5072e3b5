"""surgkit bench ingest."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


DEFAULT_DATA = Path("../shared/realdata/jigsaws")


def ingest_cmd(
    data_dir: Path = typer.Option(DEFAULT_DATA, "--data-dir", help="JIGSAWS root (holding Suturing/kinematics)."),
    json_out: Optional[Path] = typer.Option(None, "--json-out", help="Write the results as JSON to this file."),
    repeats: int = typer.Option(5, "--repeats", help="Timed runs of each measurement; medians are reported."),
    windows: int = typer.Option(2000, "--windows", help="Random windows read per run."),
    window: int = typer.Option(50, "--window", help="Window length in frames."),
    seed: int = typer.Option(0, "--seed", help="Seed for the random windows."),
    compression_level: Optional[int] = typer.Option(
        None, "--compression-level", help="gzip level passed to the reader (0 = uncompressed); default: the reader's."),
    profile: Optional[bool] = typer.Option(None, "--profile/--no-profile",
                                           help="Profile one ingest (default: only when it misses the 1.5x goal)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing --json-out."),
) -> None:
    """JIGSAWS ingest MB/s vs a bare pandas.read_csv, and HDF5 window reads vs in-memory numpy."""
    from rich.console import Console
    from rich.table import Table

    from surgkit.bench.ingest import run, table
    from surgkit.cli._common import console, write_json

    if not data_dir.exists():
        from surgkit.core.errors import SurgkitError

        raise SurgkitError("no such folder (give the JIGSAWS root with --data-dir)", path=data_dir, field="--data-dir")
    if json_out is not None and str(json_out) != "-":
        from surgkit.core.fileio import check_output

        check_output(json_out, force)  # refuse before the (long) benchmark, not after it
    console().print(f"[dim]benchmarking JIGSAWS Suturing ingest from {data_dir} ({repeats} repeats)…[/]")
    res = run(data_dir, repeats=repeats, windows=windows, window=window, seed=seed,
              compression_level=compression_level, profile=profile)
    t = Table(title=f"ingest: {res['files']} files, {res['input_mb']:.1f} MB text -> {res['output_mb']:.1f} MB HDF5 "
                    f"({res['frames']} frames); medians of {res['repeats']}", title_justify="left")
    for col in ("what", "throughput", "ratio"):
        t.add_column(col)
    for row in table(res):
        t.add_row(*row)
    Console(width=120).print(t)
    if "profile" in res:
        p = Table(title=f"where one ingest spends its time (cProfile, {res['profile']['profiled_total_s']:.2f} s "
                        f"profiled; bare parse {res['profile']['bare_read_csv_s']:.2f} s)", title_justify="left")
        for col in ("function", "calls", "cumulative_s", "self_s"):
            p.add_column(col)
        for r in res["profile"]["top"][:10]:
            p.add_row(r["function"], str(r["calls"]), f"{r['cumulative_s']:.3f}", f"{r['self_s']:.3f}")
        Console(width=160).print(p)
    if json_out is not None:
        write_json(res, json_out, force=force)
        typer.echo(f"wrote {json_out}")
