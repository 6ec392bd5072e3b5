"""``static``: the camera stays where the episode starts (the do-nothing baseline).

On its first tick it remembers the measured ECM tip and asks for that point forever,
so the ECM never moves; any tool that leaves the initial view stays lost.
"""
from __future__ import annotations

from typing import Any

import numpy as np


class StaticController:
    """Hold the ECM at its first measured tip position."""

    name = "static"

    def __init__(self) -> None:
        self._hold: np.ndarray | None = None

    def reset(self) -> None:
        self._hold = None

    def step(self, obs: dict[str, Any]) -> np.ndarray:
        if self._hold is None:
            self._hold = np.array(obs["ecm_tip_m"], dtype=float).reshape(3)
        return self._hold.copy()


def make(**kwargs: Any) -> StaticController:
    """Factory for the CONTROLLERS registry (takes no options)."""
    if kwargs:
        from surgkit.core.errors import SurgkitError

        raise SurgkitError(f"the static controller takes no options, got {sorted(kwargs)}", field="--controller")
    return StaticController()
