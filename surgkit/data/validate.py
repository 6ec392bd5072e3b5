"""``surgkit data validate``: check a surgkit HDF5 file against format version 1.

The checks mirror docs/FORMAT.md.  Every problem names the episode (or ``None``
for file-level problems) and the field, so a reader's author can find the bad
data without opening the file by hand.  A file that cannot be read at all
(missing, not HDF5, truncated, a corrupt chunk) raises :class:`SurgkitError`
instead, because there is nothing to report on.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data.format import KNOWN_FORMAT_VERSIONS, json_attr, open_h5, parse_format_version, read_attr

REQUIRED_FILE_ATTRS = ("format_version", "source_kind")
REQUIRED_EPISODE_ATTRS = ("user", "trial", "source_file", "rate_hz")
SPLIT_TRIPLE = ("train", "valid", "test")
# A box edge may sit exactly on the image border; allow float rounding only.
BOX_TOL_PX = 1e-3
# A step counts as an outlier when it is more than half a nominal period off (a
# dropped frame, a doubled sample, a clock jump).
OUTLIER_REL = 0.5
DEPTH_BLOCK = 64  # frames read at a time when scanning depth maps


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


class _Checker:
    def __init__(self, path: Path, h5: h5py.File, rate_tol: float, max_outlier_frac: float):
        self.path = path
        self.h5 = h5
        self.rate_tol = rate_tol
        self.max_outlier_frac = max_outlier_frac
        self.report = ValidationReport(path=str(path))

    def fail(self, episode: str | None, fld: str, msg: str) -> None:
        self.report.problems.append(Problem(episode, fld, msg))

    def warn(self, episode: str | None, fld: str, msg: str) -> None:
        self.report.warnings.append(Problem(episode, fld, msg))

    def read(self, ds: h5py.Dataset, eid: str | None, fld: str, sel: Any = ()) -> np.ndarray:
        """Read a dataset; an unreadable chunk is unreadable input (SurgkitError, exit 2)."""
        try:
            return ds[sel]
        except (OSError, ValueError, TypeError) as e:
            where = f"episodes/{eid}/{fld}" if eid is not None else fld
            raise SurgkitError(f"cannot read dataset ({' '.join(str(e).split())[:120]})",
                               path=self.path, field=where) from None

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
        cams = self.images(eid, g, n)
        self.annotations(eid, g, cams)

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

    def _finite(self, eid: str, fld: str, a: np.ndarray) -> None:
        if a.dtype.kind not in "fc":
            return
        bad = ~np.isfinite(a)
        if bad.any():
            idx = np.unravel_index(int(np.argmax(bad)), a.shape)
            kind = "NaN" if np.isnan(a[idx]) else "inf"
            where = f"row {idx[0]}" + (f", column {idx[1]}" if len(idx) > 1 else "")
            self.fail(eid, fld, f"{int(bad.sum())} NaN/inf values, first {kind} at {where}")

    def streams(self, eid: str, g: h5py.Group, n: int) -> None:
        if "streams" not in g:
            self.warn(eid, "streams", "episode has no streams group")
            return
        for name, d in g["streams"].items():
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
            self._finite(eid, fld, self.read(d, eid, fld))

    def labels(self, eid: str, g: h5py.Group, n: int) -> None:
        if "labels" not in g:
            return
        for name, d in g["labels"].items():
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

    def images(self, eid: str, g: h5py.Group, n: int) -> dict[str, np.ndarray]:
        """Check image streams; return camera -> (M, 2) valid sizes for the box checks."""
        sizes: dict[str, np.ndarray] = {}
        if "images" not in g:
            return sizes
        for cam, ig in g["images"].items():
            base = f"images/{cam}"
            if not isinstance(ig, h5py.Group) or "rgb" not in ig:
                self.fail(eid, f"{base}/rgb", "missing")
                continue
            rgb = ig["rgb"]
            if rgb.dtype != np.uint8 or rgb.ndim != 4 or rgb.shape[-1] != 3:
                self.fail(eid, f"{base}/rgb", f"must be uint8 (M, H, W, 3), is {rgb.dtype} {rgb.shape}")
                continue
            m, h, w, _ = rgb.shape
            self.report.images += m
            if "frame_index" in ig:
                fi = self.read(ig["frame_index"], eid, f"{base}/frame_index")
                if fi.shape != (m,) or fi.dtype.kind not in "iu":
                    self.fail(eid, f"{base}/frame_index", f"must be ({m},) integers, is {fi.dtype} {fi.shape}")
                else:
                    bad = (fi < -1) | (fi >= n)
                    if bad.any():
                        i = int(np.argmax(bad))
                        self.fail(eid, f"{base}/frame_index", f"{int(bad.sum())} indices outside [-1, {n}), "
                                                              f"first {int(fi[i])} at image {i}")
            if "time_s" in ig:
                ti = self.read(ig["time_s"], eid, f"{base}/time_s")
                if ti.shape != (m,):
                    self.fail(eid, f"{base}/time_s", f"has shape {ti.shape}, expected ({m},)")
                else:
                    self._finite(eid, f"{base}/time_s", ti)
            size = np.tile([h, w], (m, 1))
            if "size_hw" in ig:
                s = self.read(ig["size_hw"], eid, f"{base}/size_hw")
                if s.shape != (m, 2):
                    self.fail(eid, f"{base}/size_hw", f"has shape {s.shape}, expected ({m}, 2)")
                else:
                    bad = (s[:, 0] < 1) | (s[:, 0] > h) | (s[:, 1] < 1) | (s[:, 1] > w)
                    if bad.any():
                        i = int(np.argmax(bad))
                        self.fail(eid, f"{base}/size_hw", f"{int(bad.sum())} sizes outside the stored {h}x{w} "
                                                          f"frame, first {s[i].tolist()} at image {i}")
                    else:
                        size = s
            sizes[cam] = size
            if "depth_m" in ig:
                self.depth(eid, f"{base}/depth_m", ig["depth_m"], (m, h, w))
        return sizes

    def depth(self, eid: str, fld: str, d: h5py.Dataset, shape: tuple[int, int, int]) -> None:
        if d.shape != shape:
            self.fail(eid, fld, f"has shape {d.shape}, expected {shape} like rgb without channels")
            return
        if d.dtype.kind != "f":
            self.fail(eid, fld, f"must be float metres, has dtype {d.dtype}")
            return
        n_bad = n_neg = 0
        first = None
        for s in range(0, shape[0], DEPTH_BLOCK):
            block = self.read(d, eid, fld, np.s_[s:s + DEPTH_BLOCK])
            bad = ~np.isfinite(block)
            if bad.any() and first is None:
                first = s + int(np.argwhere(bad)[0][0])
            n_bad += int(bad.sum())
            n_neg += int((block[~bad] < 0).sum())
        if n_bad:
            self.fail(eid, fld, f"{n_bad} NaN/inf depth values, first in image {first}")
        if n_neg:
            self.fail(eid, fld, f"{n_neg} negative depth values (metres must be >= 0)")

    def annotations(self, eid: str, g: h5py.Group, sizes: dict[str, np.ndarray]) -> None:
        if "annotations" not in g:
            return
        ag = g["annotations"]
        cam = str(read_attr(ag.attrs.get("camera", "main")))
        if "boxes_xyxy_px" in ag:
            self.boxes(eid, ag, cam, sizes)
        if "keypoints_px" in ag:
            self.keypoints(eid, ag, cam, sizes)

    def boxes(self, eid: str, ag: h5py.Group, cam: str, sizes: dict[str, np.ndarray]) -> None:
        base = "annotations"
        b = self.read(ag["boxes_xyxy_px"], eid, f"{base}/boxes_xyxy_px")
        if b.ndim != 2 or b.shape[1] != 4:
            self.fail(eid, f"{base}/boxes_xyxy_px", f"must be (B, 4), is {b.shape}")
            return
        nb = len(b)
        self.report.boxes += nb
        arrs = {}
        for k in ("boxes_frame", "boxes_class"):
            if k not in ag:
                self.fail(eid, f"{base}/{k}", "missing (required with boxes_xyxy_px)")
                return
            a = self.read(ag[k], eid, f"{base}/{k}")
            if a.shape != (nb,) or a.dtype.kind not in "iu":
                self.fail(eid, f"{base}/{k}", f"must be ({nb},) integers, is {a.dtype} {a.shape}")
                return
            arrs[k] = a.astype(np.int64)
        names = json_attr(ag.attrs, "class_names", [])
        if not isinstance(names, list):
            self.fail(eid, f"{base}/class_names", "attribute is not a JSON list")
            names = []
        cls = arrs["boxes_class"]
        bad = (cls < 0) | (cls >= len(names))
        if bad.any():
            i = int(np.argmax(bad))
            self.fail(eid, f"{base}/boxes_class", f"{int(bad.sum())} classes outside [0, {len(names)}), first "
                                                  f"{int(cls[i])} at box {i}")
        if not np.isfinite(b).all():
            self._finite(eid, f"{base}/boxes_xyxy_px", b)
            return
        inv = (b[:, 2] < b[:, 0]) | (b[:, 3] < b[:, 1])
        if inv.any():
            i = int(np.argmax(inv))
            self.fail(eid, f"{base}/boxes_xyxy_px", f"{int(inv.sum())} boxes with x2 < x1 or y2 < y1, first box "
                                                    f"{i} {b[i].tolist()}")
        if cam not in sizes:
            if nb:
                self.fail(eid, f"{base}/camera", f"boxes refer to camera {cam!r} but the episode has no such "
                                                 f"images (has {sorted(sizes)})")
            return
        size = sizes[cam]
        fr = arrs["boxes_frame"]
        badf = (fr < 0) | (fr >= len(size))
        if badf.any():
            i = int(np.argmax(badf))
            self.fail(eid, f"{base}/boxes_frame", f"{int(badf.sum())} image indices outside [0, {len(size)}), "
                                                  f"first {int(fr[i])} at box {i}")
        ok = ~badf
        if not ok.any():
            return
        hw = size[np.where(ok, fr, 0)]
        out = ok & ((b[:, 0] < -BOX_TOL_PX) | (b[:, 1] < -BOX_TOL_PX)
                    | (b[:, 2] > hw[:, 1] + BOX_TOL_PX) | (b[:, 3] > hw[:, 0] + BOX_TOL_PX))
        if out.any():
            i = int(np.argmax(out))
            self.fail(eid, f"{base}/boxes_xyxy_px", f"{int(out.sum())} boxes outside their image, first box {i} "
                                                    f"{np.round(b[i], 2).tolist()} on image {int(fr[i])} of "
                                                    f"size {int(hw[i, 1])}x{int(hw[i, 0])} (WxH)")

    def keypoints(self, eid: str, ag: h5py.Group, cam: str, sizes: dict[str, np.ndarray]) -> None:
        base = "annotations"
        kp = self.read(ag["keypoints_px"], eid, f"{base}/keypoints_px")
        if kp.ndim != 3 or kp.shape[2] != 2:
            self.fail(eid, f"{base}/keypoints_px", f"must be (M, K, 2), is {kp.shape}")
            return
        if "keypoints_visible" not in ag:
            self.fail(eid, f"{base}/keypoints_visible", "missing (required with keypoints_px)")
            return
        vis = self.read(ag["keypoints_visible"], eid, f"{base}/keypoints_visible")
        if vis.shape != kp.shape[:2]:
            self.fail(eid, f"{base}/keypoints_visible", f"has shape {vis.shape}, expected {kp.shape[:2]}")
            return
        badv = ~np.isin(vis, (0, 1, 2))
        if badv.any():
            self.fail(eid, f"{base}/keypoints_visible", f"{int(badv.sum())} values not in {{0, 1, 2}}")
            return
        if cam not in sizes or len(sizes[cam]) != kp.shape[0]:
            have = len(sizes[cam]) if cam in sizes else 0
            self.fail(eid, f"{base}/keypoints_px", f"{kp.shape[0]} keypoint rows but camera {cam!r} has {have} images")
            return
        hw = sizes[cam][:, None, :]
        shown = vis > 0
        with np.errstate(invalid="ignore"):
            out = shown & ~((kp[..., 0] >= -BOX_TOL_PX) & (kp[..., 1] >= -BOX_TOL_PX)
                            & (kp[..., 0] <= hw[..., 1] + BOX_TOL_PX) & (kp[..., 1] <= hw[..., 0] + BOX_TOL_PX))
        if out.any():
            i, k = (int(v) for v in np.argwhere(out)[0])
            self.fail(eid, f"{base}/keypoints_px", f"{int(out.sum())} visible keypoints outside their image (or "
                                                   f"non-finite), first image {i} keypoint {k} {kp[i, k].tolist()}")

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

        self.h5["mask"].visititems(visit)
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
    """Check ``path`` against the surgkit format v1 and return a :class:`ValidationReport`.

    :param rate_tol: allowed relative difference between the median time step and ``1 / rate_hz``.
    :param max_outlier_frac: allowed fraction of steps more than half a period off nominal.
    :raises SurgkitError: when the file cannot be read at all.
    """
    path = Path(path)
    if not (rate_tol >= 0):
        raise SurgkitError(f"rate tolerance must be >= 0, got {rate_tol}", field="--rate-tol")
    if not (0 <= max_outlier_frac <= 1):
        raise SurgkitError(f"outlier fraction must be in [0, 1], got {max_outlier_frac}", field="--max-outliers")
    with open_h5(path) as h5:
        return _Checker(path, h5, rate_tol, max_outlier_frac).run()
