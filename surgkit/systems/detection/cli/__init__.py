"""The detection system's commands, mounted on the root CLI's groups (see surgkit.cli)."""
from __future__ import annotations

import typer

from surgkit.systems.detection.cli import baseline, calibrate, sim, synth, train


def register(groups: dict[str, typer.Typer]) -> None:
    """Mount ``synth conveyor``, ``train detector``, ``bench mean-box`` and the top-level ``calibrate`` (``groups["root"]`` is the
    root command)."""
    groups["synth"].command("conveyor")(synth.conveyor)
    groups["train"].command("detector")(train.detector_cmd)
    groups["bench"].command("mean-box")(baseline.mean_box_cmd)
    groups["root"].command("calibrate")(calibrate.calibrate_cmd)
    groups["sim"].command("conveyor")(sim.conveyor)  # the closed loop: detect, locate, pick, sort/stack/pack
