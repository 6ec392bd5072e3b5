"""The detection system's commands, mounted on the root CLI's groups (see surgkit.cli)."""
from __future__ import annotations

import typer

from surgkit.systems.detection.cli import calibrate, synth


def register(groups: dict[str, typer.Typer]) -> None:
    """Mount ``synth conveyor`` and the top-level ``calibrate`` (``groups["root"]`` is the root command)."""
    groups["synth"].command("conveyor")(synth.conveyor)
    groups["root"].command("calibrate")(calibrate.calibrate_cmd)
