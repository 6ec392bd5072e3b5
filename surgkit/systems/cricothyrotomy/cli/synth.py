"""surgkit synth neck."""
from __future__ import annotations

import json
from pathlib import Path

import typer


def neck(
    out: Path = typer.Option(..., "-o", "--out", help="Output surgkit HDF5 file (e.g. data/neck.h5)."),
    seed: int = typer.Option(0, "--seed", help="Random seed; fixes every subject, image and the split by subject."),
    subjects: int = typer.Option(8, "--subjects", help="Number of subjects (the paper: 13); at least 2."),
    images: int = typer.Option(600, "--images", help="Number of 216x144 RGB-D images, shared among the subjects."),
    test_fraction: float = typer.Option(0.25, "--test-fraction", help="Share of subjects in the 'test' image split."),
    force: bool = typer.Option(False, "--force", help="Overwrite the output if it exists."),
) -> None:
    """Render seed 002's neck images (supine subject, CTM pixel, visibility 0/1/2, depth, exact K, CTM in 3D)."""
    from surgkit.systems.cricothyrotomy.synth_neck import generate

    summary = generate(out, n_images=images, n_subjects=subjects, seed=seed, test_fraction=test_fraction, force=force)
    typer.echo(json.dumps(summary, indent=2))
