"""The streaming Policy interface shared by offline evaluation and the MuJoCo sim.

A policy is reset at the start of an episode, then stepped once per tick with an
observation dict; it returns its output (e.g. a desired ECM tip position, a
gesture distribution) or ``None`` when it has nothing yet (counted as blind).
Learned models and rule-based controllers both implement it, so a score on a
dataset and a score in closed loop come from the same code path.
"""
from __future__ import annotations

import importlib
from typing import Any, Protocol, runtime_checkable

from .errors import SurgkitError


@runtime_checkable
class Policy(Protocol):
    name: str

    def reset(self) -> None:
        """Forget all state; called at the start of each episode."""

    def step(self, obs: dict[str, Any]) -> Any:
        """Consume one tick's observation and return this tick's output (or None)."""


# controller name -> "module:factory"; factory(**kwargs) -> Policy
CONTROLLERS: dict[str, str] = {
    "grace": "surgkit.controllers.grace:make",
    "static": "surgkit.controllers.static:make",
    "autocamera": "surgkit.controllers.autocamera:make", "scan": "surgkit.controllers.scan:make", "joystick": "surgkit.controllers.joystick:make",
    "dense": "surgkit.controllers.learned_camera:dense_policy", "gru": "surgkit.controllers.learned_camera:gru_policy",
}


def make_controller(name: str, **kwargs: Any) -> Policy:
    if name not in CONTROLLERS:
        raise SurgkitError(f"unknown controller {name!r}; choose one of {sorted(CONTROLLERS)}", field="--controller")
    mod, fn = CONTROLLERS[name].split(":")
    return getattr(importlib.import_module(mod), fn)(**kwargs)
