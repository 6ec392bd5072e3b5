"""The drilling system's commands, mounted on the root CLI's groups (see surgkit.cli)."""
from __future__ import annotations

import typer

from surgkit.systems.drilling.cli import sim, synth


def register(groups: dict[str, typer.Typer]) -> None:
    """Mount ``synth drilling`` and ``sim drilling``."""
    groups["synth"].command("drilling")(synth.drilling)
    groups["sim"].command("drilling")(sim.drilling)
