"""What ``surgkit data validate`` finds: :class:`Problem`, :class:`ValidationReport`, and the
:class:`Recorder` every check writes its findings to."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from surgkit.core.errors import SurgkitError


@dataclass
class Problem:
    """One failed check. ``episode`` is None for file-level problems."""

    episode: str | None
    field: str
    message: str

    def __str__(self) -> str:
        where = f"episode {self.episode}: " if self.episode is not None else ""
        return f"{where}{self.field}: {self.message}"


@dataclass
class ValidationReport:
    """Result of :func:`validate_file`. ``ok`` is True when ``problems`` is empty."""

    path: str
    problems: list[Problem] = field(default_factory=list)
    warnings: list[Problem] = field(default_factory=list)
    episodes: int = 0
    frames: int = 0
    images: int = 0
    boxes: int = 0
    splits: int = 0
    checks: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["ok"] = self.ok
        return d

    def summary(self) -> str:
        state = "OK" if self.ok else f"FAILED ({len(self.problems)} problem{'s' * (len(self.problems) != 1)})"
        return (f"{self.path}: {state}: {self.episodes} episodes, {self.frames} frames, "
                f"{self.images} images, {self.boxes} boxes, {self.splits} splits"
                + (f", {len(self.warnings)} warnings" if self.warnings else ""))

    def format(self, max_lines: int = 50) -> str:
        """A readable multi-line report (problems first, then warnings)."""
        lines = [self.summary()]
        for title, items in (("problems", self.problems), ("warnings", self.warnings)):
            if not items:
                continue
            lines.append(f"{title}:")
            for p in items[:max_lines]:
                lines.append(f"  - {p}")
            if len(items) > max_lines:
                lines.append(f"  ... and {len(items) - max_lines} more")
        return "\n".join(lines)


class Recorder:
    """Collects problems and warnings for one file into its :class:`ValidationReport`.

    :param path: the file being checked, named in the report and in read errors.
    """

    def __init__(self, path: Path):
        self.path = path
        self.report = ValidationReport(path=str(path))

    def fail(self, episode: str | None, fld: str, msg: str) -> None:
        # one line each: a value quoted in the message (a numpy array's repr) may span several
        self.report.problems.append(Problem(episode, fld, " ".join(str(msg).split())[:500]))

    def warn(self, episode: str | None, fld: str, msg: str) -> None:
        self.report.warnings.append(Problem(episode, fld, " ".join(str(msg).split())[:500]))

    def read(self, ds: h5py.Dataset, eid: str | None, fld: str, sel: Any = ()) -> np.ndarray:
        """Read a dataset as an array; a group in its place or an unreadable chunk is unreadable input
        (SurgkitError, exit 2)."""
        where = f"episodes/{eid}/{fld}" if eid is not None else fld
        if not isinstance(ds, h5py.Dataset):
            raise SurgkitError(f"is a {type(ds).__name__}, expected a dataset", path=self.path, field=where)
        try:
            return np.asarray(ds[sel])  # a scalar dataset reads as a Python scalar or bytes
        except (OSError, ValueError, TypeError, MemoryError) as e:
            raise SurgkitError(f"cannot read dataset ({' '.join(str(e).split())[:120]})",
                               path=self.path, field=where) from None

    def group(self, g: h5py.Group, name: str, eid: str | None) -> h5py.Group | None:
        """``g[name]`` when it is a group; otherwise the problem is recorded and None returned."""
        sub = g[name]
        if isinstance(sub, h5py.Group):
            return sub
        self.fail(eid, name, f"is a {type(sub).__name__}, expected a group")
        return None

    def finite(self, eid: str, fld: str, a: np.ndarray) -> None:
        if a.dtype.kind not in "fc":
            return
        bad = ~np.isfinite(a)
        if bad.any():
            idx = np.unravel_index(int(np.argmax(bad)), a.shape)
            kind = "NaN" if np.isnan(a[idx]) else "inf"
            where = f"row {idx[0]}" + (f", column {idx[1]}" if len(idx) > 1 else "")
            self.fail(eid, fld, f"{int(bad.sum())} NaN/inf values, first {kind} at {where}")
