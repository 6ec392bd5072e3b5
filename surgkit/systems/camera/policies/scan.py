"""SCAN: keep the camera on the tools' midpoint at a fixed distance, every tick.

The simplest tracking controller, used as a reference in the closed loop: no dead
zone and no zoom logic, so it follows sensor noise and never changes the framing.
The camera-to-midpoint distance is the one measured on the first step (or
``distance_m`` when given), clamped like the autocamera's, and the insertion is
kept in the autocamera's range.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from surgkit.core.geometry import CAMERA_DISTANCE_RANGE_M, KEYHOLE_M
from surgkit.systems.camera.policies.autocamera import VIEW_INSERTION_RANGE_M


class Scan:
    """Streaming Policy: ``step(obs) -> desired ECM tip (3,)`` on the keyhole-midpoint line."""

    name = "scan"

    def __init__(self, keyhole_m: np.ndarray = KEYHOLE_M, *, distance_m: float | None = None,
                 default_distance_m: float = 0.12, **_: Any):
        self.k = np.asarray(keyhole_m, float)
        self.distance_m = distance_m
        self.default_distance_m = float(default_distance_m)
        self.reset()

    def reset(self) -> None:
        self._d: float | None = self.distance_m

    def step(self, obs: dict[str, Any]) -> np.ndarray:
        m = 0.5 * (np.asarray(obs["psm1_tip_m"], float) + np.asarray(obs["psm2_tip_m"], float))
        if self._d is None:
            ecm = obs.get("ecm_tip_m")
            self._d = float(np.linalg.norm(m - np.asarray(ecm, float))) if ecm is not None else self.default_distance_m
            self._d = float(np.clip(self._d, *CAMERA_DISTANCE_RANGE_M))
        g = m - self.k
        L = float(np.linalg.norm(g))
        ins = float(np.clip(L - self._d, *VIEW_INSERTION_RANGE_M))
        return self.k + ins * g / max(L, 1e-12)


def make(**kwargs: Any) -> Scan:
    """Registry factory (``CONTROLLERS['scan']``)."""
    return Scan(**kwargs)
