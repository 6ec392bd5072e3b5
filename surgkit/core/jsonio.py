"""JSON output shared by the commands and the reproduction scripts."""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any


def write_json(obj: Any, path: Path | None, force: bool = True) -> None:
    """Write ``obj`` as JSON atomically to ``path`` (or stdout when path is None or '-')."""
    from surgkit.core.fileio import write_text_atomic

    text = json.dumps(obj, indent=2, sort_keys=False, default=_json_default)
    if path is None or str(path) == "-":
        sys.stdout.write(text + "\n")
    else:
        write_text_atomic(path, text + "\n", force=force)


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, bytes):  # an HDF5 string attribute stored as bytes (data info of any file)
        return o.decode(errors="replace")
    if isinstance(o, complex):  # a complex attribute of a foreign or damaged file (data info)
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")
