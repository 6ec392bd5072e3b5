"""Closed-loop camera figures: pure functions from recorded arrays to numbers.

Definitions (``N`` frames, one per 100 Hz tick; ``dt`` = 0.01 s):

- ``frames``: N.
- ``frames_any_tool_in_view`` / ``frames_both_tools_in_view``: frames where at least one /
  both tool tips project, through the endoscope's pinhole intrinsics
  (:class:`surgkit.core.geometry.CameraModel`), in front of the camera and inside the image
  (0 <= u < width, 0 <= v < height).  Pure geometry: occlusion is ignored (a test checks
  the count against a segmentation render on poses without occlusion).
- ``ecm_path_m``: length of the camera tip's path, sum of |x[k+1] - x[k]|.
- ``ecm_jerk``: mean squared jerk of the camera tip, the mean over k of
  |d^3x/dt^3|^2 with the third derivative from third finite differences,
  (x[k+3] - 3 x[k+2] + 3 x[k+1] - x[k]) / dt^3 (exact for a cubic).  Units m^2/s^6.
- ``mean_tool_offset_px``: mean distance in pixels of the projected tool midpoint from the
  image centre, over frames where the midpoint is in front of the camera (``tool_offset_n``);
  ``p95_tool_offset_px`` its 95th percentile, and ``*_tool_offset_frac`` both as a fraction of
  the image width.  ``tool_offset_hist`` counts the offsets in :data:`OFFSET_BIN_PX` bins from
  0 (the last bin takes everything beyond, trailing empty bins dropped), so that episodes pool
  into an exact-to-the-bin percentile.
- ``zoom_m``: camera-to-midpoint distance (mean, std, min, max, n), metres.
- ``blind_frames``: frames where the controller gave no output (the ECM held its last command).
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from surgkit.core.geometry import CameraModel

JERK_UNIT = "m^2/s^6"
OFFSET_BIN_PX = 0.5
OFFSET_BINS = 1280  # 0-640 px; the last bin also holds every larger offset


def tools_in_view(tips_w: np.ndarray, cam_pos_w: np.ndarray, R_wc: np.ndarray, camera: CameraModel) -> np.ndarray:
    """(N, K) bool: tip k of frame n projects inside the image, in front of the camera.

    :param tips_w: (N, K, 3) tool tips, world frame.
    :param cam_pos_w: (N, 3) camera centres.
    :param R_wc: (N, 3, 3) camera-to-world rotations (OpenCV axes).
    """
    tips_w = np.asarray(tips_w, float)
    return camera.in_view(tips_w, np.asarray(cam_pos_w, float)[:, None, :], np.asarray(R_wc, float))


def path_length(x: np.ndarray) -> float:
    """Sum of the Euclidean steps of an (N, D) path (0 for N < 2)."""
    x = np.asarray(x, float)
    if len(x) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(x, axis=0), axis=1).sum())


def mean_squared_jerk(x: np.ndarray, dt: float) -> tuple[float, int]:
    """(mean |d^3x/dt^3|^2, n) from third finite differences; (nan, 0) for N < 4."""
    x = np.asarray(x, float)
    if x.ndim == 1:
        x = x[:, None]
    if len(x) < 4:
        return float("nan"), 0
    j = np.diff(x, n=3, axis=0) / dt ** 3
    return float(np.mean(np.sum(j * j, axis=1))), int(len(j))


def tool_offset_px(mid_w: np.ndarray, cam_pos_w: np.ndarray, R_wc: np.ndarray, camera: CameraModel) -> np.ndarray:
    """(N,) pixel distance of the projected midpoint from the image centre (nan behind the camera)."""
    uv, front = camera.project(np.asarray(mid_w, float)[:, None, :], np.asarray(cam_pos_w, float)[:, None, :],
                               np.asarray(R_wc, float))
    d = np.hypot(uv[:, 0, 0] - camera.cx, uv[:, 0, 1] - camera.cy)
    return np.where(front[:, 0], d, np.nan)


def offset_histogram(off_px: np.ndarray) -> list[int]:
    """Counts of finite offsets in :data:`OFFSET_BIN_PX` bins (see module doc), trailing zeros dropped."""
    off = np.asarray(off_px, float)
    off = off[np.isfinite(off)]
    idx = np.minimum((off / OFFSET_BIN_PX).astype(np.int64), OFFSET_BINS - 1)
    counts = np.bincount(idx, minlength=1)
    nz = np.flatnonzero(counts)
    return counts[: nz[-1] + 1].tolist() if len(nz) else []


def histogram_quantile(counts: Sequence[int], q: float) -> float:
    """The ``q`` quantile of :func:`offset_histogram` counts: the upper edge of the bin where the
    cumulative count first reaches ``q`` of the total (nan when empty)."""
    c = np.cumsum(np.asarray(counts, np.int64))
    if not len(c) or c[-1] == 0:
        return float("nan")
    k = int(np.searchsorted(c, q * c[-1], side="left"))
    return float((k + 1) * OFFSET_BIN_PX)


def _pool_hists(hists: Sequence[Sequence[int]]) -> list[int]:
    n = max((len(h) for h in hists), default=0)
    tot = np.zeros(n, np.int64)
    for h in hists:
        tot[: len(h)] += np.asarray(h, np.int64)
    return tot.tolist()


def longest_run(mask: np.ndarray) -> int:
    """Length of the longest run of True in a 1-D bool array."""
    best = cur = 0
    for v in np.asarray(mask, bool):
        cur = cur + 1 if v else 0
        best = max(best, cur)
    return best


def _stats(x: np.ndarray) -> dict[str, float]:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if not len(x):
        return {"mean": float("nan"), "std": float("nan"), "min": float("nan"), "max": float("nan"), "n": 0}
    return {"mean": float(x.mean()), "std": float(x.std()), "min": float(x.min()), "max": float(x.max()), "n": int(len(x))}


def episode_figures(psm1: np.ndarray, psm2: np.ndarray, ecm_tip: np.ndarray, cam_pos: np.ndarray, R_wc: np.ndarray,
                    blind: np.ndarray, dt: float, camera: CameraModel, ik_clamped: np.ndarray | None = None) -> dict[str, Any]:
    """All figures of one episode (see module doc)."""
    tips = np.stack([psm1, psm2], axis=1)
    iv = tools_in_view(tips, cam_pos, R_wc, camera)
    n = int(len(psm1))
    any_v, both_v = iv.any(axis=1), iv.all(axis=1)
    mid = 0.5 * (np.asarray(psm1) + np.asarray(psm2))
    off = tool_offset_px(mid, cam_pos, R_wc, camera)
    jerk, n_jerk = mean_squared_jerk(ecm_tip, dt)
    zoom = np.linalg.norm(mid - np.asarray(cam_pos), axis=1)
    off_ok = off[np.isfinite(off)]
    hist = offset_histogram(off_ok)
    mean_off = float(off_ok.mean()) if len(off_ok) else float("nan")
    p95 = histogram_quantile(hist, 0.95)
    return {
        "frames": n,
        "frames_any_tool_in_view": int(any_v.sum()),
        "frames_both_tools_in_view": int(both_v.sum()),
        "frac_any_tool_in_view": float(any_v.mean()) if n else float("nan"),
        "frac_both_tools_in_view": float(both_v.mean()) if n else float("nan"),
        "frames_psm1_in_view": int(iv[:, 0].sum()),
        "frames_psm2_in_view": int(iv[:, 1].sum()),
        "longest_no_tool_frames": longest_run(~any_v),
        "ecm_path_m": path_length(ecm_tip),
        "ecm_jerk": jerk,
        "ecm_jerk_n": n_jerk,
        "mean_tool_offset_px": mean_off,
        "p95_tool_offset_px": p95,
        "mean_tool_offset_frac": mean_off / camera.width_px,
        "p95_tool_offset_frac": p95 / camera.width_px,
        "tool_offset_n": int(len(off_ok)),
        "tool_offset_hist": hist,
        "zoom_m": _stats(zoom),
        "blind_frames": int(np.asarray(blind, bool).sum()),
        "ik_clamped_frames": int(np.asarray(ik_clamped, bool).sum()) if ik_clamped is not None else 0,
    }


def combine(figs: Sequence[dict[str, Any]], width_px: float | None = None) -> dict[str, Any]:
    """Totals over episodes: counts and paths add; jerk, offset and zoom are pooled by their n, the
    offset percentile by its histogram (``width_px`` gives the image-fraction keys)."""
    if not figs:
        return {"frames": 0}
    out: dict[str, Any] = {}
    for k in ("frames", "frames_any_tool_in_view", "frames_both_tools_in_view", "frames_psm1_in_view",
              "frames_psm2_in_view", "blind_frames", "ik_clamped_frames", "ecm_jerk_n", "tool_offset_n"):
        out[k] = int(sum(f[k] for f in figs))
    n = out["frames"]
    out["frac_any_tool_in_view"] = out["frames_any_tool_in_view"] / n if n else float("nan")
    out["frac_both_tools_in_view"] = out["frames_both_tools_in_view"] / n if n else float("nan")
    out["longest_no_tool_frames"] = max(f["longest_no_tool_frames"] for f in figs)
    out["ecm_path_m"] = float(sum(f["ecm_path_m"] for f in figs))

    def pooled(key: str, nkey: str) -> float:
        w = [(f[key], f[nkey]) for f in figs if f[nkey] > 0]
        tot = sum(m for _, m in w)
        return float(sum(v * m for v, m in w) / tot) if tot else float("nan")

    out["ecm_jerk"] = pooled("ecm_jerk", "ecm_jerk_n")
    out["mean_tool_offset_px"] = pooled("mean_tool_offset_px", "tool_offset_n")
    hists = [f["tool_offset_hist"] for f in figs if "tool_offset_hist" in f]
    if len(hists) == len(figs):
        out["tool_offset_hist"] = _pool_hists(hists)
        out["p95_tool_offset_px"] = histogram_quantile(out["tool_offset_hist"], 0.95)
        if width_px:
            out["mean_tool_offset_frac"] = out["mean_tool_offset_px"] / width_px
            out["p95_tool_offset_frac"] = out["p95_tool_offset_px"] / width_px
    zs = [f["zoom_m"] for f in figs if f["zoom_m"]["n"] > 0]
    nz = sum(z["n"] for z in zs)
    if nz:
        mean = sum(z["mean"] * z["n"] for z in zs) / nz
        second = sum((z["std"] ** 2 + z["mean"] ** 2) * z["n"] for z in zs) / nz
        out["zoom_m"] = {"mean": float(mean), "std": float(np.sqrt(max(second - mean * mean, 0.0))),
                         "min": float(min(z["min"] for z in zs)), "max": float(max(z["max"] for z in zs)), "n": int(nz)}
    else:
        out["zoom_m"] = _stats(np.array([]))
    return out


TIMING_KEYS = frozenset({"wall_s", "ticks_per_s", "realtime_factor", "workers"})


def without_timings(figures: Any) -> Any:
    """``figures`` (a run's JSON, nested) without the keys that measure this machine's speed or
    the worker count: what must be the same for ``--workers 1`` and ``--workers N``."""
    if isinstance(figures, dict):
        return {k: without_timings(v) for k, v in figures.items() if k not in TIMING_KEYS}
    if isinstance(figures, list):
        return [without_timings(v) for v in figures]
    return figures
