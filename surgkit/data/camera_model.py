"""Camera geometry stored with images: :class:`CameraGeometry` and its HDF5 group.

A camera's geometry lives in ``images/<camera>/calibration/`` (docs/FORMAT.md):

* ``K`` (3, 3) float64, the pinhole intrinsics in pixels;
* ``distortion`` (5,) float64, OpenCV's ``k1, k2, p1, p2, k3`` (zeros for an ideal pinhole);
* ``T_frame_camera`` (4, 4) float64 [optional], the camera pose in a named robot frame
  (attribute ``frame``): ``p_frame = T_frame_camera @ p_camera``;
* attributes ``width_px``, ``height_px``, ``model`` = ``"pinhole"`` and ``source``
  (``"mujoco fovy"``, ``"calibrated"``, ...).

The camera frame is OpenCV's: +z along the optical axis, +x to the image right, +y to
the image bottom, so ``u = fx * x / z + cx`` and ``v = fy * y / z + cy`` (before
distortion). Pixel coordinates are OpenCV's too: the centre of pixel ``(row i, column j)``
is ``(u, v) = (j, i)``, as ``calibrateCamera``, corner detectors and array indices have them,
so a depth map's pixel back-projects from its indices. Boxes (COCO's convention) count
pixel edges instead: pixel ``j`` spans ``[j, j + 1]``, so a box centre is half a pixel to the
right of and below the same point in K's coordinates (:func:`box_centre_px`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np

from surgkit.core.errors import SurgkitError

CALIBRATION = "calibration"
MODELS = ("pinhole",)


def box_centre_px(boxes_xyxy: np.ndarray) -> np.ndarray:
    """Centres (..., 2) of boxes (..., 4) given in pixel edges (COCO), in K's pixel-centre
    coordinates: the mean of the edges, less half a pixel."""
    b = np.asarray(boxes_xyxy, dtype=np.float64)
    return np.stack([(b[..., 0] + b[..., 2]) / 2.0 - 0.5, (b[..., 1] + b[..., 3]) / 2.0 - 0.5], -1)


@dataclass
class CameraGeometry:
    """Intrinsics, distortion and (optionally) extrinsics of one camera.

    :param width_px: image width the intrinsics refer to.
    :param height_px: image height the intrinsics refer to.
    :param K: (3, 3) intrinsic matrix in pixels.
    :param distortion: (5,) OpenCV ``k1, k2, p1, p2, k3``.
    :param T_frame_camera: (4, 4) pose of the camera in ``frame`` (metres), or None.
    :param frame: the named robot frame of ``T_frame_camera``.
    :param depth_unit_m: metres per stored depth unit of this camera's depth maps, or None.
    :param source: where the geometry comes from (``"mujoco fovy"``, ``"calibrated"``, ...).
    """

    width_px: int
    height_px: int
    K: np.ndarray
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(5))
    T_frame_camera: np.ndarray | None = None
    frame: str | None = None
    depth_unit_m: float | None = None
    source: str = ""
    model: str = "pinhole"

    def __post_init__(self) -> None:
        self.width_px = int(self.width_px)
        self.height_px = int(self.height_px)
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.distortion = np.asarray(self.distortion, dtype=np.float64).reshape(5)
        if self.T_frame_camera is not None:
            self.T_frame_camera = np.asarray(self.T_frame_camera, dtype=np.float64).reshape(4, 4)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @classmethod
    def from_fovy(cls, fovy_deg: float, width: int, height: int, **kw: Any) -> "CameraGeometry":
        """The exact pinhole of a MuJoCo camera rendered at ``width`` x ``height``.

        MuJoCo's ``fovy`` is the full vertical field of view; its pixels are square and its
        optical axis meets the image at its centre, between the two middle pixels, so
        ``fy = (H / 2) / tan(fovy / 2)``, ``fx = fy``, ``cx = (W - 1) / 2``, ``cy = (H - 1) / 2``
        (pixel centres at integers) and there is no distortion. A sphere on the axis renders
        symmetric about that point (tested).

        :param kw: further fields (``T_frame_camera``, ``frame``, ``depth_unit_m``).
        """
        if not (0 < fovy_deg < 180):
            raise SurgkitError(f"fovy must be in (0, 180) degrees, got {fovy_deg}", field="fovy")
        if width < 1 or height < 1:
            raise SurgkitError(f"image size must be positive, got {width}x{height}", field="size")
        fy = (height / 2.0) / math.tan(math.radians(fovy_deg) / 2.0)
        K = np.array([[fy, 0.0, (width - 1) / 2.0], [0.0, fy, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        kw.setdefault("source", "mujoco fovy")
        return cls(width_px=width, height_px=height, K=K, **kw)

    def project(self, xyz_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3) in metres -> pixels (..., 2), with the stored distortion.

        Points at or behind the camera (z <= 0) give NaN.
        """
        p = np.asarray(xyz_cam, dtype=np.float64)
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(z > 0, p[..., 0] / z, np.nan)
            y = np.where(z > 0, p[..., 1] / z, np.nan)
        k1, k2, p1, p2, k3 = self.distortion
        if np.any(self.distortion):
            # OpenCV's radial-tangential model (cv2.projectPoints with 5 coefficients)
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
            x, y = (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                    y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)
        return np.stack([self.fx * x + self.K[0, 1] * y + self.cx, self.fy * y + self.cy], -1)

    def backproject(self, u_px: Any, v_px: Any, depth_m: Any) -> np.ndarray:
        """Pixels and their depth (z along the optical axis, metres) -> camera-frame points (..., 3).

        Distortion is removed first (cv2.undistortPoints) when the camera has any.
        """
        u, v, z = np.broadcast_arrays(np.asarray(u_px, dtype=np.float64), np.asarray(v_px, dtype=np.float64),
                                      np.asarray(depth_m, dtype=np.float64))
        if np.any(self.distortion):
            import cv2

            pts = np.stack([u.ravel(), v.ravel()], -1).reshape(-1, 1, 2)
            n = cv2.undistortPoints(pts, self.K, self.distortion).reshape(u.shape + (2,))
            xn, yn = n[..., 0], n[..., 1]
        else:
            yn = (v - self.cy) / self.fy
            xn = (u - self.cx - self.K[0, 1] * yn) / self.fx
        return np.stack([xn * z, yn * z, z], -1)

    def problems(self) -> list[tuple[str, str]]:
        """What is wrong with this geometry, as (field, message) pairs (empty when it is usable)."""
        out: list[tuple[str, str]] = []
        if self.model not in MODELS:
            out.append(("model", f"unknown camera model {self.model!r} (known: {list(MODELS)})"))
        if self.width_px < 1 or self.height_px < 1:
            out.append(("width_px", f"image size must be positive, is {self.width_px}x{self.height_px}"))
        if not np.isfinite(self.K).all():
            out.append(("K", "has NaN/inf entries"))
            return out
        if not (self.fx > 0 and self.fy > 0):
            out.append(("K", f"fx and fy must be > 0, are {self.fx:g} and {self.fy:g}"))
        if not (0 <= self.cx <= self.width_px and 0 <= self.cy <= self.height_px):
            out.append(("K", f"principal point ({self.cx:g}, {self.cy:g}) lies outside the "
                             f"{self.width_px}x{self.height_px} image"))
        if not np.allclose(self.K[2], [0, 0, 1]) or self.K[1, 0] != 0:
            out.append(("K", f"last row must be [0, 0, 1] and K[1, 0] = 0, K is {self.K.tolist()}"))
        if not np.isfinite(self.distortion).all():
            out.append(("distortion", "has NaN/inf entries"))
        T = self.T_frame_camera
        if T is not None:
            if not np.isfinite(T).all():
                out.append(("T_frame_camera", "has NaN/inf entries"))
            else:
                R = T[:3, :3]
                if not (np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0
                        and np.allclose(T[3], [0, 0, 0, 1])):
                    out.append(("T_frame_camera", "is not a rigid transform (rotation and last row [0, 0, 0, 1])"))
            if not self.frame:
                out.append(("T_frame_camera", "has no 'frame' attribute naming the robot frame"))
        return out


def write_geometry(camera_group: h5py.Group, geom: CameraGeometry) -> h5py.Group:
    """Store ``geom`` as ``<camera_group>/calibration`` (replacing any there)."""
    bad = geom.problems()
    if bad:
        fld, msg = bad[0]
        raise SurgkitError(f"camera geometry: {msg}", field=f"calibration/{fld}")
    if CALIBRATION in camera_group:
        del camera_group[CALIBRATION]
    c = camera_group.create_group(CALIBRATION)
    c.create_dataset("K", data=geom.K)
    c.create_dataset("distortion", data=geom.distortion)
    if geom.T_frame_camera is not None:
        d = c.create_dataset("T_frame_camera", data=geom.T_frame_camera)
        d.attrs["frame"] = str(geom.frame)
    c.attrs["width_px"] = geom.width_px
    c.attrs["height_px"] = geom.height_px
    c.attrs["model"] = geom.model
    c.attrs["source"] = geom.source
    return c


def _attr(a: h5py.AttributeManager, key: str, default: Any = None) -> Any:
    v = a.get(key, default)
    if isinstance(v, bytes):
        v = v.decode()
    return v.item() if isinstance(v, np.generic) else v


def read_geometry(camera_group: h5py.Group, depth_unit_m: float | None = None) -> CameraGeometry | None:
    """The geometry stored in ``<camera_group>/calibration``, or None when there is none.

    Nothing is checked here (``surgkit data validate`` does that), so a broken calibration
    still reads and can be shown.

    :param depth_unit_m: the unit of the camera's depth maps, carried along.
    """
    c = camera_group.get(CALIBRATION)
    if not isinstance(c, h5py.Group) or "K" not in c:
        return None
    T = c["T_frame_camera"][()] if "T_frame_camera" in c else None
    frame = _attr(c["T_frame_camera"].attrs, "frame") if T is not None else None
    dist = c["distortion"][()] if "distortion" in c else np.zeros(5)
    return CameraGeometry(width_px=int(_attr(c.attrs, "width_px", 0)), height_px=int(_attr(c.attrs, "height_px", 0)),
                          K=c["K"][()], distortion=dist, T_frame_camera=T, frame=frame, depth_unit_m=depth_unit_m,
                          source=str(_attr(c.attrs, "source", "")), model=str(_attr(c.attrs, "model", "pinhole")))
