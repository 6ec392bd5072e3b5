"""The streaming Policy interface shared by offline evaluation and the MuJoCo sim.

A policy is reset at the start of an episode, then stepped once per tick with an
observation dict; it returns its output (e.g. a desired ECM tip position, a
gesture distribution) or ``None`` when it has nothing yet (counted as blind).
Learned models and rule-based controllers both implement it, so a score on a
dataset and a score in closed loop come from the same code path.
"""
from __future__ import annotations

from typing import Any, Protocol, runtime_checkable



@runtime_checkable
class Policy(Protocol):
    name: str

    def reset(self) -> None:
        """Forget all state; called at the start of each episode."""

    def step(self, obs: dict[str, Any]) -> Any:
        """Consume one tick's observation and return this tick's output (or None)."""
