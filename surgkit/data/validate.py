"""``surgkit data validate``: check a surgkit HDF5 file against format versions 2 and 1.

The checks mirror docs/FORMAT.md.  Every problem names the episode (or ``None``
for file-level problems) and the field, so a reader's author can find the bad
data without opening the file by hand.  A file that cannot be read at all
(missing, not HDF5, truncated, a corrupt chunk) raises :class:`SurgkitError`
instead, because there is nothing to report on.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import h5py
import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data.format import KNOWN_FORMAT_VERSIONS, json_attr, open_h5, parse_format_version, read_attr
from surgkit.data.h5io import layout_errors
from surgkit.data.validate_images import BOX_TOL_PX, DEPTH_BLOCK, check_annotations, check_images
from surgkit.data.validate_report import Problem, Recorder, ValidationReport

__all__ = ["BOX_TOL_PX", "DEPTH_BLOCK", "OUTLIER_REL", "REQUIRED_EPISODE_ATTRS", "REQUIRED_FILE_ATTRS",
           "SPLIT_TRIPLE", "Problem", "ValidationReport", "validate_file"]

REQUIRED_FILE_ATTRS = ("format_version", "source_kind")
REQUIRED_EPISODE_ATTRS = ("user", "trial", "source_file", "rate_hz")
SPLIT_TRIPLE = ("train", "valid", "test")
# A step counts as an outlier when it is more than half a nominal period off (a
# dropped frame, a doubled sample, a clock jump).
OUTLIER_REL = 0.5


class _Checker(Recorder):
    """The file, episode, time, stream, label and split checks; images and annotations are in
    :mod:`surgkit.data.validate_images`."""

    def __init__(self, path: Path, h5: h5py.File, rate_tol: float, max_outlier_frac: float):
        super().__init__(path)
        self.h5 = h5
        self.rate_tol = rate_tol
        self.max_outlier_frac = max_outlier_frac
        self.current: str | None = None  # the episode being checked, for read errors

    # -- file level -------------------------------------------------------------------------------
    def file_attrs(self) -> bool:
        """Return False when the file cannot be interpreted further."""
        self.report.checks.append("file attrs")
        attrs = self.h5.attrs
        for k in REQUIRED_FILE_ATTRS:
            if k not in attrs:
                self.fail(None, k, "required file attribute is missing")
        if "format_version" in attrs:
            v = parse_format_version(attrs["format_version"])
            if v is None or v not in KNOWN_FORMAT_VERSIONS:
                self.fail(None, "format_version",
                          f"unknown format_version {read_attr(attrs['format_version'])!r} "
                          f"(known: {list(KNOWN_FORMAT_VERSIONS)})")
                return False
        if "episodes" not in self.h5 or not isinstance(self.h5["episodes"], h5py.Group):
            self.fail(None, "episodes", "the file has no /episodes group")
            return False
        if "format_version" not in attrs:
            return False
        return True

    # -- episodes ---------------------------------------------------------------------------------
    def episode(self, eid: str, g: h5py.Group) -> None:
        self.current = eid
        if not isinstance(g, h5py.Group):
            self.fail(eid, "episode", "is not a group")
            return
        self.report.episodes += 1
        for k in REQUIRED_EPISODE_ATTRS:
            if k not in g.attrs:
                self.fail(eid, k, "required episode attribute is missing")
        if "time_s" not in g:
            self.fail(eid, "time_s", "missing")
            return
        t = self.read(g["time_s"], eid, "time_s")
        n = int(t.shape[0]) if t.ndim >= 1 else 0
        self.report.frames += n
        if self.time(eid, t):
            self.rate(eid, g, t)
        self.streams(eid, g, n)
        self.labels(eid, g, n)
        cams = check_images(self, eid, g, n)
        check_annotations(self, eid, g, cams)

    def time(self, eid: str, t: np.ndarray) -> bool:
        if t.ndim != 1:
            self.fail(eid, "time_s", f"must be 1-D, has shape {t.shape}")
            return False
        if t.dtype.kind != "f":
            self.fail(eid, "time_s", f"must be float seconds, has dtype {t.dtype}")
            return False
        bad = ~np.isfinite(t)
        if bad.any():
            i = int(np.argmax(bad))
            self.fail(eid, "time_s", f"{int(bad.sum())} non-finite values, first at index {i} ({t[i]})")
            return False
        if len(t) >= 2:
            dt = np.diff(t)
            nonpos = dt <= 0
            if nonpos.any():
                i = int(np.argmax(nonpos))
                self.fail(eid, "time_s", f"not strictly increasing: {int(nonpos.sum())} steps <= 0, first at "
                                         f"index {i + 1} ({t[i]:.6g} s -> {t[i + 1]:.6g} s)")
                return False
        return True

    def rate(self, eid: str, g: h5py.Group, t: np.ndarray) -> None:
        if "rate_hz" not in g.attrs:
            return
        r = read_attr(g.attrs["rate_hz"])
        try:
            rate = float(r)
        except (TypeError, ValueError):
            self.fail(eid, "rate_hz", f"is not a number: {r!r}")
            return
        if not np.isfinite(rate) or rate < 0:
            self.fail(eid, "rate_hz", f"must be a finite number >= 0, got {rate}")
            return
        if rate == 0 or len(t) < 3:
            return  # rate_hz = 0 documents an irregular clock (e.g. a folder of still images)
        nominal = 1.0 / rate
        dt = np.diff(t)
        med = float(np.median(dt))
        rel = abs(med - nominal) / nominal
        if rel > self.rate_tol:
            self.fail(eid, "rate_hz", f"median time step {med * 1e3:.4g} ms is {rel:.1%} off the nominal "
                                      f"{nominal * 1e3:.4g} ms of rate_hz={rate:g} (tolerance {self.rate_tol:.1%})")
            return
        out = np.abs(dt / nominal - 1.0) > OUTLIER_REL
        frac = float(out.mean())
        if frac > self.max_outlier_frac:
            i = int(np.argmax(out))
            self.fail(eid, "time_s", f"{int(out.sum())} of {len(dt)} steps ({frac:.2%}) are more than "
                                     f"{OUTLIER_REL:.0%} off the nominal {nominal * 1e3:.4g} ms (allowed "
                                     f"{self.max_outlier_frac:.2%}); first at index {i + 1} ({dt[i] * 1e3:.4g} ms)")

    def streams(self, eid: str, g: h5py.Group, n: int) -> None:
        if "streams" not in g:
            self.warn(eid, "streams", "episode has no streams group")
            return
        sg = self.group(g, "streams", eid)
        for name, d in (sg.items() if sg is not None else ()):
            fld = f"streams/{name}"
            if not isinstance(d, h5py.Dataset):
                self.fail(eid, fld, "is not a dataset")
                continue
            if d.ndim == 0 or d.shape[0] != n:
                self.fail(eid, fld, f"has shape {d.shape} but time_s has {n} frames")
                continue
            if d.dtype.kind not in "fiub":
                self.fail(eid, fld, f"must be numeric, has dtype {d.dtype}")
                continue
            if "unit" not in d.attrs:
                self.warn(eid, fld, "no 'unit' attribute")
            cols = json_attr(d.attrs, "columns")
            width = int(np.prod(d.shape[1:])) if d.ndim > 1 else 1
            if isinstance(cols, list) and cols and len(cols) != width:
                self.fail(eid, fld, f"'columns' attribute names {len(cols)} columns but the data has {width}")
            self.finite(eid, fld, self.read(d, eid, fld))

    def labels(self, eid: str, g: h5py.Group, n: int) -> None:
        if "labels" not in g:
            return
        lg = self.group(g, "labels", eid)
        for name, d in (lg.items() if lg is not None else ()):
            fld = f"labels/{name}"
            if not isinstance(d, h5py.Dataset):
                self.fail(eid, fld, "is not a dataset")
                continue
            if d.shape != (n,):
                self.fail(eid, fld, f"has shape {d.shape}, expected ({n},) like time_s")
                continue
            if d.dtype.kind not in "iu":
                self.fail(eid, fld, f"label codes must be integers, have dtype {d.dtype}")
                continue
            names = json_attr(d.attrs, "names")
            if not isinstance(names, list) or not all(isinstance(x, str) for x in names):
                self.fail(eid, fld, "'names' attribute missing or not a JSON list of strings")
                continue
            codes = self.read(d, eid, fld).astype(np.int64)
            bad = (codes < -1) | (codes >= len(names))
            if bad.any():
                i = int(np.argmax(bad))
                self.fail(eid, fld, f"{int(bad.sum())} codes outside [-1, {len(names)}), first {int(codes[i])} "
                                    f"at frame {i} (names: {names})")

    # -- splits -----------------------------------------------------------------------------------
    def splits(self, ids: set[str]) -> None:
        if "mask" not in self.h5:
            return
        self.report.checks.append("splits")
        found: dict[str, list[str]] = {}

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset):
                found[name] = []
                try:
                    raw = obj[()]
                except (OSError, ValueError, TypeError):
                    raise SurgkitError("cannot read split", path=self.path, field=f"mask/{name}") from None
                vals = np.atleast_1d(raw)
                if obj.ndim != 1 or vals.dtype.kind not in "OSU":
                    self.fail(None, f"mask/{name}", f"must be a 1-D list of episode ids, is {obj.dtype} {obj.shape}")
                    return
                found[name] = [v.decode() if isinstance(v, bytes) else str(v) for v in vals]

        masks = self.group(self.h5, "mask", None)
        if masks is None:
            return
        masks.visititems(visit)
        self.report.splits = len(found)
        for name, members in found.items():
            missing = [m for m in members if m not in ids]
            if missing:
                self.fail(None, f"mask/{name}", f"{len(missing)} unknown episode ids, e.g. {missing[:3]}")
            if len(set(members)) != len(members):
                self.fail(None, f"mask/{name}", "lists an episode more than once")
        # Episodes never straddle train/valid/test, nor a fold's train and test.
        groups = {"": SPLIT_TRIPLE}
        for name in found:
            parts = name.split("/")
            if parts[-1] in SPLIT_TRIPLE and len(parts) > 1:
                groups["/".join(parts[:-1]) + "/"] = SPLIT_TRIPLE
        for prefix in groups:
            present = [(s, set(found[prefix + s])) for s in SPLIT_TRIPLE if prefix + s in found]
            for i in range(len(present)):
                for j in range(i + 1, len(present)):
                    both = present[i][1] & present[j][1]
                    if both:
                        self.fail(None, f"mask/{prefix}{present[i][0]}",
                                  f"shares {len(both)} episodes with mask/{prefix}{present[j][0]}, "
                                  f"e.g. {sorted(both)[:3]}")

    def run(self) -> ValidationReport:
        if not self.file_attrs():
            return self.report
        eps = self.h5["episodes"]
        self.report.checks += ["episode attrs", "time", "rate", "streams", "labels", "images", "annotations"]
        for eid in eps:
            self.episode(eid, eps[eid])
        if not len(eps):
            self.warn(None, "episodes", "the file holds no episodes")
        self.splits(set(eps.keys()))
        return self.report


def validate_file(path: str | Path, rate_tol: float = 0.05, max_outlier_frac: float = 0.01) -> ValidationReport:
    """Check ``path`` against the surgkit format (version 2, or 1) and return a :class:`ValidationReport`.

    :param rate_tol: allowed relative difference between the median time step and ``1 / rate_hz``.
    :param max_outlier_frac: allowed fraction of steps more than half a period off nominal.
    :raises SurgkitError: when the file cannot be read at all.
    """
    path = Path(path)
    if not (rate_tol >= 0):
        raise SurgkitError(f"rate tolerance must be >= 0, got {rate_tol}", field="--rate-tol")
    if not (0 <= max_outlier_frac <= 1):
        raise SurgkitError(f"outlier fraction must be in [0, 1], got {max_outlier_frac}", field="--max-outliers")
    with open_h5(path) as h5:  # refuses links, storage and virtual datasets outside the file (h5safety)
        checker = _Checker(path, h5, rate_tol, max_outlier_frac)
        with layout_errors(path, lambda: f"episodes/{checker.current}" if checker.current else None):
            rep = checker.run()
    from surgkit.core.fileio import stale_temps

    for tmp, pid in stale_temps(path):  # a killed writer's leftover: the next writer removes it
        who = f"process {pid}, which no longer runs" if pid is not None else "an unknown process"
        rep.warnings.append(Problem(None, tmp.name, f"temporary file of {who} ({tmp.stat().st_size:,} bytes) "
                                    "beside the file; remove it"))
    return rep
