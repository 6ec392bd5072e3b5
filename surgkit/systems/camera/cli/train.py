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
        ecm_noise_p: float = typer.Option(0.0, "--ecm-noise-p", help="GRU: fraction of segments trained on a perturbed ECM history (closed-loop stability)."),
        ecm_noise_mm: float = typer.Option(0.5, "--ecm-noise-mm", help="GRU: std (mm) of the slow ECM-history perturbation."),
        rollout_p: float = typer.Option(0.5, "--rollout-p", help="GRU: fraction of batches (from epoch 2) trained on the model's own free-running ECM history, labelled by the teacher (DAgger-style)."),
        rollout_leash_mm: float = typer.Option(3.0, "--rollout-leash-mm", help="GRU: the free-running ECM history is kept within this distance (mm) of the teacher's; a wider leash teaches recovery from larger errors."),
        rollout_label: str = typer.Option("gap", "--rollout-label", help="GRU: how free-running rows are labelled: 'gap' (the teacher's recorded step plus 10% of the gap back to its run) or 'expert' (what the autocamera would command from the model's own camera pose; autocamera episodes of a synth camera file only) or 'expert-run' (closed-loop: gradients through the model's own feedback, each 50-row chunk matched to the autocamera's run from the model's state)."),
        rollout_kicks: float = typer.Option(0.0, "--rollout-kicks", min=0.0, help="GRU, expert: mean number of spurious zoom kicks (3-15 ticks at 0.2-1 mm/tick along the scope) injected into each free-running segment, so the labels teach the net to stop a zoom the teacher would not make; 0 = none."),
        restart_p: float = typer.Option(0.0, "--restart-p", min=0.0, max=1.0, help="GRU: fraction of teacher-forced autocamera segments replaced by the autocamera's own run on the same tool motion from a camera moved along the scope (zooms that start and stop at depths the recording never visited); 0 = none."),
        restart_mm: float = typer.Option(20.0, "--restart-mm", min=0.0, help="GRU: largest move (mm) along the scope for --restart-p, drawn uniformly in +/- this."),
        start_p: float = typer.Option(0.0, "--start-p", min=0.0, max=1.0, help="GRU: fraction of training segments that start at their episode's first frame, from the same cold, padded state the policies start in (uniform starts almost never train an episode's first second, whose errors a free run keeps); 0 = uniform."),
        warp_p: float = typer.Option(0.0, "--warp-p", min=0.0, max=1.0, help="GRU: fraction of teacher-forced segments replaced by autocamera tool motion played twice as fast, with the autocamera re-run on it (real tools move faster than the synthetic ones); 0 = none."),
        rollout_weight: float = typer.Option(1.0, "--rollout-weight", help="GRU, expert-run: loss weight of the closed-loop batches."),
        decision_weight: float = typer.Option(1.0, "--decision-weight", help="GRU: loss weight of frames where the teacher's zoom starts, stops or reverses (from ecm_cmd_m), where copying the ECM history is wrong; 1 = no special weight (they keep --active-weight or 1)."),
        active_weight: float = typer.Option(1.0, "--active-weight", help="GRU: loss weight of frames where the teacher re-aims or zooms (teacher_active); 1 = plain MSE."),
        expert_weights: str = typer.Option("recording", "--expert-weights", help="GRU, --rollout-label expert: which free-running rows get --active-weight: 'recording' (the recording's active frames) or 'label' (the rows where the autocamera would re-aim or zoom from the model's own camera, which is what those labels teach) or 'zoom' (only the zoom decisions: rows where the autocamera would zoom from the model's camera, or where the model's own history is zooming)."),
        select: str = typer.Option("loss", "--select", help="GRU: which validation score keeps an epoch (and counts --patience): 'loss' (the validation loss) or 'rollout' (the mean distance in mm of a free run over whole autocamera validation episodes to their recorded ECM: eval's rollout score, on validation episodes; a few seconds per epoch)."),
        select_episodes: int = typer.Option(0, "--select-episodes", min=0, help="GRU, --select rollout: most autocamera validation episodes run free per epoch (0: all)."),
        loss_frame: str = typer.Option("tip", "--loss-frame", help="GRU: where the training loss judges an error: 'tip' (at the ECM tip, as the scores do) or 'tools' (its lateral part magnified by insertion-to-tools lever arm, up to 10x: how far the image centre moves where the tools are, which is what the autocamera's zone test reads). Reported losses stay in tip units."),
        loss: str = typer.Option("mse", "--loss", help="'mse' (the paper's) or 'euclid' (mean distance per frame, what the scores report; a median-like fit that does not hedge uncertain zoom steps into a creep)."),
        ema: float = typer.Option(0.0, "--ema", min=0.0, max=0.999999, help="Validate and keep an exponential moving average of the weights with this decay per optimizer step (e.g. 0.999); 0 = the raw weights."),
        max_minutes: float = typer.Option(0.0, "--max-minutes", help="Wall-clock budget: stop (checkpoint kept, resumable) before an epoch that would overrun it; 0 = none."),
        threads: int = typer.Option(1, "--threads", help="torch CPU threads."),
        input_frame: Optional[str] = typer.Option(None, "--input-frame", help="GRU: 'absolute' (rows as recorded, the paper's), 'camera' (tools relative to the ECM + the ECM's last step, world axes) 'camera_axes' (the same in the endoscope's own axes), 'camera_ins' (midpoint, half-separation and insertion in those axes) 'camera_image' (the tools' image-plane offsets, midpoint depth, the faster tool's speed and the ECM's step), 'camera_still' (camera_axes with the ECM's step along the scope replaced by a stillness cue: the larger tool distance from its 10-tick running mean, in mm), 'camera_cue' (camera_axes with the two tools' depths folded into their mean depth to make room for that stillness cue, keeping the ECM's full step), 'camera_anchor' (camera_cue with the cue measured as the autocamera's stationarity test does: the larger tool distance from where that tool came to rest, its anchor moving when the tool strays over 1 mm; the 0.3 s count is left to the GRU), or 'camera_zone' (what the autocamera's rule reads: the tools' midpoint, the insertion, the zone measure (the farther tool's radial fraction at the commanded camera the ECM history implies), the ECM's step and camera_cue's stillness cue)."),
        out_axes: Optional[str] = typer.Option(None, "--out-axes", help="GRU: axes of the head's residual step: 'world' (default) or 'camera' (the endoscope axes the camera_* input frames use, rotated back to the world)."),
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
    from surgkit.systems.camera.train import pick_by_free_run

    if json_out is not None:
        check_output(json_out, force)
    rec = pick_by_free_run(runs, data, out, force=force)
    text = json.dumps(rec, indent=2)
    if json_out is not None:
        write_text_atomic(json_out, text + "\n", force=force)
    typer.echo(text)
