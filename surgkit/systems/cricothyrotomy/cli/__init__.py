"""The cricothyrotomy system's commands, mounted on the root CLI's groups (see surgkit.cli)."""
from __future__ import annotations

import typer


def register(groups: dict[str, typer.Typer]) -> None:
    """Mount the system's commands (one line per command)."""
