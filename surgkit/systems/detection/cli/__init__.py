"""The detection system's commands, mounted on the root CLI's groups (see surgkit.cli)."""
from __future__ import annotations

import typer

from surgkit.systems.detection.cli import calibrate, synth


def register(groups: dict[str, typer.Typer]) -> None:
    """Mount ``synth conveyor`` and ``calibrate`` (a top-level command when the root offers
    itself as ``groups["root"]``, else ``sim calibrate``)."""
    groups["synth"].command("conveyor")(synth.conveyor)
    root = groups.get("root")
    (root if root is not None else groups["sim"]).command("calibrate")(calibrate.calibrate_cmd)
