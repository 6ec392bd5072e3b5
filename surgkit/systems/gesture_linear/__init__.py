"""A linear baseline for the gesture task of seed 001: per-frame softmax regression, one model per arm.

It reads the same per-arm features as GRACE's LSTMs (``surgkit.systems.gestures.features``) and
is scored with the same frame-wise and segmental metrics, so it tells how much of the LSTMs' score
a linear read of one frame already gives. It is also the worked example of docs/ADDING_A_SYSTEM.md.
"""
from surgkit.models.registry import System

SYSTEM = System(
    name="gesture_linear",
    title="seed 001 baseline: per-frame linear (softmax) gesture classifier per arm",
    models={"gesture_linear": "surgkit.systems.gesture_linear.models.linear"},
    metrics={"f1-linear": "surgkit.systems.gesture_linear.eval:evaluate"},
    cli="surgkit.systems.gesture_linear.cli",
)
