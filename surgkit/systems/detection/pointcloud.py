"""From a detection box and the depth map to a 3-D object position in the robot's base frame.

Every pixel of the depth map is back-projected with eq. 5 (``[X', Y', Z']^T = K^-1 [u Z', v Z', Z']^T``,
:meth:`surgkit.data.camera_model.CameraGeometry.backproject`) and carried into ``scara_base`` by
``H^-1 = T1 T2`` (eqs. 7-9, :meth:`surgkit.systems.detection.scara.Scara.camera_to_base`).  The
object inside a detection box is then the box's points standing more than ``min_height_m``
above the belt, taken as the connected blob nearest the box centre (so that a neighbour reaching
into a corner of the box is left out).  From that blob:

* the centre is the centroid of the solid under the blob's height map: each pixel stands for a
  column from the belt up to its point, of cross-section ``(Z'/f)^2`` (the pixel's footprint at its
  depth; the camera always looks straight down, eq. 9's Rx(pi)).  For a solid of uniform density
  resting on the belt, seen from above (the loop moves the camera over the object before it
  measures), this is its centre of mass, whatever its shape and yaw; parts that overhang empty
  space (a sensor's cable) count a little too much;
* the top is a high percentile of the blob's heights;
* the suction point's height is the highest point of the blob within the cup's radius of the
  centre (the cup must touch something there).

The truth to compare with, :func:`true_centre`, is the object's centre of mass (MuJoCo's ``xipos``;
every part has the same density).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from surgkit.data.camera_model import CameraGeometry, box_centre_px
from surgkit.systems.detection.scara import Scara

MIN_HEIGHT_M = 0.004  # points lower than this above the belt are belt, not object
CUP_RADIUS_M = 0.016  # the suction cup's radius (mjcf: suction_cup)


def depth_to_base(geom: CameraGeometry, depth_m: np.ndarray, q: Any, arm: Scara) -> np.ndarray:
    """(H, W, 3) base-frame points of every pixel of ``depth_m``: eq. 5 through K, then H^-1 (eq. 7).

    Pixel (row i, column j) is the point (u, v) = (j, i) in K's pixel-centre convention.
    """
    v, u = np.mgrid[0:depth_m.shape[0], 0:depth_m.shape[1]]
    return arm.camera_to_base(q, geom.backproject(u, v, depth_m))


@dataclass
class Estimate:
    """Where the loop believes a detected object is (base frame, metres).

    :param centre: (3,) the object's centre of mass, as the height map's solid has it.
    :param top_z: height of its top; :param contact_z: height of the highest point under the cup.
    :param height: top above the surface it stands on; :param n_points: points in its blob.
    """

    centre: np.ndarray
    top_z: float
    contact_z: float
    height: float
    n_points: int


def _blob(mask: np.ndarray, seed_rc: tuple[float, float]) -> np.ndarray:
    """The 8-connected component of ``mask`` nearest ``seed_rc`` (row, col)."""
    import cv2

    n, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return mask
    rr, cc = np.nonzero(mask)
    d = (rr - seed_rc[0]) ** 2 + (cc - seed_rc[1]) ** 2
    return lab == lab[rr[int(np.argmin(d))], cc[int(np.argmin(d))]]


def locate(points: np.ndarray, depth_m: np.ndarray, box_xyxy: Any, support_z: float, *,
           min_height_m: float = MIN_HEIGHT_M, top_percentile: float = 98.0,
           cup_radius_m: float = CUP_RADIUS_M) -> Estimate | None:
    """The object inside ``box_xyxy`` (pixel edges) from the base-frame point map ``points``.

    :param points: (H, W, 3) from :func:`depth_to_base`; :param depth_m: the depth map it came from.
    :param support_z: height of the surface the objects stand on (the belt's top), metres.
    :returns: the estimate, or None when the box holds no point above the belt.
    """
    H, W = points.shape[:2]
    x0, y0, x1, y1 = (float(v) for v in box_xyxy)
    c0, r0 = max(0, int(np.floor(x0))), max(0, int(np.floor(y0)))
    c1, r1 = min(W, int(np.ceil(x1))), min(H, int(np.ceil(y1)))
    if c1 <= c0 or r1 <= r0:
        return None
    crop = points[r0:r1, c0:c1]
    mask = np.isfinite(crop).all(-1) & (crop[..., 2] > support_z + min_height_m)
    if not mask.any():
        return None
    uc, vc = box_centre_px(np.array([x0, y0, x1, y1]))
    mask = _blob(mask, (vc - r0, uc - c0))
    p = crop[mask]
    h = p[:, 2] - support_z
    w = np.asarray(depth_m[r0:r1, c0:c1][mask], float) ** 2 * h  # column volume / f^2
    xy = (w[:, None] * p[:, :2]).sum(0) / w.sum()
    z = support_z + float((w * h / 2).sum() / w.sum())
    top = float(np.percentile(p[:, 2], top_percentile))
    near = np.linalg.norm(p[:, :2] - xy, axis=1) < cup_radius_m
    contact = float(p[near, 2].max()) if near.any() else top
    return Estimate(centre=np.array([xy[0], xy[1], z]), top_z=top, contact_z=contact,
                    height=top - support_z, n_points=int(p.shape[0]))


def true_centre(scene, k: int) -> np.ndarray:
    """The true centre of object ``k`` now: its centre of mass in the base frame."""
    return scene.data.xipos[scene.objects[k].body].copy()


def _z_extents(scene, k: int) -> tuple[float, float]:
    """(lowest, highest) point of object ``k`` now, from its primitives' world extents along z (m)."""
    m, d = scene.model, scene.data
    low, high = np.inf, -np.inf
    for g in scene.objects[k].geoms:
        R = d.geom_xmat[g].reshape(3, 3)
        size, t = m.geom_size[g], int(m.geom_type[g])
        if t == 6:  # box: half extents along the world z
            ext = float(np.abs(R[2]) @ size)
        elif t == 2:  # sphere
            ext = float(size[0])
        elif t == 5:  # cylinder about its local z
            ext = float(size[0] * np.sqrt(max(0.0, 1 - R[2, 2] ** 2)) + size[1] * abs(R[2, 2]))
        elif t == 3:  # capsule
            ext = float(size[0] + size[1] * abs(R[2, 2]))
        else:
            ext = float(m.geom_rbound[g])
        low = min(low, float(d.geom_xpos[g][2]) - ext)
        high = max(high, float(d.geom_xpos[g][2]) + ext)
    return low, high


def lowest_z(scene, k: int) -> float:
    """The lowest point of object ``k`` now (m)."""
    return _z_extents(scene, k)[0]


def highest_z(scene, k: int) -> float:
    """The highest point of object ``k`` now (m)."""
    return _z_extents(scene, k)[1]
