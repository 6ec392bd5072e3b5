"""The registry: every system, and through it every model, metric, controller, command and demo step.

A system is one package under ``surgkit/systems/`` whose ``__init__`` defines ``SYSTEM``, a
:class:`System` naming its parts by import string. :data:`SYSTEMS` lists those packages; adding
a system is one folder plus one line there (docs/ADDING_A_SYSTEM.md). Nothing is imported until
it is asked for, so the shared layers never import a system at import time, and ``surgkit --help``
stays fast.
"""
from __future__ import annotations

import functools
import importlib
from dataclasses import dataclass, field
from typing import Any, Mapping

from surgkit.core.errors import SurgkitError

# One line per system (its package); the order is the order of the demo's steps.
SYSTEMS: tuple[str, ...] = (
    "surgkit.systems.camera",    # seed 000: dense net and GRU place the endoscope
    "surgkit.systems.gestures",  # seed 001: GRACE gesture recognition and camera laws
    "surgkit.systems.gesture_linear",  # seed 001 baseline: per-frame linear gesture classifier
    "surgkit.systems.cricothyrotomy",  # seed 002: HNNet keypoints in RGB-D, DDPG+HER reaching with the JACO
    "surgkit.systems.drilling",  # seed 003: eggshell drilling simulator and expert demonstrations
    "surgkit.systems.detection",  # seed 004: conveyor images from a SCARA's RGB-D camera
)


@dataclass(frozen=True)
class System:
    """What a system contributes, each part as an import string resolved on first use.

    :param name: short name (``camera``).
    :param title: one line for listings.
    :param models: model name (as checkpoints and ``surgkit train`` name it) -> module defining
        ``Config`` (a dataclass) and ``Model`` (``Model(config) -> torch.nn.Module``).
    :param metrics: ``surgkit eval --metric`` name -> ``"module:function"``; the function takes the
        eval command's options as keywords and returns a JSON-able dict with ``n``.
    :param controllers: ``surgkit sim`` controller name -> ``"module:factory"``; the factory takes
        keywords and returns a streaming :class:`surgkit.core.policy.Policy`.
    :param cli: module with ``register(groups)``, which mounts the system's commands on the root
        command groups (``train``, ``synth``, ``sim``, ``bench``, ...).
    :param demo: ``make demo`` steps, ``(title, "module:function(out, checkpoints, seed) -> dict")``.
    """

    name: str
    title: str
    models: Mapping[str, str] = field(default_factory=dict)
    metrics: Mapping[str, str] = field(default_factory=dict)
    controllers: Mapping[str, str] = field(default_factory=dict)
    cli: str | None = None
    demo: tuple[tuple[str, str], ...] = ()


@functools.cache
def systems() -> tuple[System, ...]:
    """Every registered system, in :data:`SYSTEMS` order."""
    out = []
    for pkg in SYSTEMS:
        sysobj = getattr(importlib.import_module(pkg), "SYSTEM", None)
        if not isinstance(sysobj, System):
            raise SurgkitError(f"{pkg} defines no SYSTEM = System(...)", field="SYSTEMS")
        out.append(sysobj)
    return tuple(out)


def _merged(part: str) -> dict[str, str]:
    merged: dict[str, str] = {}
    for s in systems():
        for k, v in getattr(s, part).items():
            if k in merged:
                raise SurgkitError(f"{part[:-1]} {k!r} is registered by two systems", field="SYSTEMS")
            merged[k] = v
    return merged


def models() -> dict[str, str]:
    """Model name -> module path, over every system."""
    return _merged("models")


# Metrics of the shared layers, scored from a --predictions file with no system involved.
SHARED_METRICS: dict[str, str] = {
    "map": "surgkit.metrics.image_eval:evaluate_map",  # COCO box mAP (pycocotools) + seed 004's confusion
    "pd": "surgkit.metrics.image_eval:evaluate_pd",    # seed 002 eq. 3: P^PD=n keypoint accuracy
}


def metrics() -> dict[str, str]:
    """``--metric`` name -> ``"module:function"``: :data:`SHARED_METRICS`, then every system's."""
    merged = _merged("metrics")
    clash = sorted(set(merged) & set(SHARED_METRICS))
    if clash:
        raise SurgkitError(f"metric {clash[0]!r} is both shared and registered by a system", field="SYSTEMS")
    return {**SHARED_METRICS, **merged}


def controllers() -> dict[str, str]:
    """Controller name -> ``"module:factory"``, over every system."""
    return _merged("controllers")


def resolve(ref: str) -> Any:
    """Import ``"module:attribute"`` and return the attribute."""
    mod, _, attr = ref.partition(":")
    return getattr(importlib.import_module(mod), attr)


def get(name: str) -> Any:
    """Return the model module for ``name`` (it has ``Config`` and ``Model``)."""
    table = models()
    if name not in table:
        raise SurgkitError(f"unknown model {name!r}; choose one of {sorted(table)}", field="model")
    return importlib.import_module(table[name])


def build(name: str, config: dict | None = None):
    """Build ``(config_obj, module)`` for model ``name`` from a config dict."""
    mod = get(name)
    cfg = mod.Config(**(config or {}))
    return cfg, mod.Model(cfg)


def make_controller(name: str, **kwargs: Any):
    """Build the registered controller ``name`` (a streaming Policy)."""
    table = controllers()
    if name not in table:
        raise SurgkitError(f"unknown controller {name!r}; choose one of {sorted(table)}", field="--controller")
    return resolve(table[name])(**kwargs)
