"""The drilling system's commands, mounted on the root CLI's groups (see surgkit.cli)."""
from __future__ import annotations

import typer

from surgkit.systems.drilling.cli import sim, synth, train


def register(groups: dict[str, typer.Typer]) -> None:
    """Mount ``synth drilling``, ``sim drilling``, ``train heco`` and ``train vae``."""
    groups["synth"].command("drilling")(synth.drilling)
    groups["train"].command("heco")(train.heco_cmd)
    groups["train"].command("vae")(train.vae_cmd)
    groups["sim"].command("drilling")(sim.drilling)
