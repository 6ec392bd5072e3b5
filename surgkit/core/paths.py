"""Paths read from a dataset folder stay inside it.

A folder of images or labels may come from someone else. A symbolic link (or a ``..`` in a
name) inside it could make a reader copy any file the user can read, a private key or another
patient's recording, into an HDF5 file that is then shared. Every file a folder reader opens
is checked with :func:`inside` first.
"""
from __future__ import annotations

from pathlib import Path

from surgkit.core.errors import SurgkitError


def inside(root: str | Path, p: str | Path) -> Path:
    """``p`` with symlinks resolved, after checking it lies under ``root`` (also resolved).

    :raises SurgkitError: one line naming ``p`` and where it leads, when it leaves ``root``.
    """
    base = Path(root).resolve()
    real = Path(p).resolve()
    if real != base and base not in real.parents:
        what = "symbolic link" if Path(p).is_symlink() else "path"
        raise SurgkitError(f"refused: {what} to {real}, outside the folder {base}; copy the file in instead",
                           path=p)
    return real
