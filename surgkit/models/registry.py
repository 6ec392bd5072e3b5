"""Model registry: CLI name -> (config dataclass, torch module), imported lazily.

Adding a model is one folder under ``surgkit/models/`` exposing ``Config`` and
``Model`` (Model(config) -> nn.Module), plus one line here.
"""
from __future__ import annotations

import importlib
from typing import Any

from ..errors import SurgkitError

# name -> module path; the module defines ``Config`` and ``Model``.
MODELS: dict[str, str] = {
    "dense": "surgkit.models.dense", "gru": "surgkit.models.gru",  # seed 000 camera nets
    "gesture_lstm": "surgkit.models.gesture_lstm",
}


def get(name: str) -> Any:
    """Return the model module for ``name`` (has ``Config`` and ``Model``)."""
    if name not in MODELS:
        raise SurgkitError(f"unknown model {name!r}; choose one of {sorted(MODELS)}", field="model")
    return importlib.import_module(MODELS[name])


def build(name: str, config: dict | None = None):
    """Build ``(config_obj, module)`` for model ``name`` from a config dict."""
    mod = get(name)
    cfg = mod.Config(**(config or {}))
    return cfg, mod.Model(cfg)
