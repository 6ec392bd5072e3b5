"""The gesture system's commands, mounted on the root CLI's groups (see surgkit.cli)."""
from __future__ import annotations

import typer

from surgkit.systems.gestures.cli import synth, train


def register(groups: dict[str, typer.Typer]) -> None:
    """Mount ``train gesture`` and ``synth suturing``."""
    groups["train"].command("gesture")(train.train_gesture)
    groups["synth"].command("suturing")(synth.synth_suturing)
