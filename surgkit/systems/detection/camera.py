"""The arm's RGB-D camera: colour, depth and segmentation renders, its exact K, and COCO boxes.

The camera is MuJoCo's pinhole (``scara_camera`` on link 2), so its intrinsics follow from
fovy and the image size exactly (:meth:`CameraGeometry.from_fovy`), and its pose from eqs. 7-9
(``T_frame_camera = H^-1`` in ``scara_base``).  Depth is MuJoCo's linearised z-buffer: the
distance along the optical axis in metres, eq. 5's Z'.

Boxes come from the segmentation render: each object's *visible* pixels give its box
(pixel-edge coordinates: a box around columns i..j is [i, j + 1)), and the same object
rendered alone (the rest of the scene moved out of the way) gives its unoccluded pixels, so
``occlusion = 1 - visible / unoccluded`` (both inside the image; the image border truncates
both alike and is not counted as occlusion).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surgkit.data.camera_model import CameraGeometry
from surgkit.sim.video import make_renderer
from surgkit.systems.detection.mjcf import GROUP_BOARD
from surgkit.systems.detection.scara import BASE_FRAME
from surgkit.systems.detection.scene import ConveyorScene

_FAR = np.array([1e3, 1e3, -1e3])  # where a geom goes to leave a render


@dataclass
class Box:
    """One object's box in an image.

    :param index: the object's pool index.
    :param class_id: index into :data:`surgkit.systems.detection.objects.CLASSES` (-1: distractor).
    :param xyxy_px: (x0, y0, x1, y1), pixel edges.
    :param visible_px: pixels of the object seen; :param unoccluded_px: pixels it covers alone.
    """

    index: int
    class_id: int
    xyxy_px: tuple[float, float, float, float]
    visible_px: int
    unoccluded_px: int

    @property
    def occlusion(self) -> float:
        return 1.0 - self.visible_px / self.unoccluded_px if self.unoccluded_px else 0.0

    @property
    def size_px(self) -> tuple[float, float]:
        return self.xyxy_px[2] - self.xyxy_px[0], self.xyxy_px[3] - self.xyxy_px[1]


def _bordering(seg: np.ndarray) -> set[int]:
    """Objects with a pixel 4-adjacent to a pixel of another object."""
    out: set[int] = set()
    for a, b in ((seg[:, :-1], seg[:, 1:]), (seg[:-1, :], seg[1:, :])):
        diff = (a != b) & (a >= 0) & (b >= 0)
        out.update(np.unique(a[diff]).tolist())
        out.update(np.unique(b[diff]).tolist())
    return out


class SceneCamera:
    """Renders the arm camera of a :class:`ConveyorScene` (call :meth:`close` when done).

    :param scene: the scene to render.
    """

    def __init__(self, scene: ConveyorScene):
        import mujoco

        self.scene = scene
        self._mj = mujoco
        cfg = scene.cfg
        self.renderer = make_renderer(scene.model, cfg.width_px, cfg.height_px, field="camera")
        self.option = mujoco.MjvOption()  # default groups: world, arm, objects; not the chessboard
        self.option.geomgroup[GROUP_BOARD] = 0
        self._overview = None
        self.board_option = mujoco.MjvOption()
        for g in range(len(self.board_option.geomgroup)):
            self.board_option.geomgroup[g] = int(g == GROUP_BOARD)

    def geometry(self) -> CameraGeometry:
        """The exact camera geometry now: K from fovy, the pose in ``scara_base`` from the arm's joints."""
        cfg = self.scene.cfg
        return CameraGeometry.from_fovy(cfg.fovy_deg, cfg.width_px, cfg.height_px,
                                        T_frame_camera=self.scene.arm.camera_pose(self.scene.joints()),
                                        frame=BASE_FRAME)

    def _update(self, board: bool = False) -> None:
        self.renderer.update_scene(self.scene.data, camera=self.scene.camera_id,
                                   scene_option=self.board_option if board else self.option)

    def rgb(self, board: bool = False) -> np.ndarray:
        """(H, W, 3) uint8 colour image (``board``: the chessboard alone)."""
        self._update(board)
        return self.renderer.render().copy()

    def depth(self) -> np.ndarray:
        """(H, W) float32 depth along the optical axis, metres."""
        self.renderer.enable_depth_rendering()
        try:
            self._update()
            return self.renderer.render().astype(np.float32)
        finally:
            self.renderer.disable_depth_rendering()

    def _segment(self) -> np.ndarray:
        seg = self.renderer.render()
        ids, types = seg[..., 0], seg[..., 1]
        out = np.full(ids.shape, -1, dtype=np.int64)
        is_geom = (types == int(self._mj.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
        out[is_geom] = self.scene.geom_object[ids[is_geom]]
        return out

    def segmentation(self) -> np.ndarray:
        """(H, W) int64 pool index of the object seen at each pixel, -1 elsewhere."""
        self.renderer.enable_segmentation_rendering()
        try:
            self._update()
            return self._segment()
        finally:
            self.renderer.disable_segmentation_rendering()

    def solo_pixels(self, indices) -> dict[int, int]:
        """Pixels each object covers when rendered with nothing else in the scene."""
        out: dict[int, int] = {}
        self.renderer.enable_segmentation_rendering()
        try:
            self._update()
            scn = self.renderer.scene
            geoms = [scn.geoms[i] for i in range(scn.ngeom)]
            owner = np.array([self.scene.geom_object[g.objid] if g.objtype == self._mj.mjtObj.mjOBJ_GEOM else -1
                              for g in geoms])
            saved = [g.pos.copy() for g in geoms]
            for k in indices:
                for g, own, p in zip(geoms, owner, saved):
                    g.pos[:] = p if own == k else _FAR
                out[int(k)] = int(np.count_nonzero(self._segment() == k))
            for g, p in zip(geoms, saved):
                g.pos[:] = p
        finally:
            self.renderer.disable_segmentation_rendering()
        return out

    def boxes(self, seg: np.ndarray | None = None, classes_only: bool = True) -> list[Box]:
        """Every object seen, with its visible box and occlusion (distractors too unless ``classes_only``)."""
        seg = self.segmentation() if seg is None else seg
        found = []
        for k in np.unique(seg[seg >= 0]):
            o = self.scene.objects[int(k)]
            if classes_only and o.class_id < 0:
                continue
            ys, xs = np.nonzero(seg == k)
            found.append((int(k), o.class_id, (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)),
                          int(xs.size)))
        # an object can only be hidden by one whose pixels border its own: render just those alone
        touching = _bordering(seg)
        solo = self.solo_pixels([f[0] for f in found if f[0] in touching])
        return [Box(k, c, xyxy, vis, max(vis, solo.get(k, vis))) for k, c, xyxy, vis in found]

    def close(self) -> None:
        self.renderer.close()
        if self._overview is not None:
            self._overview.close()

    def overview(self, width: int = 640, height: int = 480) -> np.ndarray:
        """(H, W, 3) uint8 view of the whole scene from the fixed ``overview`` camera (for people)."""
        if self._overview is None or (self._overview.width, self._overview.height) != (width, height):
            if self._overview is not None:
                self._overview.close()
            self._overview = self._mj.Renderer(self.scene.model, height=height, width=width)
        self._overview.update_scene(self.scene.data, camera="overview", scene_option=self.option)
        return self._overview.render().copy()

    def __enter__(self) -> "SceneCamera":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
