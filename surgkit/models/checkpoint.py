"""Checkpoints: one file format, one loader, clear errors.

A checkpoint (``model.pt`` inside a run directory) holds the weights, the model
name and config, the normalisation statistics, the feature names, the data file
(path, full-content sha256, size/mtime/inode) and split it was trained on, the seed, the git commit, and
optionally optimiser/scheduler/RNG state so that ``--resume`` continues exactly.

The file is read with ``torch.load(weights_only=True)``: it may hold only tensors and plain data
(dicts, lists, tuples, str, numbers, None), so loading a file can never run code from it.
:func:`save` turns what trainers hand it (numpy arrays and scalars, dataclasses, paths) into
that plain form, and refuses anything else when the run starts rather than when it is reloaded.
"""
from __future__ import annotations

import hashlib
import os
import subprocess
import warnings
from collections import OrderedDict
from dataclasses import fields, is_dataclass
from pathlib import Path, PurePath
from typing import Any, Sequence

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


_DIGESTS: dict[tuple, str] = {}
DIGEST_CHUNK = 1 << 22


def _stat_key(p: Path) -> tuple:
    st = os.stat(p)
    return (os.path.realpath(p), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


def file_digest(path: str | Path, cached: bool = True) -> str:
    """sha256 of the whole file (hex), read in 4 MiB blocks.

    Remembered within a process by (path, device, inode, size, mtime), so a trainer that saves a
    checkpoint every epoch reads its data file once; a new process always reads the file again,
    so ``--resume`` sees an edit of the same size late in the file even with its mtime put back.

    :param cached: use the in-process memo (``False``: always read the file, as ``--resume`` does).
    """
    p = Path(path)
    key = _stat_key(p)
    if cached and key in _DIGESTS:
        return _DIGESTS[key]
    h = hashlib.sha256()
    with open(p, "rb") as f:
        while block := f.read(DIGEST_CHUNK):
            h.update(block)
    _DIGESTS[key] = h.hexdigest()
    return _DIGESTS[key]


def legacy_digest(path: str | Path, limit: int = 1 << 24) -> str:
    """The digest checkpoints before the full-content one stored (16 hex digits of the sha256 of
    the first 16 MiB and the size); only for comparing with such a checkpoint."""
    p = Path(path)
    h = hashlib.sha256()
    with open(p, "rb") as f:
        h.update(f.read(limit))
    h.update(str(p.stat().st_size).encode())
    return h.hexdigest()[:16]


def content_digest(path: str | Path, names: Sequence[str]) -> str:
    """sha256 of the datasets called ``names`` in every episode of a surgkit file, in sorted order:
    what a seed fixes (images, streams, boxes), not the file's creation time, which its bytes hold."""
    import h5py
    import numpy as np

    wanted = set(names)
    h = hashlib.sha256()
    try:
        with h5py.File(path, "r") as f:
            for ep in sorted(f["episodes"]):
                g = f["episodes"][ep]
                inside: list[str] = []
                g.visit(inside.append)
                for name in sorted(inside):
                    ds = g[name]
                    if not isinstance(ds, h5py.Dataset) or name.split("/")[-1] not in wanted:
                        continue
                    h.update(f"{ep}/{name}\0".encode())
                    for item in ds[()] if ds.dtype.kind == "O" else [ds[()]]:
                        h.update(np.ascontiguousarray(item).tobytes())
    except (OSError, KeyError) as e:
        raise SurgkitError(f"cannot digest the file ({e})", path=path) from None
    return h.hexdigest()


def source_digest(paths: Sequence[Path], root: Path) -> str:
    """sha256 over files' names (relative to ``root``) and contents: the recordings a run read,
    independent of when they were ingested (an ingested file stores its creation time)."""
    h = hashlib.sha256()
    for p in paths:
        h.update(f"{Path(p).relative_to(root).as_posix()}\0{file_digest(p)}\n".encode())
    return h.hexdigest()


def digest_matches(path: str | Path, stored: str | None) -> bool:
    """Whether ``path`` has the content a checkpoint's ``data.digest`` (new or legacy) recorded."""
    if not stored:
        return False
    return (legacy_digest(path) if len(stored) == 16 else file_digest(path, cached=False)) == stored


def data_stat(path: str | Path) -> dict:
    """(size, mtime_ns, inode) of the data file, stored beside its digest for reports."""
    st = os.stat(path)
    return {"size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns), "inode": int(st.st_ino)}


def resolve(path: str | Path) -> Path:
    """Accept a run directory (uses ``model.pt``) or a checkpoint file."""
    p = Path(path)
    if p.is_dir():
        p = p / "model.pt"
    if not p.exists():
        raise SurgkitError("no checkpoint here (expected a run directory with model.pt, or a .pt file)", path=path)
    return p


def plain(value: Any, where: str = "checkpoint") -> Any:
    """``value`` as the plain data that a weights-only load accepts.

    numpy arrays become (nested) lists, numpy scalars Python numbers, dataclasses dicts and paths
    strings; tensors, dicts, lists, tuples, str, numbers and None pass through (dict and tuple
    contents converted too).

    :param value: what a trainer wants to store.
    :param where: dotted name of ``value`` inside the checkpoint, for the error message.
    :raises TypeError: for any other type: a checkpoint holding it could not be reloaded.
    """
    import numpy as np
    import torch

    if isinstance(value, np.generic):  # before the plain types: np.float64 is a float subclass
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str, bytes, torch.Tensor)):
        return value
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "biufc":
            raise TypeError(f"{where}: a numpy array of dtype {value.dtype} cannot be stored in a checkpoint")
        return value.tolist()
    if isinstance(value, PurePath):
        return str(value)
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name), f"{where}.{f.name}") for f in fields(value)}
    if isinstance(value, dict):
        # a module's state_dict is an OrderedDict whose _metadata carries per-layer versions
        out: dict = OrderedDict() if isinstance(value, OrderedDict) else {}
        for k, v in value.items():
            if not isinstance(k, (str, int)):
                raise TypeError(f"{where}: key {k!r} of type {type(k).__name__} cannot be stored in a checkpoint")
            out[k] = plain(v, f"{where}.{k}")
        if hasattr(value, "_metadata"):
            out._metadata = plain(value._metadata, f"{where}._metadata")
        return out
    if isinstance(value, (list, tuple)):
        items = [plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
        return items if isinstance(value, list) else tuple(items)
    raise TypeError(f"{where}: a {type(value).__module__}.{type(value).__qualname__} cannot be stored in a "
                    "checkpoint (only tensors and plain data)")


def save(path: str | Path, *, model_name: str, config: Any, state_dict: dict, data_file: str | Path | None = None,
         split: str | None = None, seed: int | None = None, norm: dict | None = None,
         features: list[str] | None = None, extra: dict | None = None, train_state: dict | None = None,
         force: bool = True) -> Path:
    """Write a checkpoint atomically, every field converted by :func:`plain`.

    :param path: the file to write (``<run>/model.pt``).
    :param model_name: registry name of the model (``dense``, ``gru``, ``gesture_lstm``).
    :param config: the model's config (dataclass or dict).
    :param state_dict: the weights.
    :param data_file: the training data; its resolved path and digest are recorded.
    :param split: name of the split trained on.
    :param seed: the run's seed.
    :param norm: normalisation statistics.
    :param features: input feature names.
    :param extra: anything else a loader needs (plain data).
    :param train_state: optimiser, RNG and loop state for ``--resume``.
    :param force: overwrite an existing file.
    :raises TypeError: when a field holds a type a weights-only load would refuse.
    """
    import torch

    cfg = plain(config, "config") if is_dataclass(config) else dict(config or {})
    data_info = None
    if data_file is not None:
        there = Path(data_file).exists()
        data_info = {"path": str(Path(data_file).resolve()), "digest": file_digest(data_file) if there else None,
                     "stat": data_stat(data_file) if there else None}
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
    payload = plain(payload, "checkpoint")
    with atomic_path(path, force=force) as tmp:
        torch.save(payload, tmp)
    return Path(path)


def load(path: str | Path, *, expect_model: str | tuple[str, ...] | None = None) -> dict:
    """Load a checkpoint dict without unpickling anything but tensors and plain data.

    :param path: a run directory (its ``model.pt``) or a checkpoint file.
    :param expect_model: the model name(s) the caller can use.
    :raises SurgkitError: one line naming the file (and the field) for a missing, corrupt, truncated,
        foreign or code-carrying file.
    """
    import pickle

    import torch

    p = resolve(path)
    try:
        with warnings.catch_warnings():  # torch warns about pickle protocols of foreign files
            warnings.simplefilter("ignore")
            payload = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        found = _pickled_globals(p)
        if found:
            raise SurgkitError(f"refused: the file holds pickled objects ({', '.join(found[:3])}) that could run "
                               "code on load; a surgkit checkpoint holds only tensors and plain data",
                               path=p, field="pickle") from None
        raise SurgkitError("corrupt or not a checkpoint (unreadable as tensors and plain data)", path=p) from None
    except Exception as e:
        raise SurgkitError(f"corrupt or unreadable checkpoint ({e.__class__.__name__})", path=p) from None
    if not isinstance(payload, dict) or payload.get("kind") != CHECKPOINT_KIND:
        raise SurgkitError("not a surgkit checkpoint", path=p, field="kind")
    try:
        version = int(payload.get("version", 0))
    except (TypeError, ValueError):
        raise SurgkitError(f"must be an integer, got {payload.get('version')!r}", path=p, field="version") from None
    if version > CHECKPOINT_VERSION:
        raise SurgkitError(f"checkpoint version {version} is newer than this surgkit", path=p, field="version")
    _check_fields(payload, p)
    if expect_model is not None:
        names = (expect_model,) if isinstance(expect_model, str) else expect_model
        if payload.get("model") not in names:
            raise SurgkitError(f"checkpoint is a {payload.get('model')!r} model, expected {' or '.join(names)}",
                               path=p, field="model")
    payload["path"] = str(p)
    return payload


def _pickled_globals(p: Path) -> list[str]:
    """The ``module.name`` globals a pickle names, read with pickletools (nothing is executed)."""
    import pickletools
    import zipfile

    try:
        if zipfile.is_zipfile(p):
            with zipfile.ZipFile(p) as z:
                pkl = next((n for n in z.namelist() if n.endswith("data.pkl")), None)
                data = z.read(pkl) if pkl else b""
        else:
            data = p.read_bytes()
    except Exception:
        return []
    found: list[str] = []
    strings: list[str] = []
    try:
        for op, arg, _ in pickletools.genops(data):
            if op.name in ("GLOBAL", "INST"):
                found.append(str(arg).replace(" ", "."))
            elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
                found.append(f"{strings[-2]}.{strings[-1]}")
            elif isinstance(arg, str):
                strings.append(arg)
    except Exception:  # a damaged stream: report what was read before the damage
        pass
    # torch's own rebuild functions are what every weights-only file names; list only the others
    return [g for g in dict.fromkeys(found) if not g.startswith(("torch.", "collections.OrderedDict"))]


# field -> (accepted types, what to say); None is accepted where the writer may leave a field out
_FIELDS: dict[str, tuple[tuple[type, ...], str]] = {
    "model": ((str,), "a model name"),
    "config": ((dict,), "a dict"),
    "state_dict": ((dict,), "a dict of tensors"),
    "norm": ((dict, type(None)), "a dict or null"),
    "features": ((list, tuple, type(None)), "a list or null"),
    "extra": ((dict, type(None)), "a dict or null"),
    "train_state": ((dict, type(None)), "a dict or null"),
}


def _check_fields(payload: dict, p: Path) -> None:
    """The top-level fields have the types every loader relies on."""
    import torch

    for name, (types, want) in _FIELDS.items():
        if name not in payload and type(None) in types:
            continue
        if not isinstance(payload.get(name), types):
            raise SurgkitError(f"must be {want}, got {type(payload.get(name)).__name__}", path=p, field=name)
    for k, v in payload["state_dict"].items():
        if not isinstance(k, str) or not isinstance(v, torch.Tensor):
            raise SurgkitError(f"entry {k!r} is not a named tensor", path=p, field="state_dict")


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
