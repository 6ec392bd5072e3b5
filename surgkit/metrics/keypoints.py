"""Keypoint scores: seed 002's P^PD=n, in pixels and (through depth and K) in millimetres.

Seed 002 eq. 3 defines the pixel deviation PD as the Euclidean distance between the labelled
location and the prediction scaled back to the original image (its ``k * (x_p - 1/2)`` maps a
heatmap cell to image pixels; predictions given here are already in the stored image's pixels,
so PD is their plain distance). P^PD=n is the fraction of scored keypoints whose PD is *strictly
below* n pixels (Table 4: "an error of less than n pixels").

Scored keypoints are those whose location is labelled (visibility 1 or 2). A labelled keypoint
without a prediction counts as a miss at every n: it stays in the denominator.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError

DEFAULT_PX = (5.0, 10.0, 20.0, 30.0)
DEFAULT_MM = (1.0, 2.0, 5.0)


def threshold_key(n: float) -> str:
    """JSON key of threshold ``n``: ``5`` -> "5", ``2.5`` -> "2.5"."""
    return f"{float(n):g}"


def parse_thresholds(text: str | Sequence[float] | None, default: Sequence[float] = DEFAULT_PX,
                     option: str = "--pd-px") -> tuple[float, ...]:
    """``"5,10,20"`` (or a sequence) -> positive finite thresholds, in the order given."""
    if text is None:
        return tuple(default)
    parts = [p.strip() for p in text.split(",") if p.strip()] if isinstance(text, str) else list(text)
    try:
        vals = tuple(float(p) for p in parts)
    except (TypeError, ValueError):
        raise SurgkitError(f"thresholds must be numbers like 5,10,20,30, got {text!r}", field=option) from None
    if not vals or any(not np.isfinite(v) or v <= 0 for v in vals):
        raise SurgkitError(f"thresholds must be positive numbers, got {text!r}", field=option)
    return vals


def fractions_below(err: np.ndarray, thresholds: Sequence[float]) -> dict[str, float | None]:
    """Fraction of ``err`` strictly below each threshold; a miss is ``inf`` (never below)."""
    err = np.asarray(err, dtype=float)
    return {threshold_key(n): (float(np.mean(err < n)) if err.size else None) for n in thresholds}


def pixel_errors(gt_xy: np.ndarray, pred_xy: np.ndarray) -> np.ndarray:
    """Euclidean pixel error per keypoint; ``inf`` where the prediction is missing (NaN)."""
    d = np.linalg.norm(np.asarray(pred_xy, float) - np.asarray(gt_xy, float), axis=-1)
    return np.where(np.isfinite(d), d, np.inf)


def pd_scores(gt_xy: np.ndarray, visible: np.ndarray, pred_xy: np.ndarray,
              thresholds_px: Sequence[float] = DEFAULT_PX, names: Sequence[str] | None = None) -> dict[str, Any]:
    """P^PD=n over every labelled keypoint, overall and per keypoint.

    :param gt_xy: (M, K, 2) labelled locations in px.
    :param visible: (M, K) 0 not labelled, 1 labelled but occluded, 2 visible.
    :param pred_xy: (M, K, 2) predictions in px, NaN where none was given.
    :param names: K keypoint names (default their indices).
    :returns: ``pd_px`` (threshold key -> fraction), ``n`` (labelled keypoints scored), ``n_missing``,
        ``mean_px`` / ``median_px`` (over predicted keypoints), ``per_keypoint`` rows, and
        ``errors_px`` (finite errors, for the histogram).
    """
    gt_xy, pred_xy = np.asarray(gt_xy, float), np.asarray(pred_xy, float)
    lab = np.isin(np.asarray(visible), (1, 2))
    err = pixel_errors(gt_xy, pred_xy)
    k = gt_xy.shape[1] if gt_xy.ndim == 3 else 0
    names = list(names) if names else [str(i) for i in range(k)]

    def block(e: np.ndarray) -> dict[str, Any]:
        fin = e[np.isfinite(e)]
        return {"pd_px": fractions_below(e, thresholds_px), "n": int(e.size), "n_missing": int(e.size - fin.size),
                "mean_px": float(fin.mean()) if fin.size else None,
                "median_px": float(np.median(fin)) if fin.size else None}

    out = block(err[lab])
    out["per_keypoint"] = [{"keypoint": names[j], "index": j, **block(err[:, j][lab[:, j]])} for j in range(k)]
    out["errors_px"] = err[lab][np.isfinite(err[lab])]
    return out


def pd_mm_scores(gt_xyz_m: np.ndarray, pred_xyz_m: np.ndarray,
                 thresholds_mm: Sequence[float] = DEFAULT_MM) -> dict[str, Any]:
    """P^PD=n in millimetres of 3D distance between lifted points.

    :param gt_xyz_m: (N, 3) labelled keypoints lifted to the camera frame, metres.
    :param pred_xyz_m: (N, 3) predictions lifted the same way; NaN rows (no prediction, or no depth
        under it) count as misses.
    :returns: ``pd_mm`` (threshold key -> fraction), ``n``, ``n_missing``, ``mean_mm``, ``median_mm``.
    """
    d_mm = pixel_errors(gt_xyz_m, pred_xyz_m) * 1000.0
    fin = d_mm[np.isfinite(d_mm)]
    return {"pd_mm": fractions_below(d_mm, thresholds_mm), "n": int(d_mm.size), "n_missing": int(d_mm.size - fin.size),
            "mean_mm": float(fin.mean()) if fin.size else None,
            "median_mm": float(np.median(fin)) if fin.size else None}


def plot_errors(errors_px: np.ndarray, thresholds_px: Sequence[float], path: str | Path, n_missing: int = 0,
                title: str = "") -> None:
    """Histogram of pixel errors with the P^PD thresholds marked, as a PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    e = np.asarray(errors_px, float)
    fig, ax = plt.subplots(figsize=(6, 3.6))
    top = max([*thresholds_px, float(e.max()) if e.size else 1.0]) * 1.05
    ax.hist(e, bins=40, range=(0, top), color="tab:blue")
    for n in thresholds_px:
        ax.axvline(n, color="tab:red", lw=0.8, ls="--")
    ax.set(xlabel="pixel error", ylabel="keypoints",
           title=title or f"pixel errors (n={e.size} predicted, {n_missing} missing)")
    fig.tight_layout()
    fig.savefig(path, format="png", dpi=100)
    plt.close(fig)
