"""HNNet's geometry: the 12 x 12 region grid, the crop windows, eq. 1's targets and eq. 3's mapping.

Coordinates are the stored image's pixels in K's convention (pixel (i, j)'s centre is (x, y) =
(j, i); its area spans [j - 1/2, j + 1/2)). A heatmap of stride ``k`` whose cell (0, 0) starts at
the window corner ``(x0, y0)`` (pixel edges, integers) has cell (r, c) covering image pixels
``x0 + k c .. x0 + k (c + 1) - 1``, so its centre is at

    x = x0 + k (c + 1/2) - 1/2,       y = y0 + k (r + 1/2) - 1/2          (seed 002 eq. 3)

which is the paper's ``k (x_p - 1/2)`` with its 1-based cell index ``x_p = c + 1``, shifted by the
window's corner and by half a pixel to pixel-centre coordinates.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Window(NamedTuple):
    """A crop of an image: top-left corner (pixel edges) and size, in the image's pixels."""

    y0: int
    x0: int
    h: int
    w: int


def cell_of(xy: np.ndarray, image_hw: tuple[int, int], grid: int = 12) -> np.ndarray:
    """(..., 2) pixel positions -> (..., 2) int (row, col) of the ``grid`` x ``grid`` cell holding them."""
    xy = np.asarray(xy, float)
    h, w = image_hw
    col = np.floor((xy[..., 0] + 0.5) * grid / w)
    row = np.floor((xy[..., 1] + 0.5) * grid / h)
    return np.clip(np.stack([row, col], -1), 0, grid - 1).astype(np.int64)


def cell_window(cell: tuple[int, int], image_hw: tuple[int, int], grid: int, span_cells: int) -> Window:
    """The ``span_cells`` x ``span_cells`` block of cells centred on ``cell``, moved inside the image.

    The image's sides must be multiples of ``grid``. Near a border the block slides inward rather
    than shrinking, so every crop has the same size (the paper's fixed 256 x 384 crop).
    """
    h, w = image_hw
    ch, cw = h // grid, w // grid
    half = span_cells // 2
    r0 = int(np.clip(int(cell[0]) - half, 0, grid - span_cells))
    c0 = int(np.clip(int(cell[1]) - half, 0, grid - span_cells))
    return Window(r0 * ch, c0 * cw, span_cells * ch, span_cells * cw)


def cell_centres(window: Window, k: float, shape_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Image x (cols) and y (rows) of the heatmap cells' centres (eq. 3)."""
    xs = window.x0 + k * (np.arange(shape_hw[1]) + 0.5) - 0.5
    ys = window.y0 + k * (np.arange(shape_hw[0]) + 0.5) - 0.5
    return xs, ys


def gaussian_target(xy: np.ndarray, window: Window, k: float, shape_hw: tuple[int, int], sigma_px: float) -> np.ndarray:
    """Eq. 1: ``S(x) = exp(-||x - x_j||^2 / sigma^2)`` at every heatmap cell's centre (image px).

    :param xy: the keypoint (x, y) in image pixels.
    :param sigma_px: eq. 1's sigma, in image pixels.
    :returns: (H_h, W_h) float32 in (0, 1].
    """
    xs, ys = cell_centres(window, k, shape_hw)
    d2 = (xs[None, :] - float(xy[0])) ** 2 + (ys[:, None] - float(xy[1])) ** 2
    return np.exp(-d2 / float(sigma_px) ** 2).astype(np.float32)


def heatmap_to_image(heat: np.ndarray, window: Window, k: float, refine: bool = True) -> np.ndarray:
    """Eq. 3: the heatmap's high cell mapped back to image pixels (x, y).

    :param refine: also move to the centroid of the positive heat in the 3 x 3 cells around the
        peak (a sub-cell estimate; False gives eq. 3's cell centre exactly).
    """
    heat = np.asarray(heat, float)
    r, c = np.unravel_index(int(np.argmax(heat)), heat.shape)
    rr, cc = float(r), float(c)
    if refine:
        r0, r1, c0, c1 = max(r - 1, 0), min(r + 2, heat.shape[0]), max(c - 1, 0), min(c + 2, heat.shape[1])
        patch = np.clip(heat[r0:r1, c0:c1], 0, None)
        if patch.sum() > 0:
            gy, gx = np.mgrid[r0:r1, c0:c1]
            rr, cc = float((patch * gy).sum() / patch.sum()), float((patch * gx).sum() / patch.sum())
    return np.array([window.x0 + k * (cc + 0.5) - 0.5, window.y0 + k * (rr + 0.5) - 0.5])


def region_pd(gt_cells: np.ndarray, pred_cells: np.ndarray) -> dict:
    """Region stage's P^PD=0 (the exact cell) and P^PD=1 (Chebyshev distance <= 1) on the grid.

    :param gt_cells, pred_cells: (N, 2) int (row, col).
    :returns: ``{"0": fraction, "1": fraction}`` (None when N = 0) and ``n``.
    """
    g, p = np.asarray(gt_cells).reshape(-1, 2), np.asarray(pred_cells).reshape(-1, 2)
    d = np.abs(g - p).max(axis=1) if len(g) else np.zeros(0)
    return {"region_pd": {"0": float(np.mean(d == 0)) if d.size else None,
                          "1": float(np.mean(d <= 1)) if d.size else None}, "n": int(d.size)}
