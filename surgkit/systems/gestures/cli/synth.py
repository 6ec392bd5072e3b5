"""surgkit synth suturing."""
from __future__ import annotations

from pathlib import Path

import typer



def synth_suturing(
    out: Path = typer.Option(..., "--out", "-o", help="Output surgkit HDF5 file."),
    users: int = typer.Option(4, "--users", min=1, help="Number of synthetic users (each with its own style)."),
    trials: int = typer.Option(2, "--trials", min=1, help="Trials per user."),
    stitches: int = typer.Option(5, "--stitches", min=1, help="Stitches per trial (one NP, TB, ST cycle each)."),
    seed: int = typer.Option(0, "--seed", help="Random seed; the same seed gives the same file."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing output file."),
) -> None:
    """30 Hz two-arm suturing kinematics with GRACE's gestures (NH, NP, TB, ST) and LOUO splits."""
    from surgkit.systems.gestures.synth import write

    s = write(out, users=users, trials=trials, seed=seed, stitches=stitches, force=force)
    typer.echo(f"wrote {s['path']}: {s['episodes']} episodes, {s['frames']} frames, {s['users']} users")
