"""surgkit synth conveyor."""
from __future__ import annotations

import json
from pathlib import Path

import typer


def conveyor(
    out: Path = typer.Option(..., "-o", "--out", help="Output surgkit HDF5 file (e.g. data/conveyor.h5)."),
    seed: int = typer.Option(0, "--seed", help="Random seed; fixes every image and the 90/10 split."),
    images: int = typer.Option(1659, "--images", help="Number of 128x128 RGB-D images (the paper: 1,659)."),
    test_fraction: float = typer.Option(0.1, "--test-fraction", help="Share of images in the 'test' image split."),
    min_box_px: int = typer.Option(30, "--min-box-px",
                                   help="Smallest box side in px; objects seen smaller are taken off the belt."),
    force: bool = typer.Option(False, "--force", help="Overwrite the output if it exists."),
) -> None:
    """Render seed 004's conveyor images from the SCARA's camera: COCO boxes, occlusion, depth and K."""
    from surgkit.systems.detection.synth import generate

    summary = generate(out, images, seed, test_fraction=test_fraction, min_box_px=min_box_px, force=force)
    typer.echo(json.dumps(summary, indent=2))
