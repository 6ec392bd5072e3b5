"""The camera system's commands, mounted on the root CLI's groups (see surgkit.cli)."""
from __future__ import annotations

import typer

from surgkit.systems.camera.cli import bench, sim, synth, train


def register(groups: dict[str, typer.Typer]) -> None:
    """Mount ``train dense|gru|pick``, ``synth camera``, ``sim camera`` and ``bench latency``."""
    groups["train"].command("dense")(train.dense_cmd)
    groups["train"].command("gru")(train.gru_cmd)
    groups["train"].command("pick")(train.pick)
    groups["synth"].command("camera")(synth.camera)
    groups["sim"].command("camera")(sim.camera)
    groups["bench"].command("latency")(bench.latency_cmd)
