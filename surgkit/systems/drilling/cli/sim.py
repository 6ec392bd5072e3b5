"""surgkit sim drilling."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def drilling(
    controller: str = typer.Option("expert", "--controller", "-c", help="Drilling controller (see --list-controllers)."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Run directory of a learned controller."),
    shells: int = typer.Option(60, "--shells", help="Number of seeded test shells."),
    seed: int = typer.Option(0, "--seed", help="Seed of the test shells (and of the controller's own noise)."),
    shell: str = typer.Option("eggshell", "--shell", help="Kind of test shell: eggshell (pre-training) or finetune."),
    json_out: Optional[Path] = typer.Option(None, "--json-out", help="Write the report JSON here ('-' for stdout)."),
    video: Optional[Path] = typer.Option(None, "--video", help="Also write an mp4 (side view | overview) of the first shell's run."),
    video_size: str = typer.Option("320x240", "--video-size", help="Size of each view in the video, WIDTHxHEIGHT px."),
    still: Optional[Path] = typer.Option(None, "--still", help="With --video: PNG of the side view at that run's last tick."),
    record: Optional[Path] = typer.Option(None, "--record", help="Also write every run's streams (no images) to this surgkit file, for eval --metric jerk."),
    arm_error_um: float = typer.Option(0.0, "--arm-error-um", help="Amplitude of a low-precision arm's slow positioning error (um per axis; the encoders do not see it; 0 = an exact stage, the default). See docs/DRILLING.md."),
    force: bool = typer.Option(False, "--force", help="Overwrite existing outputs."),
    list_controllers: bool = typer.Option(False, "--list-controllers", help="List the drilling controllers and exit."),
) -> None:
    """Closed-loop drilling: a controller cuts a 3 mm window in N seeded shells; success, time, failures, jerk."""
    from surgkit.core.errors import SurgkitError
    from surgkit.systems.drilling.closed_loop import CONTROLLERS, simulate

    if list_controllers:
        for name, ref in sorted(CONTROLLERS.items()):
            typer.echo(f"{name:12s} {ref}")
        return
    if json_out is None:
        raise SurgkitError("missing --json-out FILE ('-' for stdout)", field="--json-out")
    if still is not None and video is None:
        raise SurgkitError("--still needs --video", field="--still")
    from surgkit.core.fileio import check_output
    from surgkit.core.jsonio import write_json
    from surgkit.core.parsing import parse_size
    from surgkit.core.progress import Bar

    for out in (json_out, video, still, record):
        if out is not None and str(out) != "-":
            check_output(out, force)
    size = parse_size(video_size, field="--video-size", min_px=16)
    from surgkit.systems.drilling.config import DrillConfig

    cfg = DrillConfig(arm_error_m=arm_error_um * 1e-6)
    bar = Bar(shells, f"sim drilling {controller}")
    try:
        r = simulate(controller, shells, seed, shell_kind=shell, checkpoint=checkpoint, video=video,
                     video_size=size, still=still, force=force, record=record, cfg=cfg,
                     progress=lambda _k, _n, run: bar.update(1, info=run["outcome"]))
    finally:
        bar.close()
    write_json(r, json_out, force=True)
    if str(json_out) != "-":
        lo, hi = r["success_ci95"]
        t = "n/a" if r["time_s"] is None else f"{r['time_s']:.1f} s"
        typer.echo(f"{controller} on {r['n']} {shell} shells: success {100 * r['success']:.1f} % "
                   f"[{100 * lo:.1f}, {100 * hi:.1f}], time {t}, jerk score {r['jerk_score'] if r['jerk_score'] is not None else float('nan'):.2f} mm/s^3, "
                   f"failures {r['failures']}, "
                   f"{r['wall_s_per_run']:.2f} s wall per run -> {json_out}")
