"""surgkit train dense / gru."""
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
    from surgkit.systems.camera.train import TrainConfig, train

    p = ctx.params
    rec = from_cli(ctx, {"train": TrainConfig, "model": registry.get(model).Config}, p["config"], p["sets"])
    con = console()
    summary = train(model, p["data"], p["out"], seed=p["seed"], split=p["split"], cfg=TrainConfig(**rec["train"]),
                    resume=p["resume"], force=p["force"], model_config=rec["model"],
                    log=lambda m: con.print(m, highlight=False), init_from=p["init_from"])
    typer.echo(json.dumps(summary, indent=2))


def _command(model: str, doc: str):
    def cmd(
        ctx: typer.Context,
        config: Optional[Path] = typer.Option(None, "--config", help="TOML recipe with a train and a model table (e.g. configs/camera/gru_stage1.toml); options given here override it."),
        sets: Optional[List[str]] = typer.Option(None, "--set", metavar="KEY=VALUE", help="Override one recipe value (repeatable), e.g. --set epochs=2 or --set model.input_frame=camera_zone; wins over the file and the options."),
        data: Path = typer.Option(..., "--data", "-d", help="surgkit HDF5 file with psm1_tip_m, psm2_tip_m, ecm_tip_m."),
        split: Optional[str] = typer.Option(None, "--split", help="Training split name (its '...valid' partner validates). Default: train (dense) or gru/train (GRU), else a seeded split by episode."),
        out: Path = typer.Option(..., "--out", "-o", help="Run directory (model.pt, loss.csv, loss.png)."),
        seed: int = typer.Option(0, "--seed", help="Seed for initialisation, sampling and noise."),
        lr: float = typer.Option(1e-5, "--lr", help="Adam learning rate (paper: 1e-5)."),
        lr_final: float = typer.Option(0.0, "--lr-final", help="Decay the rate geometrically from --lr (epoch 1) to this (epoch --epochs); 0 keeps it constant."),
        epochs: int = typer.Option(1000, "--epochs", help="Most epochs (total, also on --resume); early stopping usually ends sooner."),
        batch_size: int = typer.Option(50, "--batch-size", help="Frames (dense) or 6 s segments (GRU) per step (paper: 50)."),
        patience: int = typer.Option(10, "--patience", help="Stop after this many epochs without a better validation loss."),
        normalize: bool = typer.Option(False, "--normalize", help="Standardise inputs (and dense targets) with training statistics; the paper did not."),
        resume: bool = typer.Option(False, "--resume", help="Continue the run in --out exactly where it stopped."),
        windows_per_epoch: int = typer.Option(0, "--windows-per-epoch", help="Training targets drawn at random per epoch (0: as many as training frames)."),
        valid_windows: int = typer.Option(100_000, "--valid-windows", help="Validation targets scored per epoch (a fixed seeded subset; 0: all)."),
        rollout_p: float = typer.Option(0.5, "--rollout-p", help="GRU: fraction of segments (from epoch 2) trained on the model's own free-running ECM history, labelled by the teacher (DAgger-style)."),
        rollout_batch_size: int = typer.Option(0, "--rollout-batch-size", min=0, help="GRU: segments per rollout batch (0: --batch-size). A closed loop runs row by row, so 64 segments cost about 1.3x what 16 do; expert-run fits the batch at once, a DAgger rollout is split into --batch-size fits."),
        rollout_leash_mm: float = typer.Option(3.0, "--rollout-leash-mm", help="GRU: the free-running ECM history is kept within this distance (mm) of the teacher's; a wider leash teaches recovery from larger errors."),
        rollout_label: str = typer.Option("gap", "--rollout-label", help="GRU: how free-running rows are labelled: 'gap' (the teacher's recorded step plus 10% of the gap back to its run) or 'expert' (what the autocamera would command from the model's own camera pose; autocamera episodes of a synth camera file only) or 'expert-run' (closed-loop: gradients through the model's own feedback, each 50-row chunk matched to the autocamera's run from the model's state)."),
        start_p: float = typer.Option(0.0, "--start-p", min=0.0, max=1.0, help="GRU: fraction of training segments that start at their episode's first frame, from the same cold, padded state the policies start in (uniform starts almost never train an episode's first second, whose errors a free run keeps); 0 = uniform."),
        rollout_weight: float = typer.Option(1.0, "--rollout-weight", help="GRU, expert-run: loss weight of the closed-loop batches."),
        active_weight: float = typer.Option(1.0, "--active-weight", help="GRU: loss weight of frames where the teacher re-aims or zooms (teacher_active); 1 = plain MSE."),
        select: str = typer.Option("loss", "--select", help="GRU: which validation score keeps an epoch (and counts --patience): 'loss' (the validation loss) or 'rollout' (the mean distance in mm of a free run over whole autocamera validation episodes to their recorded ECM: eval's rollout score, on validation episodes; a few seconds per epoch)."),
        select_from: int = typer.Option(1, "--select-from", min=1, help="The first epoch that may be kept; earlier epochs train and log their validation loss but are neither scored by --select nor kept (with --select rollout this skips their free runs)."),
        loss: str = typer.Option("mse", "--loss", help="'mse' (the paper's) or 'euclid' (mean distance per frame, what the scores report; a median-like fit that does not hedge uncertain zoom steps into a creep)."),
        ema: float = typer.Option(0.0, "--ema", min=0.0, max=0.999999, help="Validate and keep an exponential moving average of the weights with this decay per optimizer step (e.g. 0.999); 0 = the raw weights."),
        max_minutes: float = typer.Option(0.0, "--max-minutes", help="A safety net, not a budget (the budget is --epochs): if the next epoch would overrun this many minutes, the run stops with its last checkpoint kept (continue it with --resume) and fails with exit code 2, so the result never depends on the machine's speed; 0 = none."),
        threads: int = typer.Option(1, "--threads", help="torch CPU threads."),
        device: str = typer.Option("cpu", "--device", help="Where the model and its batches live: cpu or cuda."),
        input_frame: Optional[str] = typer.Option(None, "--input-frame", help="GRU: 'absolute' (rows as recorded, the paper's; the default) or 'camera_zone' (what the autocamera's rule reads: the tools' midpoint and the insertion in the endoscope's axes, the zone measure (the farther tool's radial fraction at the commanded camera the ECM history implies), the ECM's step and a stillness cue)."),
        out_axes: Optional[str] = typer.Option(None, "--out-axes", help="GRU: axes of the head's residual step: 'world' (default) or 'camera' (the endoscope axes the camera_zone frame uses, rotated back to the world)."),
        rollout_noise_mm: float = typer.Option(0.0, "--rollout-noise-mm", help="GRU, expert-run: std (mm) of white noise on the fed-back ECM history, like the recording's encoder noise (synth: 0.02)."),
        segment_len: int = typer.Option(600, "--segment-len", min=2, help="GRU: rows per training segment (6 s at 100 Hz), fed from a zero state; capped by the shortest episode."),
        tbptt: int = typer.Option(50, "--tbptt", min=1, help="GRU: rows per back-propagation chunk (state carried, gradients cut between chunks); also the closed-loop chunk of expert-run."),
        init_from: Optional[Path] = typer.Option(None, "--init-from", help="Fine-tune: start from this run's best weights, model options and normalisation (a new run; use --resume to continue one)."),
        force: bool = typer.Option(False, "--force", help="Overwrite an existing run in --out."),
    ) -> None:
        _train(model, ctx)

    cmd.__doc__ = doc
    return cmd


dense_cmd = (_command("dense", "Train seed 000's dense camera network (tools at t -> ECM at t)."))
gru_cmd = (_command("gru", "Train seed 000's GRU camera network (50x9 history -> ECM at t, residual)."))


def pick(
    runs: List[Path] = typer.Argument(..., help="GRU run directories (from 'surgkit train gru') that share a validation split."),
    data: Path = typer.Option(..., "--data", "-d", help="The HDF5 file the runs were trained on (their validation episodes are read from it)."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder to copy the kept run to (with pick.json, every run's score)."),
    json_out: Optional[Path] = typer.Option(None, "--json-out", help="Also write the scores and the pick as JSON here."),
    force: bool = typer.Option(False, "--force", help="Replace an existing --out folder or --json-out file."),
) -> None:
    """Keep the GRU run whose free run over the validation episodes stays closest to the recording.

    Each run drives the camera from its own outputs over every autocamera episode of its validation split
    (eval's rollout score, on validation data), and the lowest mean distance wins. Prints the scores as JSON.
    """
    import json

    from surgkit.core.fileio import check_output, write_text_atomic
    from surgkit.systems.camera.pick import pick_by_free_run

    if json_out is not None:
        check_output(json_out, force)
    rec = pick_by_free_run(runs, data, out, force=force)
    text = json.dumps(rec, indent=2)
    if json_out is not None:
        write_text_atomic(json_out, text + "\n", force=force)
    typer.echo(text)
