"""Checkpoints: one file format, one loader, clear errors.

A checkpoint (``model.pt`` inside a run directory) holds the weights, the model
name and config, the normalisation statistics, the feature names, the data file
(path + sha256 prefix) and split it was trained on, the seed, the git commit, and
optionally optimiser/scheduler/RNG state so that ``--resume`` continues exactly.
"""
from __future__ import annotations

import hashlib
import subprocess
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

from surgkit.core.errors import SurgkitError
from surgkit.core.fileio import atomic_path

CHECKPOINT_KIND = "surgkit-checkpoint"
CHECKPOINT_VERSION = 1


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def file_digest(path: str | Path, limit: int = 1 << 24) -> str:
    """sha256 of the first ``limit`` bytes plus the size: cheap and enough to tell files apart."""
    p = Path(path)
    h = hashlib.sha256()
    with open(p, "rb") as f:
        h.update(f.read(limit))
    h.update(str(p.stat().st_size).encode())
    return h.hexdigest()[:16]


def resolve(path: str | Path) -> Path:
    """Accept a run directory (uses ``model.pt``) or a checkpoint file."""
    p = Path(path)
    if p.is_dir():
        p = p / "model.pt"
    if not p.exists():
        raise SurgkitError("no checkpoint here (expected a run directory with model.pt, or a .pt file)", path=path)
    return p


def save(path: str | Path, *, model_name: str, config: Any, state_dict: dict, data_file: str | Path | None = None,
         split: str | None = None, seed: int | None = None, norm: dict | None = None,
         features: list[str] | None = None, extra: dict | None = None, train_state: dict | None = None,
         force: bool = True) -> Path:
    """Write a checkpoint atomically."""
    import torch

    cfg = asdict(config) if is_dataclass(config) else dict(config or {})
    data_info = None
    if data_file is not None:
        data_info = {"path": str(Path(data_file).resolve()), "digest": file_digest(data_file)
                     if Path(data_file).exists() else None}
    payload = {
        "kind": CHECKPOINT_KIND,
        "version": CHECKPOINT_VERSION,
        "model": model_name,
        "config": cfg,
        "state_dict": state_dict,
        "norm": norm,
        "features": features,
        "data": data_info,
        "split": split,
        "seed": seed,
        "git_commit": git_commit(),
        "extra": extra or {},
        "train_state": train_state,
    }
    with atomic_path(path, force=force) as tmp:
        torch.save(payload, tmp)
    return Path(path)


def load(path: str | Path, *, expect_model: str | tuple[str, ...] | None = None) -> dict:
    """Load a checkpoint dict; one-line errors for missing, corrupt or foreign files."""
    import torch

    p = resolve(path)
    try:
        payload = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as e:
        raise SurgkitError(f"corrupt or unreadable checkpoint ({e.__class__.__name__})", path=p) from None
    if not isinstance(payload, dict) or payload.get("kind") != CHECKPOINT_KIND:
        raise SurgkitError("not a surgkit checkpoint", path=p, field="kind")
    if int(payload.get("version", 0)) > CHECKPOINT_VERSION:
        raise SurgkitError(f"checkpoint version {payload.get('version')} is newer than this surgkit", path=p)
    if expect_model is not None:
        names = (expect_model,) if isinstance(expect_model, str) else expect_model
        if payload.get("model") not in names:
            raise SurgkitError(f"checkpoint is a {payload.get('model')!r} model, expected {' or '.join(names)}",
                               path=p, field="model")
    payload["path"] = str(p)
    return payload


def build_model(payload: dict):
    """Rebuild ``(config, module)`` from a loaded checkpoint, weights loaded, eval mode."""
    from surgkit.models import registry

    cfg, model = registry.build(payload["model"], payload["config"])
    try:
        model.load_state_dict(payload["state_dict"])
    except Exception as e:
        raise SurgkitError(f"weights do not fit the model ({e.__class__.__name__})",
                           path=payload.get("path"), field="state_dict") from None
    model.eval()
    return cfg, model
