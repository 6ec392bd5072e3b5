"""The RRP SCARA of seed 004 (eqs. 6-9): forward and inverse kinematics, the camera transform H.

Generalised coordinates (eq. 6): ``q = (theta1, theta2, d)``, two revolute joints about the
vertical and a prismatic quill that moves the tool *down* by ``d``.

Frames (all SI, right-handed, ``z`` up in the base frame ``scara_base``):

* ``T1 = Rz(theta1) Tr(a, 0, b)`` (eq. 8): base -> link 2's joint frame (the elbow);
* ``T2 = Rz(theta2) Tr(c, 0, -e) Rx(pi)`` (eq. 9): elbow -> camera.  The camera frame is
  OpenCV's (+z along the optical axis, looking down; +x image right; +y image bottom), so
  ``p_base = T1 T2 p_cam = H^-1 p_cam`` (eq. 7) and ``H`` maps base points into the camera.
* the tool (suction cup) sits on the quill at ``tool_offset_m`` along link 2, its tip at
  ``tool_drop_m + d`` below the elbow's plane: ``T_tool = T1 Rz(theta2) Tr(l, 0, -(h + d)) Rx(pi)``.

The camera is mounted beside the quill, closer to the elbow than the tool (``c < l``), and the
retracted tool tip sits above the lens (``h < e``), so the tool never enters the image while
the arm looks.  The link constants below are this scene's choice (the paper gives none):

===========  =========  ==========================================================
constant     value (m)  meaning
===========  =========  ==========================================================
``a``        0.35       link 1: shoulder axis to elbow axis (horizontal)
``b``        0.40       height of the elbow's frame above the base
``c``        0.20       along link 2: elbow axis to the camera's optical centre
``e``        0.05       the optical centre below the elbow's plane
``l``        0.30       along link 2: elbow axis to the quill (tool) axis
``h``        0.04       the retracted (d = 0) tool tip below the elbow's plane
===========  =========  ==========================================================
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from surgkit.core.errors import SurgkitError

BASE_FRAME = "scara_base"
ELBOWS = (1, -1)  # +1: theta2 > 0 ("left-handed", elbow to the right of the line to the target)


def rot_z(t: float) -> np.ndarray:
    """Homogeneous rotation about z by ``t`` rad."""
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def rot_x(t: float) -> np.ndarray:
    """Homogeneous rotation about x by ``t`` rad."""
    c, s = math.cos(t), math.sin(t)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def trans(x: float, y: float, z: float) -> np.ndarray:
    """Homogeneous translation."""
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (R^T, -R^T d), exact to rounding."""
    R, d = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ d
    return out


@dataclass(frozen=True)
class Scara:
    """Link constants and joint limits of the RRP SCARA (see the module table).

    :param a: link 1 length (m).
    :param b: height of the elbow's frame above the base (m).
    :param c: elbow to camera along link 2 (m).
    :param e: camera below the elbow's plane (m).
    :param l: elbow to the tool (quill) axis along link 2 (m).
    :param h: retracted tool tip below the elbow's plane (m).
    :param theta1_range: joint 1 limits (rad).
    :param theta2_range: joint 2 limits (rad); kept away from +-pi, where link 2 folds onto link 1.
    :param d_range: quill stroke (m), positive down.
    """

    a: float = 0.35
    b: float = 0.40
    c: float = 0.20
    e: float = 0.05
    l: float = 0.30
    h: float = 0.04
    theta1_range: tuple[float, float] = (-math.radians(165), math.radians(165))
    theta2_range: tuple[float, float] = (-math.radians(150), math.radians(150))
    d_range: tuple[float, float] = (0.0, 0.30)

    # -- the paper's transforms
    def T1(self, theta1: float) -> np.ndarray:
        """Eq. 8: base <- elbow frame."""
        return rot_z(theta1) @ trans(self.a, 0.0, self.b)

    def T2(self, theta2: float) -> np.ndarray:
        """Eq. 9: elbow frame <- camera (OpenCV axes, looking down)."""
        return rot_z(theta2) @ trans(self.c, 0.0, -self.e) @ rot_x(math.pi)

    def camera_pose(self, q: Any) -> np.ndarray:
        """``H^-1 = T1 T2`` (eq. 7): base <- camera, so ``p_base = camera_pose(q) @ p_cam``."""
        return self.T1(float(q[0])) @ self.T2(float(q[1]))

    def H(self, q: Any) -> np.ndarray:
        """Eq. 1's extrinsics: camera <- base, ``p_cam = H(q) @ p_base``."""
        return rigid_inverse(self.camera_pose(q))

    def camera_to_base(self, q: Any, xyz_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3) -> base-frame points (..., 3) by H^-1 (eq. 7)."""
        T = self.camera_pose(q)
        p = np.asarray(xyz_cam, dtype=np.float64)
        return p @ T[:3, :3].T + T[:3, 3]

    def base_to_camera(self, q: Any, xyz_base: np.ndarray) -> np.ndarray:
        """Base-frame points (..., 3) -> camera-frame points (..., 3) by H."""
        T = self.H(q)
        p = np.asarray(xyz_base, dtype=np.float64)
        return p @ T[:3, :3].T + T[:3, 3]

    # -- the tool
    def tool_pose(self, q: Any) -> np.ndarray:
        """base <- tool tip (z pointing down out of the cup)."""
        return self.T1(float(q[0])) @ rot_z(float(q[1])) @ trans(self.l, 0.0, -(self.h + float(q[2]))) @ rot_x(math.pi)

    def fk(self, q: Any) -> np.ndarray:
        """The tool tip in the base frame (3,) for joints ``q = (theta1, theta2, d)``."""
        t1, t2, d = float(q[0]), float(q[1]), float(q[2])
        return np.array([self.a * math.cos(t1) + self.l * math.cos(t1 + t2),
                         self.a * math.sin(t1) + self.l * math.sin(t1 + t2),
                         self.b - self.h - d])

    def within_limits(self, q: Any, tol: float = 1e-12) -> bool:
        """Whether ``q`` lies inside every joint's range."""
        return all(lo - tol <= float(v) <= hi + tol
                   for v, (lo, hi) in zip(q, (self.theta1_range, self.theta2_range, self.d_range)))

    def _planar_ik(self, x: float, y: float, l2: float, elbow: int) -> tuple[float, float]:
        r2 = x * x + y * y
        cos2 = (r2 - self.a ** 2 - l2 ** 2) / (2.0 * self.a * l2)
        if not -1.0 - 1e-12 <= cos2 <= 1.0 + 1e-12:
            r = math.sqrt(r2)
            raise SurgkitError(f"point at radius {r:.4f} m is out of reach "
                               f"({abs(self.a - l2):.3f}..{self.a + l2:.3f} m)", field="target")
        t2 = elbow * math.acos(min(1.0, max(-1.0, cos2)))
        t1 = math.atan2(y, x) - math.atan2(l2 * math.sin(t2), self.a + l2 * math.cos(t2))
        t1 = math.atan2(math.sin(t1), math.cos(t1))  # wrap to (-pi, pi]
        return t1, t2

    def ik(self, p: Any, elbow: int = 1) -> np.ndarray:
        """Closed-form inverse kinematics of the tool tip: ``q`` with ``fk(q) == p``.

        Law of cosines for theta2 (``elbow`` picks its sign), then theta1 from the two angles
        of the triangle; ``d`` from the height.

        :param p: tool tip (x, y, z) in the base frame, metres.
        :param elbow: +1 or -1, the sign of theta2.
        :raises SurgkitError: out of reach, or the solution breaks a joint limit.
        """
        if elbow not in ELBOWS:
            raise SurgkitError(f"elbow must be +1 or -1, got {elbow!r}", field="elbow")
        x, y, z = (float(v) for v in p)
        t1, t2 = self._planar_ik(x, y, self.l, elbow)
        q = np.array([t1, t2, self.b - self.h - z])
        self._check_limits(q, p, elbow)
        return q

    def ik_all(self, p: Any) -> list[np.ndarray]:
        """Every solution of :meth:`ik` inside the joint limits (0, 1 or 2; elbow +1 first)."""
        out = []
        for elbow in ELBOWS:
            try:
                out.append(self.ik(p, elbow))
            except SurgkitError:
                pass
        return out

    def ik_camera(self, xy: Any, elbow: int = 1, d: float = 0.0) -> np.ndarray:
        """Joints that put the camera's optical centre above base point ``xy`` (tool at ``d``)."""
        t1, t2 = self._planar_ik(float(xy[0]), float(xy[1]), self.c, elbow)
        q = np.array([t1, t2, float(d)])
        self._check_limits(q, xy, elbow)
        return q

    def _check_limits(self, q: np.ndarray, p: Any, elbow: int) -> None:
        names = ("theta1", "theta2", "d")
        for name, v, (lo, hi) in zip(names, q, (self.theta1_range, self.theta2_range, self.d_range)):
            if not lo - 1e-12 <= v <= hi + 1e-12:
                unit = "m" if name == "d" else "rad"
                raise SurgkitError(f"target {np.round(np.asarray(p, float), 4).tolist()} (elbow {elbow:+d}) needs "
                                   f"{name} = {v:.4f} {unit}, outside its limits [{lo:.4f}, {hi:.4f}]", field=name)


def backproject(geom: Any, u_px: Any, v_px: Any, depth_m: Any, q: Any = None, arm: Scara | None = None) -> np.ndarray:
    """Pixels and their depth -> 3-D points: eq. 5 through ``geom.K``, then eq. 7 when ``q`` is given.

    :param geom: a :class:`surgkit.data.camera_model.CameraGeometry` (its K and distortion).
    :param u_px, v_px: pixel coordinates (OpenCV's: pixel centres at integers).
    :param depth_m: depth along the optical axis (the Z' of eq. 5), metres.
    :param q: the arm's joints when the image was taken; None gives camera-frame points.
    :param arm: the SCARA (default constants) whose H^-1 maps camera to base.
    :returns: (..., 3) points in the camera frame, or in ``scara_base`` when ``q`` is given.
    """
    p_cam = geom.backproject(u_px, v_px, depth_m)
    if q is None:
        return p_cam
    return (arm or Scara()).camera_to_base(q, p_cam)
