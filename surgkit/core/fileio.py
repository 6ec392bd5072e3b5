"""Atomic output files.

Every output surgkit writes goes to a temporary file in the destination folder and
is renamed into place only when complete, so a failure or Ctrl-C never leaves a
half-written file, and an existing output is refused unless ``force`` is set.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from surgkit.core.errors import SurgkitError


def check_output(path: str | Path, force: bool) -> Path:
    """Refuse to overwrite ``path`` unless ``force``; return it as a Path."""
    path = Path(path)
    if path.exists() and not force:
        raise SurgkitError("output exists; pass --force to overwrite", path=path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    return path


@contextlib.contextmanager
def atomic_path(path: str | Path, force: bool = False, *, copy_existing: bool = False) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` on success.

    :param force: allow replacing an existing ``path``.
    :param copy_existing: start the temporary file as a copy of ``path`` (used to
        modify an existing HDF5 file atomically, e.g. adding video to it).
    """
    path = Path(path)
    if copy_existing:
        if not path.exists():
            raise SurgkitError("file does not exist", path=path)
    else:
        check_output(path, force)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        if copy_existing:
            shutil.copy2(path, tmp_path)
        else:
            tmp_path.unlink()  # let the writer create it fresh
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def write_text_atomic(path: str | Path, text: str, force: bool = True) -> Path:
    """Write a small text file (JSON, CSV) atomically."""
    with atomic_path(path, force=force) as tmp:
        Path(tmp).write_text(text)
    return Path(path)
