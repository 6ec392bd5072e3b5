"""surgkit bench images."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def bench_images_cmd(
    n_png: int = typer.Option(512, "--n-png", min=1, help="How many 128x128 PNG renders to generate and read."),
    n_jpeg: int = typer.Option(128, "--n-jpeg", min=1, help="How many 640x480 JPEG photographs (quality 90) to generate and read."),
    workers: int = typer.Option(2, "--workers", min=0, help="DataLoader worker processes of the second run (the first uses 0)."),
    repeats: int = typer.Option(2, "--repeats", min=1, help="Passes per way of reading; the best counts."),
    seed: int = typer.Option(0, "--seed", help="Seed of the generated pictures."),
    json_out: Optional[Path] = typer.Option(None, "--json-out", help="Write the results as JSON here (default: stdout)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing --json-out."),
) -> None:
    """Images/s of the torch image dataset through a DataLoader (0 and --workers workers) against
    cv2.imread of the same files, in one run, for 128x128 PNG and 640x480 JPEG."""
    from surgkit.bench.images import bench_images
    from surgkit.core.jsonio import write_json

    if json_out is not None and str(json_out) != "-":
        from surgkit.core.fileio import check_output

        check_output(json_out, force)  # refuse before the benchmark, not after it
    r = bench_images(n_png=n_png, n_jpeg=n_jpeg, workers=workers, repeats=repeats, seed=seed)
    write_json(r, json_out, force=force)
    if json_out is not None:
        for name, s in r["sets"].items():
            rates = ", ".join(f"{k[:-len('_images_per_s')]} {v:,.0f}/s" for k, v in s.items()
                              if k.startswith("loader_") and k.endswith("_images_per_s"))
            typer.echo(f"{name}: opencv {s['opencv_images_per_s']:,.0f}/s; {rates}")
