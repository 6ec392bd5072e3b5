"""``surgkit synth conveyor``: seed 004's image set, rendered from the arm's RGB-D camera.

Each image is drawn on its own (seeded by ``(seed, image index)``, so image i is the same for
any ``--images``): the arm's camera goes to a random point over the belt (either elbow), 2-6
objects of the three classes and 0-3 look-alikes are dropped around it and settled in the
physics, colours, textures, sizes and lighting are redrawn, and the view is rendered as colour,
depth and segmentation.

Boxes are the visible part of each class object (from the segmentation render).  An object
whose visible box is under ``min_box_px`` (the paper's 30 px) on either side is taken off the
belt and the rest resettled, so every object of a class in an image is annotated and none is
smaller than 30 x 30 px; look-alikes are never annotated.

The file (format version 2): one episode ``conveyor`` with camera ``scara`` (PNG stills,
16-bit PNG depth in 0.1 mm, ``calibration/K`` exact from fovy), the stream ``scara_q`` (the
arm's joints at each image: the camera pose is ``Scara.camera_pose(q)``, eqs. 7-9, with the
link constants in the episode's attributes), annotations ``boxes_xyxy_px``/``boxes_frame``/
``boxes_class`` plus ``boxes_occlusion`` (fraction of the object hidden by others),
``boxes_object`` (pool index) and ``boxes_pos_base_m`` (the object's footprint centre in
``scara_base``), and image splits ``train``/``test`` (90/10).
"""
from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.progress import track
from surgkit.data.episode import Annotations, Episode
from surgkit.data.format import FileWriter
from surgkit.data.image_store import ImageWriter
from surgkit.data.splits import IMAGE_MASK, make_image_splits, split_names
from surgkit.systems.detection import objects as obj
from surgkit.systems.detection.camera import Box, SceneCamera
from surgkit.systems.detection.mjcf import ConveyorConfig
from surgkit.systems.detection.scene import ConveyorScene

EPISODE = "conveyor"
CAMERA = "scara"
DEFAULT_IMAGES = 1659  # the paper's data set
MIN_BOX_PX = 30  # the paper's smallest region of interest
VIEW_Y_M = 0.3  # camera positions along the belt, +-; the arm's camera reaches a + c = 0.55 m


def draw_view(scene: ConveyorScene, cam: SceneCamera, rng: np.random.Generator, min_box_px: int = MIN_BOX_PX,
              max_rounds: int = 4) -> list[Box]:
    """Set up one random view (arm pose, objects, appearance) and return its class boxes.

    :returns: the boxes of the class objects seen, all at least ``min_box_px`` on each side.
    """
    cfg = scene.cfg
    scene.reset()
    scene.restyle(rng)
    reach = scene.arm.a + scene.arm.c - 0.005
    while True:  # a camera position over the belt that the arm reaches
        centre = (cfg.belt_x_m + rng.uniform(-0.04, 0.04), rng.uniform(-VIEW_Y_M, VIEW_Y_M))
        if np.hypot(*centre) < reach:
            break
    scene.set_arm(scene.arm.ik_camera(centre, elbow=int(rng.choice([-1, 1]))))
    pool = {n: [o.index for o in scene.objects if o.kind == n] for n in obj.CLASSES + obj.DISTRACTORS}
    chosen = [int(rng.choice(pool[obj.CLASSES[c]])) for c in rng.integers(0, len(obj.CLASSES), rng.integers(2, 7))]
    chosen = list(dict.fromkeys(chosen))
    distract = list(obj.DISTRACTORS)
    chosen += [int(rng.choice(pool[distract[d]])) for d in rng.choice(len(distract), rng.integers(0, 4), replace=False)]
    rng.shuffle(chosen)
    scene.scatter(rng, centre, chosen, spread_m=0.10, settle_s=0.3)
    scene.settle_until_still(max_s=0.6, speed_tol=0.1)
    for k in scene.off_belt():
        scene.park(k)
    for rnd in range(max_rounds):
        boxes = cam.boxes()
        small = [b for b in boxes if min(b.size_px) < min_box_px]
        if not small:
            return boxes
        for b in small:
            scene.park(b.index)
        if rnd < max_rounds - 1:
            scene.settle_until_still(max_s=0.4, speed_tol=0.1)
        else:
            scene.forward()
    return [b for b in cam.boxes() if min(b.size_px) >= min_box_px]


def generate(out: str | Path, n_images: int = DEFAULT_IMAGES, seed: int = 0, *, test_fraction: float = 0.1,
             min_box_px: int = MIN_BOX_PX, cfg: ConveyorConfig | None = None, force: bool = False) -> dict:
    """Render ``n_images`` views of the conveyor into a surgkit file (see the module docstring).

    Images are encoded and written one at a time, so memory does not grow with ``n_images``.

    :param out: output ``.h5`` (refused if it exists, unless ``force``).
    :param n_images: number of images (>= 2, so that both splits have one).
    :param seed: fixes every image and the split.
    :param test_fraction: share of images in the ``test`` split.
    :param min_box_px: smallest box side kept (objects seen smaller are taken off the belt).
    :returns: a summary (counts, boxes per class, occlusion, timings).
    """
    if n_images < 2:
        raise SurgkitError(f"--images must be at least 2, got {n_images}", field="--images")
    if not 0 < test_fraction < 1:
        raise SurgkitError(f"test fraction must be in (0, 1), got {test_fraction}", field="test_fraction")
    cfg = cfg or ConveyorConfig()
    scene = ConveyorScene(cfg)
    t0 = time.perf_counter()
    q_all = np.zeros((n_images, 3))
    boxes: list[tuple[int, Box, np.ndarray]] = []
    # the time axis counts images (one a second): each image is an independent draw, not a video
    attrs = {"user": "synth", "trial": 0, "source_file": f"synth conveyor --seed {int(seed)}", "rate_hz": 1.0,
             "frame": "scara_base", "source": "surgkit synth conveyor (seed 004)", "seed": int(seed),
             "scara": asdict(scene.arm), "conveyor": asdict(cfg), "min_box_px": int(min_box_px)}
    ep = Episode(id=EPISODE, time_s=np.arange(n_images, dtype=np.float64), streams={"scara_q": q_all},
                 stream_attrs={"scara_q": {"unit": "rad,rad,m", "columns": ["theta1", "theta2", "d"]}}, attrs=attrs)
    render_s = 0.0
    with FileWriter(out, "synth_conveyor", force=force) as fw, SceneCamera(scene) as cam:
        g = fw.add_episode(ep)
        geom = cam.geometry()
        geom.T_frame_camera, geom.frame = None, None  # the pose changes per image: scara_q holds it
        w = ImageWriter(g, CAMERA, geometry=geom, attrs={"layout": "native"})
        for i in track(range(n_images), description="conveyor images"):
            rng = np.random.default_rng([int(seed), i])
            found = draw_view(scene, cam, rng, min_box_px)
            r0 = time.perf_counter()
            rgb, depth = cam.rgb(), cam.depth()
            render_s += time.perf_counter() - r0
            q_all[i] = scene.joints()
            poses = {p["index"]: p["pos_m"] for p in scene.object_poses()}
            boxes += [(i, b, poses[b.index]) for b in found]
            w.add(rgb=rgb, depth_m=depth, frame_index=i, time_s=float(i), file=f"{i:06d}.png")
        w.finish()
        g["streams"]["scara_q"][...] = q_all
        ann = Annotations(camera=CAMERA, class_names=list(obj.CLASSES),
                          boxes_xyxy_px=np.array([b.xyxy_px for _, b, _ in boxes], np.float32).reshape(-1, 4),
                          boxes_frame=np.array([i for i, _, _ in boxes], np.int64),
                          boxes_class=np.array([b.class_id for _, b, _ in boxes], np.int16))
        from surgkit.data.format import write_annotations

        ag = write_annotations(g, ann)
        ag.create_dataset("boxes_occlusion", data=np.array([b.occlusion for _, b, _ in boxes], np.float32))
        ag.create_dataset("boxes_object", data=np.array([b.index for _, b, _ in boxes], np.int64))
        ag.create_dataset("boxes_pos_base_m", data=np.array([p for _, _, p in boxes], np.float64).reshape(-1, 3))
        ag["boxes_pos_base_m"].attrs["frame"] = "scara_base"
        ratios = (1.0 - test_fraction, test_fraction)
        masks = fw.h5.require_group(IMAGE_MASK)
        for name, per in make_image_splits({EPISODE: n_images}, ratios, seed).items():
            sg = masks.create_group(name)
            sg.create_dataset(EPISODE, data=per[EPISODE])
            sg.attrs["by"], sg.attrs["ratios"], sg.attrs["seed"] = "image", ",".join(f"{r:g}" for r in ratios), int(seed)
    wall = time.perf_counter() - t0
    cls = np.array([b.class_id for _, b, _ in boxes], int)
    occ = np.array([b.occlusion for _, b, _ in boxes], float)
    sizes = np.array([b.size_px for _, b, _ in boxes], float).reshape(-1, 2)
    return {"out": str(out), "n_images": n_images, "seed": int(seed), "n_boxes": len(boxes),
            "boxes_per_class": {n: int(np.sum(cls == c)) for c, n in enumerate(obj.CLASSES)},
            "images_without_boxes": int(n_images - len({i for i, _, _ in boxes})),
            "occlusion": {"mean": float(occ.mean()) if occ.size else 0.0,
                          "share_over_0.2": float(np.mean(occ > 0.2)) if occ.size else 0.0},
            "min_box_side_px": float(sizes.min()) if sizes.size else None,
            "splits": {n: int(round(n_images * r)) for n, r in zip(split_names(2), ratios)},
            "K": geom.K.tolist(), "wall_s": round(wall, 2), "render_s": round(render_s, 2),
            "s_per_image": round(wall / n_images, 4)}
