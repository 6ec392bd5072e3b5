"""The cricothyrotomy system's commands, mounted on the root CLI's groups (see surgkit.cli)."""
from __future__ import annotations

import typer

from surgkit.systems.cricothyrotomy.cli import synth  # synth neck
from surgkit.systems.cricothyrotomy.cli import train_hnnet  # train hnnet
from surgkit.systems.cricothyrotomy.cli import train_reach  # train reach


def register(groups: dict[str, typer.Typer]) -> None:
    """Mount the system's commands (one line per command)."""
    groups["synth"].command("neck")(synth.neck)
    groups["train"].command("hnnet")(train_hnnet.hnnet_cmd)
    groups["train"].command("reach")(train_reach.reach_cmd)
