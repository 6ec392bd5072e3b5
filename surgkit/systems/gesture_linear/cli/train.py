"""surgkit train gesture-linear."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer


def train_gesture_linear(
    ctx: typer.Context,
    config: Optional[Path] = typer.Option(None, "--config", help="TOML recipe with a train table (e.g. configs/gesture_linear/grace.toml); options given here override it."),
    sets: Optional[List[str]] = typer.Option(None, "--set", metavar="KEY=VALUE", help="Override one recipe value (repeatable), e.g. --set l2=0.01; wins over the file and the options."),
    data: Path = typer.Option(..., "--data", "-d", help="surgkit HDF5 file with per-arm (GRACE) or JIGSAWS gesture labels."),
    out: Path = typer.Option(..., "--out", "-o", help="Run directory to write (gesture_linear_run.json, <arm>/model.pt)."),
    split: Optional[str] = typer.Option(None, "--split", help="Training split, e.g. louo:3 (the fold's training users). Default: every episode."),
    arm: str = typer.Option("both", "--arm", help="both (every labelled arm), right or left."),
    window: int = typer.Option(1, "--window", min=1, help="Frames per input (1: per-frame)."),
    relative: bool = typer.Option(True, "--relative/--absolute", help="Tip positions relative to the window's first frame (GRACE's choice)."),
    l2: float = typer.Option(1e-3, "--l2", min=0.0, help="L2 penalty on the weights."),
    balanced: bool = typer.Option(True, "--balanced/--unbalanced", help="Weight classes by inverse frequency (macro F1 counts every class equally)."),
    max_iter: int = typer.Option(300, "--max-iter", min=1, help="L-BFGS iterations."),
    threads: int = typer.Option(1, "--threads", min=1, help="torch CPU threads."),
    seed: int = typer.Option(0, "--seed", help="Seed of the initial weights."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing run in --out."),
) -> None:
    """Train a per-frame linear (softmax) gesture classifier per arm: a baseline for GRACE's LSTMs."""
    from surgkit.core.config import from_cli
    from surgkit.systems.gesture_linear.train import MANIFEST, TrainConfig, train

    tc = TrainConfig(**from_cli(ctx, {"train": TrainConfig}, config, sets)["train"])
    man = train(data, out, split=split, arm=arm, tc=tc, seed=seed, device=device, force=force)
    for key, s in man["summary"].items():
        typer.echo(f"{key}: {s['frames']} frames, train loss {s['train_loss']:.3f}, "
                   f"majority class {s['majority_class']}, {s['train_seconds']:.1f} s")
    typer.echo(f"wrote {out / MANIFEST}")
