"""Euclidean position-error metrics of seed 000 §4 (Figs. 5 and 9).

Pure functions on arrays in metres; reports are in millimetres. The paper scores
each network by the Euclidean distance between its predicted ECM tip and the
recorded one and counts the frames at or below 1 mm and 1 cm.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from surgkit.core.geometry import KEYHOLE_M

FIELDS = ("n", "within_1mm", "within_10mm", "median_mm", "p95_mm", "max_mm", "mean_mm")


def distances_mm(pred_m: np.ndarray, true_m: np.ndarray) -> np.ndarray:
    """Per-frame Euclidean distance in mm between (N, 3) predictions and truths in m."""
    return 1000.0 * np.linalg.norm(np.asarray(pred_m, float) - np.asarray(true_m, float), axis=-1)


def zoom_pan_tilt_mm(pred_m: np.ndarray, true_m: np.ndarray, keyhole_m: np.ndarray = KEYHOLE_M
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Split the error into zoom (along the keyhole -> true ECM line) and pan/tilt (perpendicular), mm.

    The ECM tip always lies on a ray from the keyhole (seed 000 §3.5), so motion along
    that ray is insertion (zoom) and motion across it is re-aiming (pan/tilt).
    """
    pred_m, true_m = np.asarray(pred_m, float), np.asarray(true_m, float)
    axis = true_m - np.asarray(keyhole_m, float)
    axis = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-12)
    err = pred_m - true_m
    along = np.sum(err * axis, axis=-1)
    across = err - along[..., None] * axis
    return 1000.0 * np.abs(along), 1000.0 * np.linalg.norm(across, axis=-1)


def summary(err_mm: np.ndarray) -> dict:
    """n, fractions within 1 mm and 10 mm (inclusive, as the paper's "at or below"), and quantiles in mm."""
    e = np.asarray(err_mm, float).reshape(-1)
    n = int(e.size)
    if n == 0:
        return {"n": 0, "within_1mm": None, "within_10mm": None, "median_mm": None, "p95_mm": None,
                "max_mm": None, "mean_mm": None}
    return {
        "n": n,
        "within_1mm": float(np.mean(e <= 1.0)),
        "within_10mm": float(np.mean(e <= 10.0)),
        "median_mm": float(np.median(e)),
        "p95_mm": float(np.percentile(e, 95)),
        "max_mm": float(np.max(e)),
        "mean_mm": float(np.mean(e)),
    }


def full_summary(pred_m: np.ndarray, true_m: np.ndarray, keyhole_m: np.ndarray = KEYHOLE_M) -> dict:
    """:func:`summary` of the full error plus ``zoom`` and ``pan_tilt`` objects."""
    out = summary(distances_mm(pred_m, true_m))
    zoom, pt = zoom_pan_tilt_mm(pred_m, true_m, keyhole_m)
    out["zoom"] = summary(zoom)
    out["pan_tilt"] = summary(pt)
    return out


def persistence_ratio(baseline_err_mm: np.ndarray, model_err_mm: np.ndarray) -> float | None:
    """Mean baseline error / mean model error on the same frames (> 1: the model beats the baseline)."""
    b, m = np.asarray(baseline_err_mm, float), np.asarray(model_err_mm, float)
    if b.size == 0:
        return None
    mm = float(np.mean(m))
    return float(np.mean(b)) / mm if mm > 0 else float("inf")


def histogram_png(err_mm: np.ndarray, path: str | Path, title: str, max_mm: float | None = None,
                  bins: int = 60) -> Path:
    """Error histogram in the style of seed 000 Figs. 5/9: bars at or below 1 mm and 1 cm highlighted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    e = np.asarray(err_mm, float)
    top = float(max_mm if max_mm is not None else max(12.0, np.percentile(e, 99.5) if e.size else 12.0))
    # a bin width that divides 1 mm, so the 1 mm and 1 cm marks fall on bin edges
    width = next((w for w in (0.01, 0.02, 0.05, 0.1, 0.2, 0.25, 0.5) if w >= top / bins), 1.0)
    edges = np.arange(0.0, top + width, width)
    counts, _ = np.histogram(np.clip(e, 0, top), edges)
    centers, width = 0.5 * (edges[1:] + edges[:-1]), edges[1] - edges[0]
    colors = np.where(edges[1:] <= 1.0 + 1e-9, "tab:red", np.where(edges[1:] <= 10.0 + 1e-9, "tab:green", "tab:gray"))
    n1, n10 = int(np.sum(e <= 1.0)), int(np.sum(e <= 10.0))
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.bar(centers, counts, width=width * 0.95, color=colors)
    ax.set_yscale("log")
    ax.set_xlabel("Euclidean error (mm)")
    ax.set_ylabel("frames")
    ax.set_title(title)
    from matplotlib.patches import Patch

    ax.legend(handles=[Patch(color="tab:red", label=f"<= 1 mm: {n1:,} frames"),
                       Patch(color="tab:green", label=f"<= 1 cm: {n10:,} frames"),
                       Patch(color="tab:gray", label=f"total: {e.size:,} frames")], loc="upper right")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    from surgkit.core.fileio import atomic_path

    with atomic_path(path, force=True) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


def terminal_histogram(err_mm: np.ndarray, edges_mm: Sequence[float] = (0.1, 0.3, 1, 3, 10, 30, 100),
                       width: int = 40) -> str:
    """A compact text histogram over log-spaced error bins (mm)."""
    e = np.asarray(err_mm, float)
    lo = [0.0, *edges_mm]
    hi = [*edges_mm, float("inf")]
    counts = [int(np.sum((e > a) & (e <= b))) if a > 0 else int(np.sum(e <= b)) for a, b in zip(lo, hi)]
    peak = max(counts) if counts and max(counts) > 0 else 1
    lines = []
    for a, b, c in zip(lo, hi, counts):
        label = f"<= {b:g} mm" if a == 0 else (f"> {a:g} mm" if b == float("inf") else f"{a:g}-{b:g} mm")
        bar = "#" * int(round(width * c / peak))
        frac = c / e.size if e.size else 0.0
        pct = f"({frac:.1%})"
        lines.append(f"{label:>12} {bar:<{width}} {c:>9,} {pct:>8}")
    return "\n".join(lines)
