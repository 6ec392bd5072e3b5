"""surgkit sim conveyor."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def conveyor(
    checkpoint: str = typer.Option(..., "--checkpoint", help="Run directory of a trained detector, or 'oracle' "
                                                             "(ground-truth boxes, a reference)."),
    task: str = typer.Option("sort", "--task", help="sort (bins by class), stack (wheel, transformer, sensor) "
                                                   "or pack (a 3x4 tray, a row per class)."),
    objects: int = typer.Option(100, "--objects", help="Objects of the three classes to come down the belt."),
    seed: int = typer.Option(0, "--seed", help="Seed of the waves (objects, poses, colours, lighting)."),
    json_out: Optional[Path] = typer.Option(None, "--json-out", help="Write the report JSON here ('-' for stdout)."),
    video: Optional[Path] = typer.Option(None, "--video", help="Also write an mp4 (arm camera | overview) of the first wave."),
    still: Optional[Path] = typer.Option(None, "--still", help="PNG: the first look with its detections, and the "
                                                               "overview at the end of the first wave."),
    device: str = typer.Option("cpu", "--device", help="Where the detector runs: cpu or cuda."),
    distractors: int = typer.Option(1, "--distractors", help="Look-alikes per wave, at most (0..5)."),
    score_min: float = typer.Option(0.9, "--score-min", help="Detections below this score are dropped (the paper: 0.9)."),
    force: bool = typer.Option(False, "--force", help="Overwrite existing outputs."),
) -> None:
    """Closed loop on the conveyor: detect, locate (eq. 5, H^-1), IK, pick by suction, sort/stack/pack."""
    from surgkit.core.errors import SurgkitError

    if json_out is None:
        raise SurgkitError("missing --json-out FILE ('-' for stdout)", field="--json-out")
    if not 0.0 <= score_min <= 1.0:
        raise SurgkitError(f"--score-min must be in [0, 1], got {score_min}", field="--score-min")
    if not 0 <= distractors <= 5:
        raise SurgkitError(f"--distractors must be in 0..5, got {distractors}", field="--distractors")
    from surgkit.core.fileio import check_output
    from surgkit.core.jsonio import write_json
    from surgkit.core.progress import Bar
    from surgkit.systems.detection.closed_loop import simulate

    for out in (json_out, video, still):
        if out is not None and str(out) != "-":
            check_output(out, force)
    bar = Bar(objects, f"sim conveyor {task}")
    try:
        r = simulate(task, objects, seed, checkpoint, device=device, video=video, still=still, force=force,
                     distractors=distractors, score_min=score_min, progress=lambda n: bar.update(n))
    finally:
        bar.close()
    write_json(r, json_out, force=True)
    if str(json_out) != "-":
        def f(v, scale=1.0, unit=""):
            return "n/a" if v is None else f"{scale * v:.2f}{unit}"

        typer.echo(f"{task} with {r['detector']}: {r['n_objects']} objects, pick success {f(r['pick_success'], 100, ' %')}, "
                   f"sort accuracy {f(r['sort_accuracy'], 100, ' %')}, localisation median "
                   f"{f(r['localisation_error_mm']['median'], unit=' mm')}, {f(r['sim_s_per_pick'])} sim s and "
                   f"{f(r['wall_s_per_pick'])} wall s per pick -> {json_out}")
