"""surgkit train heco / vae."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer


def _train(model: str, ctx: typer.Context) -> None:
    """Train ``model`` with the recipe of ``--config``, the options given and ``--set`` (surgkit.core.config)."""
    import json

    from surgkit.core.config import from_cli
    from surgkit.core.progress import console
    from surgkit.models import registry
    from surgkit.systems.drilling.train import TrainConfig, train

    p = ctx.params
    rec = from_cli(ctx, {"train": TrainConfig, "model": registry.get(model).Config}, p["config"], p["sets"])
    con = console()
    summary = train(model, p["data"], p["out"], cfg=TrainConfig(**rec["train"]), model_config=rec["model"],
                    seed=p["seed"], init_from=p["init_from"], resume=p["resume"], force=p["force"],
                    log=lambda m: con.print(m, highlight=False))
    typer.echo(json.dumps(summary, indent=2))


def _command(model: str, doc: str):
    def cmd(
        ctx: typer.Context,
        config: Optional[Path] = typer.Option(None, "--config", help=f"TOML recipe with a train and a model table (e.g. configs/drilling/{model}.toml); options given here override it."),
        sets: Optional[List[str]] = typer.Option(None, "--set", metavar="KEY=VALUE", help="Override one recipe value (repeatable), e.g. --set steps=10."),
        data: Path = typer.Option(..., "--data", "-d", help="Drilling demonstrations (surgkit synth drilling)."),
        out: Path = typer.Option(..., "--out", "-o", help="Run directory (model.pt, loss.csv, loss.png)."),
        seed: int = typer.Option(0, "--seed", help="Seed for initialisation and sampling."),
        steps: int = typer.Option(2000, "--steps", help="Optimiser steps in all (the budget; also on --resume)."),
        lr: float = typer.Option(2e-4, "--lr", help="Adam learning rate (seed 003: 2e-4)."),
        image_batch: int = typer.Option(32, "--image-batch", help="Frames encoded with gradients per step."),
        period: int = typer.Option(0, "--period", help="HECO: period T in ticks; 0 takes it from the demonstrations."),
        threads: int = typer.Option(1, "--threads", help="torch CPU threads."),
        device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
        init_from: Optional[Path] = typer.Option(None, "--init-from", help="Fine-tune: start from this run's weights, normalisation and period (a new run)."),
        resume: bool = typer.Option(False, "--resume", help="Continue the run in --out exactly where it stopped."),
        force: bool = typer.Option(False, "--force", help="Overwrite an existing run in --out."),
    ) -> None:
        _train(model, ctx)

    cmd.__doc__ = doc
    return cmd


heco_cmd = _command("heco", "Train seed 003's HECO (encoder, eq. 8 LSTM, decoder, a^q/a^p heads) on drilling demonstrations.")
vae_cmd = _command("vae", "Train seed 003's VAE baseline (encoder, FC action head, decoder; no periodic model).")
