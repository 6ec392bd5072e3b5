"""surgkit synth camera."""
from __future__ import annotations

import json
from pathlib import Path

import typer



def camera(
    out: Path = typer.Option(..., "-o", "--out", help="Output surgkit HDF5 file (e.g. data/camera.h5)."),
    minutes: float = typer.Option(..., "--minutes", help="Total recorded duration in minutes (100 Hz; 170 min is about 1M frames)."),
    seed: int = typer.Option(0, "--seed", help="Random seed; fixes every episode, operator and split."),
    episode_seconds: float = typer.Option(60.0, "--episode-seconds", help="Length of each episode in seconds (>= 1)."),
    autocamera_fraction: float = typer.Option(0.7, "--autocamera-fraction",
                                              help="Share of the duration driven by the autocamera teacher; the rest is the joystick operator."),
    workers: int = typer.Option(1, "--workers", help="Processes simulating episodes in parallel (1 = in-process)."),
    tool_speed_scale: float = typer.Option(1.0, "--tool-speed-scale", help="Multiply every subject's peak tool speed (1 = the seed-000 set; the dVRK PSM2 bag's tools move about 2.2x as fast)."),
    tool_spread_scale: float = typer.Option(1.0, "--tool-spread-scale", help="Multiply the far end of every subject's tool separation range (1 = the seed-000 set, up to 10 cm; the dVRK PSM2 bag's tools are up to ~15 cm apart)."),
    one_arm_fraction: float = typer.Option(0.0, "--one-arm-fraction", help="Share of the episodes in which one tool is held still throughout and the other does every move (a one-arm recording with a still second tool)."),
    pause_free_fraction: float = typer.Option(0.0, "--pause-free-fraction", help="Share of the episodes with no joint pause: the tools are never both still long enough for the autocamera to zoom (one unbroken motion, as the dVRK PSM2 bag's)."),
    force: bool = typer.Option(False, "--force", help="Overwrite the output if it exists."),
) -> None:
    """Simulate seed 000's camera-control data: two tools, and an ECM driven by the autocamera or a joystick operator."""
    from surgkit.systems.camera.synth import generate

    summary = generate(out, minutes, seed, episode_seconds=episode_seconds,
                       autocamera_fraction=autocamera_fraction, force=force, workers=workers,
                       speed_scale=tool_speed_scale, one_arm_fraction=one_arm_fraction,
                       pause_free_fraction=pause_free_fraction,
                       spread_scale=tool_spread_scale)
    typer.echo(json.dumps(summary, indent=2))
