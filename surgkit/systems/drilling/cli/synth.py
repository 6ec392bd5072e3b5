"""surgkit synth drilling."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer


def drilling(
    out: Path = typer.Option(..., "-o", "--out", help="Output surgkit HDF5 file (e.g. data/drilling.h5)."),
    seed: int = typer.Option(0, "--seed", help="Random seed; fixes every shell, the expert's noise and the images."),
    demos: Optional[int] = typer.Option(None, "--demos",
                                        help="Number of demonstrations (default 110, or 10 with --finetune)."),
    finetune: bool = typer.Option(False, "--finetune",
                                  help="Demonstrations on the fine-tuning shell (other colour, material, thickness)."),
    force: bool = typer.Option(False, "--force", help="Overwrite the output if it exists."),
) -> None:
    """Seed 003's scripted expert cutting a 3 mm window: side images (64x64 PNG) and actions a = (u, v, w)."""
    from surgkit.core.progress import Bar
    from surgkit.systems.drilling.synth import generate

    n = demos if demos is not None else (10 if finetune else 110)
    bar = Bar(n, "demonstrations")
    try:
        summary = generate(out, n, seed, finetune=finetune, force=force, progress=lambda _k, _n: bar.update(1))
    finally:
        bar.close()
    typer.echo(json.dumps(summary, indent=2))
