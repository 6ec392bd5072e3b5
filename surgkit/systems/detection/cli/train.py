"""surgkit train detector."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer


def detector_cmd(
    ctx: typer.Context,
    data: Path = typer.Option(..., "--data", "-d", help="surgkit HDF5 file with boxes (synth conveyor, ingest images --labels voc|coco)."),
    out: Path = typer.Option(..., "--out", "-o", help="Run directory (model.pt, loss.csv, loss.png)."),
    config: Optional[Path] = typer.Option(None, "--config", help="TOML recipe with [train], [augment] and [model] tables (e.g. configs/detection/detector.toml); options given here override it."),
    sets: Optional[List[str]] = typer.Option(None, "--set", metavar="KEY=VALUE", help="Override one recipe value (repeatable), e.g. --set epochs=2 or --set augment.vflip=0; wins over the file and the options."),
    split: Optional[str] = typer.Option("train", "--split", help="Image split to train on (data split --by image; synth conveyor writes train/test); 'all' for every annotated image."),
    seed: int = typer.Option(0, "--seed", help="Seed of the initialisation, the validation hold-out and the batch order."),
    epochs: int = typer.Option(12, "--epochs", help="Passes over the training images: the run's budget (also the total on --resume)."),
    batch_size: int = typer.Option(8, "--batch-size", help="Images per step."),
    lr: float = typer.Option(2e-3, "--lr", help="Peak AdamW learning rate (warm-up, then cosine decay)."),
    ema: float = typer.Option(0.0, "--ema", min=0.0, max=0.999999, help="Keep an exponential moving average of the weights with this decay per step; 0 = the raw weights."),
    depth: bool = typer.Option(False, "--depth", help="Feed depth (m) as a 4th input channel (the file needs depth maps)."),
    threads: int = typer.Option(1, "--threads", help="torch CPU threads (1 is fastest when other jobs share the cores; 2 ran 1.45x faster alone on a 2-core machine)."),
    max_minutes: float = typer.Option(0.0, "--max-minutes", help="A safety net, not a budget (the budget is --epochs): if the next epoch would overrun this many minutes the run stops with its last checkpoint kept and fails with exit code 2; 0 = none."),
    device: str = typer.Option("cpu", "--device", help="Where the model and its batches live: cpu or cuda."),
    init_from: Optional[Path] = typer.Option(None, "--init-from", help="Start from this detector run's weights (e.g. pre-trained on the conveyor set); a new run (use --resume to continue one)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out exactly where it stopped."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing run in --out."),
) -> None:
    """Train seed 004's Faster R-CNN (torchvision, small backbone, 128 px) from scratch on a file's boxes."""
    import json

    from surgkit.core.config import from_cli
    from surgkit.core.progress import console
    from surgkit.systems.detection.data import AugmentConfig
    from surgkit.systems.detection.train import ModelRecipe, TrainConfig, train

    rec = from_cli(ctx, {"train": TrainConfig, "augment": AugmentConfig, "model": ModelRecipe}, config, sets)
    con = console()
    summary = train(data, out, cfg=TrainConfig(**rec["train"]), augment=AugmentConfig(**rec["augment"]),
                    model_config=ModelRecipe(**rec["model"]).to_config(), seed=seed,
                    split=None if split in (None, "all") else split, resume=resume, force=force,
                    init_from=init_from, log=lambda m: con.print(m, highlight=False))
    typer.echo(json.dumps(summary, indent=2))
