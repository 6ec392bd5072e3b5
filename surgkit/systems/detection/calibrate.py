"""``surgkit calibrate``: Zhang calibration of the arm's camera from rendered chessboard views.

Seed 004 calibrates its camera with a 50 x 50 cm chessboard (Fig. 6) to get K (eq. 4).  Here the
board (8 x 8 squares of 6.25 cm: 7 x 7 inner corners) is a mocap body of the same scene, shown
to the SCARA's own camera at random poses 0.6-0.95 m in front of the lens, tilted up to
about 35 deg; each view is rendered at the camera's 128 x 128 px.  Only the board is drawn in these
views (the floor is 0.35 m under the lens, nearer than a 50 cm board fits in the field of view).
OpenCV's ``findChessboardCorners`` + ``cornerSubPix`` find the corners and ``calibrateCamera``
estimates K and the distortion; the report compares the estimate with the exact K that
MuJoCo's fovy gives (:meth:`CameraGeometry.from_fovy`).
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.fileio import atomic_path, check_output
from surgkit.core.jsonio import write_json
from surgkit.core.progress import track
from surgkit.sim.mjcf import mat_to_quat
from surgkit.systems.detection.camera import SceneCamera
from surgkit.systems.detection.mjcf import ConveyorConfig, board_square_m
from surgkit.systems.detection.scara import rot_x, rot_z, trans
from surgkit.systems.detection.scene import ConveyorScene


def board_corners(cfg: ConveyorConfig) -> np.ndarray:
    """(N, 3) inner corners in the board frame (board centre at 0, z = 0), row by row."""
    n, sq = cfg.board_squares - 1, board_square_m(cfg)
    g = (np.arange(n) - (n - 1) / 2.0) * sq
    xx, yy = np.meshgrid(g, g)
    return np.column_stack([xx.ravel(), yy.ravel(), np.zeros(n * n)])


def _k_error(K: np.ndarray, Kt: np.ndarray) -> dict[str, float]:
    return {"fx": float(K[0, 0] - Kt[0, 0]), "fy": float(K[1, 1] - Kt[1, 1]),
            "cx": float(K[0, 2] - Kt[0, 2]), "cy": float(K[1, 2] - Kt[1, 2])}


def draw_board_pose(rng: np.random.Generator, geom, cfg: ConveyorConfig, margin_px: float = 4.0) -> np.ndarray:
    """A random camera <- board pose (OpenCV camera axes) with the whole board in view."""
    half = cfg.board_m / 2 + 0.02
    outline = np.array([[sx * half, sy * half, 0, 1] for sx in (-1, 1) for sy in (-1, 1)])
    for _ in range(1000):
        z = rng.uniform(0.6, 0.95)
        T = trans(rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08), z) @ rot_z(rng.uniform(-math.pi, math.pi)) \
            @ rot_x(math.pi + rng.uniform(-0.6, 0.6))  # the board's face (+z) turned towards the lens
        T = T @ np.array([[math.cos(b := rng.uniform(-0.6, 0.6)), 0, math.sin(b), 0], [0, 1, 0, 0],
                          [-math.sin(b), 0, math.cos(b), 0], [0, 0, 0, 1]])
        uv = geom.project((outline @ T.T)[:, :3])
        if np.all(np.isfinite(uv)) and uv.min() > margin_px and uv[:, 0].max() < cfg.width_px - margin_px \
                and uv[:, 1].max() < cfg.height_px - margin_px:
            return T
    raise SurgkitError("no board pose fits the camera's view", field="board")


def calibrate(views: int = 25, seed: int = 0, json_out: str | Path | None = None, *, cfg: ConveyorConfig | None = None,
              save_views: str | Path | None = None, distortion: bool = True, force: bool = False) -> dict:
    """Render ``views`` chessboard views, calibrate, and compare the estimated K with the true K.

    :param views: number of board poses rendered (>= 3).
    :param seed: fixes the poses.
    :param json_out: where to write the report (refused if it exists, unless ``force``).
    :param save_views: optional PNG of the views side by side, with the corners found.
    :param distortion: fit OpenCV's five distortion coefficients (Zhang's full model); False fits a
        pure pinhole, which MuJoCo's camera is.
    :returns: the report: true and estimated K, their differences in px, RMS reprojection error.
    """
    import cv2

    if views < 3:
        raise SurgkitError(f"--views must be at least 3, got {views}", field="--views")
    if json_out is not None:
        json_out = check_output(json_out, force)
    if save_views is not None:
        save_views = check_output(save_views, force)
    cfg = cfg or ConveyorConfig()
    t0 = time.perf_counter()
    scene = ConveyorScene(cfg)
    rng = np.random.default_rng(seed)
    n = cfg.board_squares - 1
    obj_pts, img_pts, shown = [], [], []
    corners_b = board_corners(cfg).astype(np.float32)
    with SceneCamera(scene) as cam:
        geom = cam.geometry()
        T_base_cam = scene.arm.camera_pose(scene.joints())
        for _ in track(range(views), description="chessboard views"):
            T = T_base_cam @ draw_board_pose(rng, geom, cfg)
            scene.data.mocap_pos[scene.board_mocap] = T[:3, 3]
            scene.data.mocap_quat[scene.board_mocap] = mat_to_quat(T[:3, :3])
            scene.forward()
            rgb = cam.rgb(board=True)
            gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
            ok, corners = cv2.findChessboardCorners(gray, (n, n), cv2.CALIB_CB_ADAPTIVE_THRESH |
                                                    cv2.CALIB_CB_NORMALIZE_IMAGE)
            if ok:
                corners = cv2.cornerSubPix(gray, corners, (3, 3), (-1, -1),
                                           (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4))
                obj_pts.append(corners_b)
                img_pts.append(corners.astype(np.float32))
            if save_views is not None and len(shown) < 12:
                vis = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
                cv2.drawChessboardCorners(vis, (n, n), corners, ok)
                shown.append(vis)
    if len(obj_pts) < 3:
        raise SurgkitError(f"the board was found in only {len(obj_pts)} of {views} views", field="--views")
    size = (cfg.width_px, cfg.height_px)
    flags = 0 if distortion else (cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST)
    rms, K, dist, _, _, _, _, per_view = cv2.calibrateCameraExtended(obj_pts, img_pts, size, None, None, flags=flags)
    # a view whose corners were mislocated (a blurred or grazing board) is refitted without
    per_view = np.ravel(per_view)
    keep = per_view <= max(3.0 * float(np.median(per_view)), 0.05)
    if not keep.all() and keep.sum() >= 3:
        obj_pts = [o for o, k in zip(obj_pts, keep) if k]
        img_pts = [p for p, k in zip(img_pts, keep) if k]
        rms, K, dist, _, _ = cv2.calibrateCamera(obj_pts, img_pts, size, None, None, flags=flags)
    Kt = geom.K
    err = _k_error(K, Kt)
    report = {
        "n_views": int(views), "n_found": len(obj_pts), "seed": int(seed),
        "board": {"side_m": cfg.board_m, "squares": cfg.board_squares, "inner_corners": [n, n],
                  "square_m": board_square_m(cfg)},
        "image_size_px": [cfg.width_px, cfg.height_px], "fovy_deg": cfg.fovy_deg,
        "K_true": Kt.tolist(), "K_true_source": geom.source, "K_estimated": K.tolist(),
        "distortion_estimated": np.ravel(dist).tolist(), "rms_reprojection_px": float(rms),
        "n_used": len(obj_pts), "distortion_fitted": bool(distortion),
        "error_px": err, "max_abs_error_px": max(abs(v) for v in err.values()),
        "wall_s": round(time.perf_counter() - t0, 2),
    }
    if save_views is not None and shown:
        ok, png = cv2.imencode(".png", np.concatenate(shown, axis=1))
        with atomic_path(Path(save_views), force=True) as tmp:
            Path(tmp).write_bytes(png.tobytes())
    if json_out is not None:
        write_json(report, json_out, force=True)
    return report
