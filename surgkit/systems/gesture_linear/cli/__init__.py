"""The linear gesture baseline's commands, mounted on the root CLI's groups (see surgkit.cli)."""
from __future__ import annotations

import typer

from surgkit.systems.gesture_linear.cli import train


def register(groups: dict[str, typer.Typer]) -> None:
    """Mount ``train gesture-linear``."""
    groups["train"].command("gesture-linear")(train.train_gesture_linear)
