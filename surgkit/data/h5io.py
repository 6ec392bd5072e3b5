"""HDF5 primitives under the surgkit format: version constants, attribute decoding, opening a file.

The writer (:mod:`surgkit.data.format`), the reader (:mod:`surgkit.data.surgfile`) and
``surgkit data validate`` share these, so an attribute reads the same way everywhere.
"""
from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any, Callable, Iterator

import h5py
import numpy as np

from surgkit.core.errors import SurgkitError

FORMAT_VERSION = 2
KNOWN_FORMAT_VERSIONS = (1, 2)
STR_DTYPE = h5py.string_dtype("utf-8")


def read_attr(v: Any) -> Any:
    """An HDF5 attribute value as Python: bytes decoded, numpy scalars as Python numbers."""
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, np.generic):
        v = v.item()
    return v


def json_attr(attrs: h5py.AttributeManager, key: str, default: Any = None) -> Any:
    """``attrs[key]`` read and JSON-decoded where it holds a stored list or dict; ``default`` when absent."""
    if key not in attrs:
        return default
    return decode_json_value(read_attr(attrs[key]))


def decode_json_value(v: Any) -> Any:
    """An attribute value as read (:meth:`SurgFile.episode_attrs`), with stored lists and dicts decoded."""
    # Only lists and dicts are stored as JSON (see format._attr_value); decoding any other string
    # would turn a user "1" or a unit "1" into an int.
    if isinstance(v, str) and v.lstrip()[:1] in ("[", "{"):
        try:
            return json.loads(v)
        except json.JSONDecodeError:
            return v
    return v


LAYOUT_ERROR = "does not follow the surgkit format"


@contextlib.contextmanager
def layout_errors(path: str | Path, where: Callable[[], str | None] = lambda: None) -> Iterator[None]:
    """Turn what h5py and numpy raise on a file whose layout is not the format's (a dataset where a
    group belongs, a missing member, a scalar where an array belongs) into one SurgkitError naming the
    file and ``where()`` (the object being read), so a damaged file is an error, never a traceback.

    The readers check what they can by name first; this is the net under those checks.  (h5py
    raises RuntimeError where the HDF5 library finds damaged metadata, and OSError where it cannot
    decode damaged data, such as an attribute whose bytes run past the end of the file.)
    """
    try:
        yield
    except SurgkitError:
        raise
    except (KeyError, TypeError, AttributeError, ValueError, IndexError, RuntimeError, OSError) as e:
        msg = " ".join(str(e).split())[:160]
        raise SurgkitError(f"{LAYOUT_ERROR} ({e.__class__.__name__}: {msg})", path=path, field=where()) from None


def parse_format_version(v: Any) -> int | None:
    """The integer value of a ``format_version`` attribute, or None when it is not an integer."""
    v = read_attr(v)
    if isinstance(v, bool):
        return None
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, float) and v.is_integer():
        return int(v)
    if isinstance(v, str) and v.strip().isdigit():
        return int(v.strip())
    return None


def _h5_reason(path: Path, e: OSError) -> str:
    msg = str(e)
    if path.stat().st_size == 0:
        return "empty file"
    if "truncated" in msg:
        return "truncated file"
    if "signature" in msg:
        return "no HDF5 signature"
    if "lock" in msg.lower():
        return "file is locked by another process"
    return e.__class__.__name__


def open_h5(path: str | Path, mode: str = "r") -> h5py.File:
    """Open ``path`` with h5py; a missing, empty, truncated or non-HDF5 file, or one that points at
    other files (:mod:`surgkit.data.h5safety`), raises one clear SurgkitError."""
    path = Path(path)
    if not path.exists():
        raise SurgkitError("no such file", path=path)
    if path.is_dir():
        raise SurgkitError("is a directory, expected an HDF5 file", path=path)
    try:
        h5 = h5py.File(path, mode)
    except OSError as e:
        raise SurgkitError(f"not a readable HDF5 file ({_h5_reason(path, e)})", path=path) from None
    from surgkit.data.h5safety import check_contained

    try:
        check_contained(h5, path)  # external links, external storage, virtual datasets: refused
    except BaseException:
        h5.close()
        raise
    return h5
