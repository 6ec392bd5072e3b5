"""surgkit sim camera."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer


def camera(
    controller: Optional[str] = typer.Option(None, "--controller", "-c", help="Controller name (see --list-controllers)."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Run directory or model.pt for learned controllers (dense, gru)."),
    data: Optional[Path] = typer.Option(None, "--data", help="surgkit HDF5 file whose episodes give the tool motion to replay."),
    episode: Optional[List[str]] = typer.Option(None, "--episode", help="Episode id to run (repeatable); default: every episode."),
    split: Optional[str] = typer.Option(None, "--split", help="Run the episodes of this split (e.g. test, louo:3/test)."),
    seconds: Optional[float] = typer.Option(None, "--seconds", help="Replay only the first S seconds of each episode."),
    scope: float = typer.Option(0.0, "--scope", help="Endoscope angle in degrees: 0 (straight), 30 (down) or -30 (up)."),
    json_out: Optional[Path] = typer.Option(None, "--json-out", help="Write the figures JSON here ('-' for stdout)."),
    video: Optional[Path] = typer.Option(None, "--video", help="Also write an mp4 (endoscope view | overview) of the first episode."),
    video_size: str = typer.Option("320x240", "--video-size", help="Size of each view in the video, WIDTHxHEIGHT px."),
    still: Optional[Path] = typer.Option(None, "--still", help="With --video: PNG of the endoscope view at the episode's middle tick."),
    actuation: str = typer.Option("position", "--actuation", help="ECM joints: 'position' servos stepped by physics, or 'qpos' set directly."),
    one_arm: str = typer.Option("hold", "--one-arm", help="Second tool for one-arm recordings: 'hold' (still) or 'mirror'."),
    gru_history: Optional[str] = typer.Option(None, "--gru-history", help="What the gru controller reads as the ECM's last tip: 'setpoint' (default; the tip of its last command) or 'measured' (the servoed tip, which lags)."),
    ecm_json: Optional[Path] = typer.Option(None, "--ecm-json", help="ECM kinematics in the saw ECM.json format (modified DH); default: the packaged Classic ECM table."),
    seed: int = typer.Option(0, "--seed", help="Seed for any randomness in controllers (every episode starts from it)."),
    workers: int = typer.Option(1, "--workers", min=1, help="Processes that run episodes in parallel; the JSON equals one worker's apart from timings."),
    force: bool = typer.Option(False, "--force", help="Overwrite existing outputs."),
    list_controllers: bool = typer.Option(False, "--list-controllers", help="List the controllers and exit."),
) -> None:
    """Closed-loop camera check: replay tool motion, let a controller drive the ECM, score the view."""
    from surgkit.core.errors import SurgkitError

    if list_controllers:
        from surgkit.systems.camera.closed_loop import list_controllers as _list

        for name, desc in _list():
            typer.echo(f"{name:12s} {desc}")
        return
    if controller is None:
        raise SurgkitError("missing --controller (see --list-controllers)", field="--controller")
    if data is None:
        raise SurgkitError("missing --data FILE", field="--data")
    if json_out is None:
        raise SurgkitError("missing --json-out FILE ('-' for stdout)", field="--json-out")
    options = {}
    if gru_history is not None:
        if controller != "gru":
            raise SurgkitError("--gru-history is for --controller gru", field="--gru-history")
        options["history"] = gru_history
    if still is not None and video is None:
        raise SurgkitError("--still needs --video", field="--still")
    from surgkit.core.fileio import check_output
    from surgkit.core.parsing import parse_size

    for out in (json_out, video, still):
        if out is not None and str(out) != "-":
            check_output(out, force)
    size = parse_size(video_size, field="--video-size", min_px=16)
    if ecm_json is not None:
        from surgkit.sim.ecm import read_saw_json

        read_saw_json(ecm_json)  # a damaged file stops here, before any episode is read

    from surgkit.systems.camera.closed_loop import run_camera_check
    from surgkit.sim.config import SceneConfig
    from surgkit.core.jsonio import write_json

    scene = SceneConfig(actuation=actuation, one_arm=one_arm, ecm_json=None if ecm_json is None else str(ecm_json))
    result = run_camera_check(controller, data, checkpoint=checkpoint, episodes=episode, split=split,
                              seconds=seconds, scope_deg=scope, cfg=scene,
                              video=video, video_size=size, still=still, force=force, seed=seed,
                              workers=workers, options=options)
    write_json(result, json_out, force=True)
    if str(json_out) != "-":
        r = result
        typer.echo(
            f"{controller}: {r['n_episodes']} episodes, {r['frames']} frames, "
            f"any tool in view {_f(r['frac_any_tool_in_view'], '.1f', 100)}%, "
            f"both {_f(r['frac_both_tools_in_view'], '.1f', 100)}%, blind {r['blind_frames']}, "
            f"path {_f(r['ecm_path_m'], '.3f')} m, jerk {_f(r['ecm_jerk'], '.3g')} m^2/s^6, "
            f"offset {_f(r['mean_tool_offset_px'], '.1f')} px, zoom {_f(r['zoom_m']['mean'], '.0f', 1000)} mm, "
            f"{_f(r['ticks_per_s'], '.0f')} ticks/s ({_f(r['realtime_factor'], '.1f')}x real time) -> {json_out}")


def _f(v, spec: str, scale: float = 1.0) -> str:
    return "n/a" if v is None else format(v * scale, spec)
