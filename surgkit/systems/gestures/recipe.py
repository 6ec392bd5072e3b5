"""The ``[model]`` table of a gesture recipe (``configs/gestures/*.toml``, see :mod:`surgkit.core.config`)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class ModelRecipe:
    """What the gesture models read and how evaluation fuses their outputs (defaults: the paper's).

    :param arm: ``left``, ``right``, ``both`` (one model per arm, GRACE) or ``joint`` (one model
        over both arms; automatic for JIGSAWS labels).
    :param window: window length in samples (paper: 5 at 30 Hz).
    :param standardise: z-score features with training statistics (stored in the checkpoint).
    :param relative: tip positions relative to each window's first sample (paper).
    :param fusion: the fusion rule eval reports at the top level: ``joint`` or ``max_conf`` (the paper's).
    :param smooth_s: time constant (s) of a causal EMA on the model probabilities; 0: none.
    """

    arm: Literal["left", "right", "both", "joint"] = "both"
    window: int = 5
    standardise: bool = True
    relative: bool = True
    fusion: str = "joint"
    smooth_s: float = 0.0
