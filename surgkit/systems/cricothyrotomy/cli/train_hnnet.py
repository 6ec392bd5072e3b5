"""surgkit train hnnet."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer


def hnnet_cmd(
    ctx: typer.Context,
    data: Path = typer.Option(..., "--data", "-d", help="surgkit HDF5 file with one keypoint (synth neck)."),
    out: Path = typer.Option(..., "--out", "-o", help="Run directory (model.pt, loss.csv)."),
    config: Optional[Path] = typer.Option(None, "--config", help="TOML recipe with [train] and [model] tables (e.g. configs/cricothyrotomy/hnnet.toml); options given here override it."),
    sets: Optional[List[str]] = typer.Option(None, "--set", metavar="KEY=VALUE", help="Override one recipe value (repeatable), e.g. --set keypoint_steps=100."),
    split: Optional[str] = typer.Option("train", "--split", help="Image split to train on (synth neck writes train/test by subject); 'all' for every labelled image."),
    seed: int = typer.Option(0, "--seed", help="Seed of the initialisation and of every batch."),
    arch: str = typer.Option("hnnet", "--arch", help="hnnet (region proposal + keypoints on the crop) or whole (the single multi-stage net over the whole image)."),
    stages: int = typer.Option(4, "--stages", help="Multi-stage blocks: 3, 4 or 6 (HNNet^MS3/4/6)."),
    region_steps: int = typer.Option(600, "--region-steps", help="Optimiser steps of the region ensemble (the budget; also the total on --resume)."),
    keypoint_steps: int = typer.Option(1200, "--keypoint-steps", help="Optimiser steps of the keypoint ensemble (the budget; also the total on --resume)."),
    batch_size: int = typer.Option(8, "--batch-size", help="Images per step."),
    lr: float = typer.Option(2e-3, "--lr", help="Peak Adam learning rate (cosine decay per phase)."),
    threads: int = typer.Option(1, "--threads", help="torch CPU threads."),
    device: str = typer.Option("cpu", "--device", help="Where the model and its batches live: cpu or cuda."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out where it stopped."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing run in --out."),
) -> None:
    """Train seed 002's HNNet (region proposal ensemble, then the multi-stage keypoint ensemble) or the whole-image baseline."""
    import json

    from surgkit.core.config import from_cli
    from surgkit.core.progress import console
    from surgkit.systems.cricothyrotomy.train_hnnet import ModelRecipe, TrainConfig, train

    rec = from_cli(ctx, {"train": TrainConfig, "model": ModelRecipe}, config, sets)
    con = console()
    summary = train(data, out, cfg=TrainConfig(**rec["train"]), model_config=ModelRecipe(**rec["model"]).to_config(), seed=seed,
                    split=None if split in (None, "all") else split, resume=resume, force=force,
                    log=lambda m: con.print(m, highlight=False))
    typer.echo(json.dumps(summary, indent=2))
