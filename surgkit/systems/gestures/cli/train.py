"""surgkit train gesture."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer



def train_gesture(
    ctx: typer.Context,
    config: Optional[Path] = typer.Option(None, "--config", help="TOML recipe with a train and a model table (e.g. configs/gestures/grace.toml); options given here override it."),
    sets: Optional[List[str]] = typer.Option(None, "--set", metavar="KEY=VALUE", help="Override one recipe value (repeatable), e.g. --set epochs=5 or --set model.window=10; wins over the file and the options."),
    data: Path = typer.Option(..., "--data", "-d", help="surgkit HDF5 file with per-arm (GRACE) or JIGSAWS gesture labels."),
    out: Path = typer.Option(..., "--out", "-o", help="Run directory to write (gesture_run.json, <fold>/<arm>/model.pt)."),
    fold: Optional[str] = typer.Option(None, "--fold", help="Train one leave-one-user-out fold, e.g. louo:3. Default: every episode."),
    all_folds: bool = typer.Option(False, "--all-folds", help="Train every LOUO fold of the file."),
    arm: str = typer.Option("both", "--arm", help="left, right, both (one model per arm) or joint (one model over both arms; automatic for JIGSAWS labels)."),
    window: int = typer.Option(5, "--window", min=1, help="Window length in samples (paper: 5 at 30 Hz)."),
    standardise: bool = typer.Option(True, "--standardise/--no-standardise", help="z-score features with training statistics (stored in the checkpoint)."),
    relative: bool = typer.Option(True, "--relative/--absolute", help="Make tip positions relative to each window's first sample (paper)."),
    epochs: int = typer.Option(30, "--epochs", min=1, help="Maximum epochs (the paper early-stops with patience 200; CPU default 30)."),
    batch_size: int = typer.Option(512, "--batch-size", min=2, help="Windows per optimisation step."),
    lr_patience: int = typer.Option(3, "--lr-patience", min=1, help="Epochs without validation gain before halving lr (paper: 40)."),
    es_patience: int = typer.Option(8, "--es-patience", min=1, help="Epochs without validation gain before stopping (paper: 200)."),
    stride: int = typer.Option(2, "--stride", min=1, help="Step between training windows in frames."),
    fusion: str = typer.Option("joint", "--fusion", help="Fusion rule eval reports at the top level: joint (default) or max_conf (the paper's; both are always under variants)."),
    smooth_s: float = typer.Option(0.0, "--smooth-s", min=0.0, help="Causal EMA time constant on model probabilities, s (0 = none)."),
    threads: int = typer.Option(1, "--threads", min=1, help="torch CPU threads."),
    monitor: str = typer.Option("loss", "--monitor", help="Early stopping follows validation 'loss' (paper) or macro 'f1'."),
    device: str = typer.Option("cpu", "--device", help="Train on cpu or cuda."),
    model: str = typer.Option("lstm", "--model", help="lstm (GRACE's windowed per-arm LSTMs, the paper), mstcn (a multi-stage temporal convolutional network over whole trials) or gru (a GRU with MS-TCN refinement stages, MS-TCRNet style). Without --config a sequence model trains with its measured recipe, configs/gestures/<model>_online.toml (or _offline.toml with --offline)."),
    offline: bool = typer.Option(False, "--offline", help="Sequence models (mstcn, gru) only: see the whole trial (acausal). Default: causal, look-ahead zero (online)."),
    seed: int = typer.Option(0, "--seed", help="Random seed (weights, shuffling, dropout)."),
    resume: bool = typer.Option(False, "--resume", help="Continue an interrupted run in --out from its last finished epoch."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing run in --out."),
) -> None:
    """Train GRACE's per-arm gesture LSTMs (or one JIGSAWS model), optionally leave-one-user-out."""
    from dataclasses import asdict

    from surgkit.core.config import from_cli
    from surgkit.systems.gestures.recipe import ModelRecipe
    from surgkit.systems.gestures.train import TrainConfig, train

    from surgkit.core.config import explicit_options
    from surgkit.core.errors import SurgkitError
    from surgkit.systems.gestures import seqtrain as Q

    given = explicit_options(ctx)
    if model == "lstm":
        if "offline" in given:
            raise SurgkitError("--offline applies to sequence models (--model mstcn or gru)", field="--offline")
        rec = from_cli(ctx, {"train": TrainConfig, "model": ModelRecipe}, config, sets)
        man = train(data, out, fold=fold, all_folds=all_folds, tc=TrainConfig(**rec["train"]), seed=seed,
                    resume=resume, force=force, **asdict(ModelRecipe(**rec["model"])))
    else:
        lstm_only = [k for k in ("window", "standardise", "relative", "batch_size", "lr_patience", "es_patience",
                                 "stride", "monitor") if k in given]
        if lstm_only:
            raise SurgkitError(f"--{lstm_only[0].replace('_', '-')} applies to --model lstm only",
                               field=f"--{lstm_only[0].replace('_', '-')}")
        if model not in Q.MODELS:
            raise SurgkitError(f"unknown gesture model {model!r}; choose lstm or {', '.join(Q.MODELS)}",
                               field="--model")
        if config is None:  # the model's measured recipe (for mstcn these are also the dataclass defaults)
            from surgkit.core.config import recipe_path

            config = recipe_path(f"gestures/{model}_{'offline' if offline else 'online'}.toml")
        rec = from_cli(ctx, {"train": Q.SeqTrainConfig, "model": Q.SeqModelRecipe}, config, sets)
        man = train(data, out, fold=fold, all_folds=all_folds, seed=seed, resume=resume, force=force, model=model,
                    seq_recipe=Q.SeqModelRecipe(**rec["model"]), seq_tc=Q.SeqTrainConfig(**rec["train"]))
    for name, e in man["folds"].items():
        for key, s in e["summary"].items():
            if "final_train_loss" in s:
                typer.echo(f"{name}/{key}: {s['epochs']} epochs, train loss {s['final_train_loss']:.3f}, "
                           f"{s['n_trials']} trials, {s['train_seconds']:.1f} s")
                continue
            typer.echo(f"{name}/{key}: {s['epochs']} epochs (best {s['best_epoch']}), val loss {s['best_val_loss']:.3f}, "
                       f"val macro F1 {s['best_val_macro_f1']:.3f}, "
                       f"{s['train_windows_per_s']:.0f} windows/s, {s['train_seconds']:.1f} s")
    typer.echo(f"wrote {out / 'gesture_run.json'}")
