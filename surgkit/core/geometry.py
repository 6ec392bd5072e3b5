"""The endoscope camera model and the world frame shared by the camera simulator,
the autocamera teacher, the networks' evaluation and the MuJoCo closed loop.

World frame ``scene`` (SI, metres): origin at the centre of the task board's top
surface, +z up (away from the board), +x to the right of the operator, +y away from
the operator.  The ECM's remote centre of motion (the keyhole/trocar point) is fixed
at :data:`KEYHOLE_M`; the endoscope tip always lies on a ray from the keyhole.

Camera frame: OpenCV convention, +z along the optical axis (out of the lens), +x to
the image right, +y to the image bottom.  A pinhole model with square pixels:
``u = fx * x / z + cx``, ``v = fy * y / z + cy``.

Field of view: the vertical field of view is 60 deg.  da Vinci endoscopes are
specified at roughly 60-70 deg (the range this project's camera-model issue gives);
we take the low end because the dVRK Classic stereo endoscope images a 4:3 sensor
at close range and a narrower view makes "tool out of view" events (which the
closed-loop check counts) a little more frequent, i.e. the test is slightly
stricter.  MuJoCo's ``<camera fovy>`` takes the same number, so the rendered view
and the geometric projection agree (tests cross-check this).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Keyhole (ECM remote centre of motion) in the scene frame, metres: above the board,
# slightly behind the work area, as for a patient-side cart with the ECM on the midline.
KEYHOLE_M = np.array([0.0, -0.04, 0.17])

# dVRK Classic ECM insertion range, from ECM.json ([0, 0.255] m).
ECM_INSERTION_RANGE_M = (0.0, 0.255)
# The autocamera clamps the camera-to-midpoint distance to this range (m).
CAMERA_DISTANCE_RANGE_M = (0.05, 0.20)


@dataclass(frozen=True)
class CameraModel:
    """Pinhole endoscope camera: image size in px and vertical field of view in degrees."""

    width_px: int = 640
    height_px: int = 480
    fovy_deg: float = 60.0

    @property
    def fy(self) -> float:
        return (self.height_px / 2.0) / np.tan(np.deg2rad(self.fovy_deg) / 2.0)

    @property
    def fx(self) -> float:
        return self.fy  # square pixels

    @property
    def cx(self) -> float:
        return self.width_px / 2.0

    @property
    def cy(self) -> float:
        return self.height_px / 2.0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_camera(self, points_w: np.ndarray, cam_pos_w: np.ndarray, R_wc: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> camera-frame points (..., 3). ``R_wc`` maps camera to world axes."""
        return (np.asarray(points_w) - cam_pos_w) @ R_wc

    def project(self, points_w: np.ndarray, cam_pos_w: np.ndarray, R_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points; returns (uv (..., 2) px, in_front (...) bool)."""
        pc = self.to_camera(points_w, cam_pos_w, R_wc)
        z = pc[..., 2]
        safe = np.where(np.abs(z) < 1e-9, 1e-9, z)
        u = self.fx * pc[..., 0] / safe + self.cx
        v = self.fy * pc[..., 1] / safe + self.cy
        return np.stack([u, v], -1), z > 1e-6

    def in_view(self, points_w: np.ndarray, cam_pos_w: np.ndarray, R_wc: np.ndarray) -> np.ndarray:
        """True where a point is in front of the camera and inside the image."""
        uv, front = self.project(points_w, cam_pos_w, R_wc)
        return front & (uv[..., 0] >= 0) & (uv[..., 0] < self.width_px) & (uv[..., 1] >= 0) & (uv[..., 1] < self.height_px)

    def radial_fraction(self, points_w: np.ndarray, cam_pos_w: np.ndarray, R_wc: np.ndarray) -> np.ndarray:
        """Distance of the projection from the image centre as a fraction of the image width
        (:func:`radial_fraction` along the optical axis, the rotation's third column).

        Depends only on the angle off the optical axis, so it is independent of the
        camera's roll; the autocamera's zoom zones are defined on it.
        """
        axis = np.asarray(R_wc, float)[..., :, 2]
        return radial_fraction(np.asarray(points_w, float), np.asarray(cam_pos_w, float), axis,
                               self.fx / self.width_px)[..., 0]

    def half_width_tan(self) -> float:
        """tan of the half horizontal field of view."""
        return (self.width_px / 2.0) / self.fx


DEFAULT_CAMERA = CameraModel()

# A point at or behind this depth along the optical axis is out of the image: its radial fraction
# is infinite (the autocamera's guard; the synthetic recordings and the trained networks use it).
RADIAL_MIN_DEPTH_M = 1e-6


def radial_fraction(points, cam, axis, fx_over_width: float):
    """How far a point sits from the image centre, as a fraction of the image width.

    The pinhole radius ``fx * lateral / depth`` in px over the width, for a camera at ``cam``
    looking along the unit ``axis``; roll-independent, so no rotation is needed. A point at a
    depth of :data:`RADIAL_MIN_DEPTH_M` or less reads ``inf``. numpy arrays or torch tensors
    (the GRU's ``camera_zone`` feature, float32 with gradients), broadcast over leading axes.

    :param points: (..., 3) points, world frame (m).
    :param cam: (..., 3) camera centre (m).
    :param axis: (..., 3) unit optical axis.
    :param fx_over_width: focal length in px over the image width in px.
    :returns: (..., 1) radial fractions.
    """
    fxw = float(fx_over_width)
    v = points - cam
    z = (v * axis).sum(-1, keepdims=True)
    if isinstance(v, np.ndarray):
        lat = np.linalg.norm(v - z * axis, axis=-1, keepdims=True)
        return np.where(z > RADIAL_MIN_DEPTH_M, fxw * lat / np.maximum(z, RADIAL_MIN_DEPTH_M), np.inf)
    import torch

    lat = torch.linalg.norm(v - z * axis, dim=-1, keepdim=True)
    return torch.where(z > RADIAL_MIN_DEPTH_M, fxw * lat / z.clamp_min(RADIAL_MIN_DEPTH_M),
                       torch.full_like(z, math.inf))


def radial_fraction_fast(px: float, py: float, pz: float, ex: float, ey: float, ez: float,
                         ux: float, uy: float, uz: float, fx_over_width: float) -> float:
    """:func:`radial_fraction` of one point on plain floats, for the per-tick loops (numpy's
    overhead dominates on 3-vectors): point ``p``, camera ``e``, unit axis ``u``. Same formula
    and guard (tested equal)."""
    dx, dy, dz = px - ex, py - ey, pz - ez
    z = dx * ux + dy * uy + dz * uz
    if z <= RADIAL_MIN_DEPTH_M:
        return math.inf
    lx, ly, lz = dx - z * ux, dy - z * uy, dz - z * uz
    return fx_over_width * math.sqrt(lx * lx + ly * ly + lz * lz) / z


def unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


def look_rotation(axis_w: np.ndarray, x_hint: np.ndarray = np.array([1.0, 0.0, 0.0])) -> np.ndarray:
    """Camera-to-world rotation whose +z is ``axis_w`` and whose +x is as close to ``x_hint`` as possible."""
    z = unit(axis_w)
    x = np.asarray(x_hint, float) - np.dot(x_hint, z) * z
    if np.linalg.norm(x) < 1e-6:  # hint parallel to the axis: pick any perpendicular
        x = np.cross(z, [0.0, 1.0, 0.0])
    x = unit(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def skew(u: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix of a 3-vector (seed 000 eq. 5)."""
    return np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])


def rodrigues_between(c: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Rotation R_cg taking direction ``c`` onto direction ``g`` (seed 000 eqs. 3-6).

    theta = acos(c.g) on unit vectors (eq. 3), u = c x g / |c x g| (eq. 4),
    R_cg = I + sin(theta) U + (1 - cos(theta)) U^2 (eq. 6).
    """
    c, g = unit(c), unit(g)
    cross = np.cross(c, g)
    s = np.linalg.norm(cross)
    cos_t = float(np.clip(np.dot(c, g), -1.0, 1.0))
    if s < 1e-12:
        if cos_t > 0:
            return np.eye(3)
        # opposite directions: rotate by pi about any axis perpendicular to c
        perp = unit(np.cross(c, [1.0, 0.0, 0.0]) if abs(c[0]) < 0.9 else np.cross(c, [0.0, 1.0, 0.0]))
        U = skew(perp)
        return np.eye(3) + 2.0 * U @ U
    U = skew(cross / s)
    theta = np.arccos(cos_t)
    return np.eye(3) + np.sin(theta) * U + (1.0 - np.cos(theta)) * (U @ U)


def ecm_pose_towards(p_desired: np.ndarray, b_current: np.ndarray, R_current: np.ndarray,
                     keyhole: np.ndarray = KEYHOLE_M) -> np.ndarray:
    """The 4x4 desired ECM tip pose T (seed 000 eqs. 1-8).

    g = p - k (eq. 1), c = b - k (eq. 2), R_desired = R_cg R_current (eq. 7),
    T = [[R_desired, p], [0, 1]] (eq. 8).
    """
    g = np.asarray(p_desired, float) - keyhole
    c = np.asarray(b_current, float) - keyhole
    R_des = rodrigues_between(c, g) @ np.asarray(R_current, float)
    T = np.eye(4)
    T[:3, :3] = R_des
    T[:3, 3] = p_desired
    return T


def aim_point_distance(tip_w: np.ndarray, target_w: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(target_w) - np.asarray(tip_w)))
