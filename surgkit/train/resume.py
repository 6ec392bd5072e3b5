"""The checks ``--resume`` makes before it continues a run (docs/SAFETY.md).

A resumed run must continue *the same* run: the same data, bit for bit, and the same
settings. Otherwise the weights would be trained on two data sets or two recipes and nothing
in the result would say so. :func:`check_data` compares the full-content sha256 of the data
file with the one the checkpoint recorded; :func:`check_settings` compares the run's stored
settings with the current ones, apart from those a resume may change (e.g. ``epochs``, to
extend a run). Each refuses a mismatch with a one-line :class:`SurgkitError` (exit 2).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Mapping

from surgkit.core.errors import SurgkitError


def check_data(payload: Mapping[str, Any], data: str | Path, checkpoint: str | Path) -> None:
    """The data file is the one the checkpoint was trained on (full-content sha256).

    :param payload: the loaded checkpoint (:func:`surgkit.models.checkpoint.load`).
    :param data: the data file given now.
    :param checkpoint: the checkpoint's path, for the message.
    """
    from surgkit.models import checkpoint as ckpt

    stored = (payload.get("data") or {}).get("digest")
    if not stored:
        raise SurgkitError("the checkpoint records no data digest, so --resume cannot check the data; retrain "
                           "with --force", path=checkpoint, field="data.digest")
    if not ckpt.digest_matches(data, stored):
        raise SurgkitError(f"the data file is not the one this run was trained on (its sha256 is "
                           f"{ckpt.file_digest(data)[:12]}..., the run's {stored[:12]}...); --resume would train on "
                           "two data sets: resume with the run's file or retrain with --force", path=data,
                           field="--resume")


def _norm(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return [_norm(x) for x in v]
    if isinstance(v, Mapping):
        return {str(k): _norm(x) for k, x in v.items()}
    return v


def check_settings(saved: Mapping[str, Any], current: Mapping[str, Any], checkpoint: str | Path,
                   may_change: Iterable[str] = ("epochs",), what: str = "train_config") -> None:
    """``current`` equals ``saved`` on every key except ``may_change``.

    :param saved: the settings the checkpoint stored.
    :param current: the settings of this call.
    :param checkpoint: the checkpoint's path, for the message.
    :param may_change: keys a resume may change.
    :param what: the name of the settings in the checkpoint, for the message.
    """
    skip = set(may_change)
    s, c = _norm(dict(saved)), _norm(dict(current))
    for k in sorted(set(s) | set(c)):
        if k in skip or s.get(k) == c.get(k):
            continue
        raise SurgkitError(f"{k} is {c.get(k)!r} here but {s.get(k)!r} in the run being resumed; resume with the "
                           "run's settings or retrain with --force", path=checkpoint, field=f"{what}.{k}")


# --- run manifests with folds (gesture_run.json) ----------------------------------------------

def manifest_settings(m: Mapping[str, Any]) -> dict[str, Any]:
    """A run manifest's settings, flat: without its folds, its data path (the digest identifies
    the data) and the epochs (which a resume may raise)."""
    d = {k: v for k, v in m.items() if k not in ("folds", "train_config", "data")}
    d.update({f"train_config.{k}": v for k, v in (m.get("train_config") or {}).items() if k != "epochs"})
    return d


def _read_manifest(mpath: Path) -> dict | None:
    import json

    try:
        old = json.loads(mpath.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return old if isinstance(old, dict) and isinstance(old.get("folds"), dict) else None


def check_manifest(mpath: str | Path, manifest: Mapping[str, Any], data: str | Path) -> None:
    """``--resume`` into a run directory whose manifest has other data or settings: refused.

    :param mpath: the manifest on disk (nothing to check when absent).
    :param manifest: the manifest this call would write (``digest`` of the data, settings).
    """
    mpath = Path(mpath)
    if not mpath.exists():
        return
    old = _read_manifest(mpath)
    if old is None:
        raise SurgkitError("unreadable run manifest; retrain with --force", path=mpath)
    check_data({"data": {"digest": old.get("digest")}}, data, mpath)
    check_settings(manifest_settings(old), manifest_settings(manifest), mpath, may_change=("digest",),
                   what="manifest")


def merge_folds(mpath: str | Path, manifest: dict, fold: str, resume: bool) -> dict:
    """Add ``fold`` of ``manifest`` to the run's manifest on disk, under its lock; return the result.

    The folds trained by other calls (earlier, or running now in another process) are kept when
    they were trained with the same data and settings; with other settings the run is a new one
    (``--force``), and ``--resume`` refuses it. The file is rewritten only when its text changes,
    so resuming a finished run leaves it untouched.
    """
    import json

    from surgkit.core.fileio import locked, write_text_atomic

    mpath = Path(mpath)
    with locked(mpath):
        old = _read_manifest(mpath) if mpath.exists() else None
        merged = dict(manifest, folds={fold: manifest["folds"][fold]})
        if old is not None:
            try:
                check_settings(manifest_settings(old), manifest_settings(manifest), mpath, may_change=(),
                               what="manifest")
                merged = dict(manifest, folds={**old["folds"], fold: manifest["folds"][fold]})
            except SurgkitError:
                if resume:
                    raise
        text = json.dumps(merged, indent=2) + "\n"
        if not (mpath.exists() and mpath.read_text() == text):
            write_text_atomic(mpath, text)
    return merged
