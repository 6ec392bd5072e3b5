"""``surgkit synth neck``: RGB-D renders of seed 002's subjects with the CTM labelled.

K subjects (:class:`~surgkit.systems.cricothyrotomy.neck_scene.Subject`, seeded by ``(seed,
subject)``) share the N images in contiguous blocks; each image (:class:`View`, seeded by ``(seed,
image)``) redraws the neck's motion (rotation, extension, lateral bend), the camera viewpoint,
the lighting and the background. Each image is rendered as colour, depth and segmentation.

The CTM label is the projection of the ``ctm`` site through the exact K; its visibility
(0, 1, 2) comes from :func:`~surgkit.systems.cricothyrotomy.neck_scene.visibility` (the projection
and an occlusion test on the segmentation and depth renders).

The file (format version 2): one episode ``neck`` (one row of ``time_s`` per image), camera
``kinect`` (PNG stills, 16-bit PNG depth in 0.1 mm, ``calibration/K`` from fovy), annotations
``keypoints_px`` (M, 1, 2) / ``keypoints_visible`` (M, 1) for the keypoint ``ctm``, and streams per
image: ``subject`` (index), ``ctm_cam_m`` (OpenCV camera frame), ``ctm_robot_m`` (frame
``robot_base``), ``ctm_world_m`` (frame ``scene``), ``T_robot_camera`` (4x4 row-major camera pose in
``robot_base``, OpenCV axes), ``neck_motion_rad`` (extension, lateral bend, rotation) and
``ctm_px_per_m`` (fy / z at the CTM: the image scale at the neck). Image splits ``train``/``test``
by subject (``image_mask/<name>/neck``; attribute ``by = "subject"``): no test subject is in
``train``.
"""
from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.progress import track
from surgkit.data.camera_model import CameraGeometry
from surgkit.data.episode import Annotations, Episode
from surgkit.data.format import FileWriter, write_annotations
from surgkit.data.image_store import ImageWriter
from surgkit.data.splits import IMAGE_MASK
from surgkit.systems.cricothyrotomy.neck_scene import NeckConfig, NeckScene, Subject, View, visibility

EPISODE = "neck"
CAMERA = "kinect"
KEYPOINT = "ctm"
ROBOT_FRAME = "robot_base"
_SUBJECT_STREAM = 1_000_003  # keeps a subject's draw apart from the image draws


def subject_split(n_subjects: int, test_fraction: float, seed: int) -> dict[str, list[int]]:
    """Subjects shuffled by ``seed``; the first ``max(1, round(n * test_fraction))`` are ``test``."""
    if n_subjects < 2:
        raise SurgkitError(f"--subjects must be at least 2 (a train and a test subject), got {n_subjects}",
                           field="--subjects")
    order = np.random.default_rng([int(seed), 77]).permutation(n_subjects)
    k = min(n_subjects - 1, max(1, int(round(n_subjects * test_fraction))))
    return {"train": sorted(int(s) for s in order[k:]), "test": sorted(int(s) for s in order[:k])}


def subject_of_image(n_images: int, n_subjects: int) -> np.ndarray:
    """Subject of each image: contiguous, near-equal blocks."""
    return (np.arange(n_images) * n_subjects) // n_images


def generate(out: str | Path, *, n_images: int = 600, n_subjects: int = 8, seed: int = 0, test_fraction: float = 0.25,
             cfg: NeckConfig | None = None, force: bool = False) -> dict:
    """Render ``n_images`` neck images of ``n_subjects`` subjects into a surgkit file (module docstring).

    :param out: output ``.h5`` (refused if it exists, unless ``force``).
    :param n_images: images in all (at least one per subject).
    :param n_subjects: subjects (>= 2).
    :param seed: fixes every subject, image and the split.
    :param test_fraction: share of subjects in ``test``.
    :returns: a summary (counts per visibility, px/mm at the neck, timings).
    """
    cfg = cfg or NeckConfig()
    split = subject_split(n_subjects, test_fraction, seed)
    if n_images < n_subjects:
        raise SurgkitError(f"--images ({n_images}) must be at least --subjects ({n_subjects})", field="--images")
    geom = CameraGeometry.from_fovy(cfg.fovy_deg, cfg.width_px, cfg.height_px)
    subj = subject_of_image(n_images, n_subjects)
    M = n_images
    kp = np.zeros((M, 1, 2), np.float32)
    vis = np.zeros((M, 1), np.int8)
    streams = {"subject": np.zeros(M), "ctm_cam_m": np.zeros((M, 3)), "ctm_robot_m": np.zeros((M, 3)),
               "ctm_world_m": np.zeros((M, 3)), "T_robot_camera": np.zeros((M, 16)),
               "neck_motion_rad": np.zeros((M, 3)), "ctm_px_per_m": np.zeros(M)}
    sattrs = {"subject": {"unit": "1", "columns": ["subject"]},
              "ctm_cam_m": {"unit": "m", "columns": ["x", "y", "z"], "frame": "camera (OpenCV: +z forward, +y down)"},
              "ctm_robot_m": {"unit": "m", "columns": ["x", "y", "z"], "frame": ROBOT_FRAME},
              "ctm_world_m": {"unit": "m", "columns": ["x", "y", "z"], "frame": "scene"},
              "T_robot_camera": {"unit": "1|m", "columns": [f"T{i}{j}" for i in range(4) for j in range(4)],
                                 "frame": ROBOT_FRAME},
              "neck_motion_rad": {"unit": "rad", "columns": ["extension", "lateral_bend", "rotation"]},
              "ctm_px_per_m": {"unit": "px/m", "columns": ["px_per_m"]}}
    subjects = [Subject.draw(np.random.default_rng([int(seed), _SUBJECT_STREAM, s])) for s in range(n_subjects)]
    attrs = {"user": "synth", "trial": 0, "source_file": f"synth neck --seed {int(seed)}", "rate_hz": 1.0,
             "frame": "scene", "source": "surgkit synth neck (seed 002)", "seed": int(seed),
             "n_subjects": int(n_subjects), "neck_config": asdict(cfg), "subjects": [asdict(s) for s in subjects],
             "robot_base_in_scene_m": list(cfg.robot_base_m), "robot_yaw_in_scene_deg": cfg.robot_yaw_deg, "test_subjects": split["test"]}
    ep = Episode(id=EPISODE, time_s=np.arange(M, dtype=np.float64), streams=streams, stream_attrs=sattrs, attrs=attrs)
    t0 = time.perf_counter()
    render_s = 0.0
    scene: NeckScene | None = None
    with FileWriter(out, "synth_neck", force=force) as fw:
        g = fw.add_episode(ep)
        w = ImageWriter(g, CAMERA, geometry=geom, attrs={"layout": "native"})
        try:
            for i in track(range(M), description="neck images"):
                s = int(subj[i])
                if scene is None or scene.subject is not subjects[s]:
                    if scene is not None:
                        scene.close()
                    scene = NeckScene(subjects[s], cfg)
                v = View.draw(np.random.default_rng([int(seed), i]), cfg)
                scene.set_view(v)
                r0 = time.perf_counter()
                rgb, depth, seg = scene.rgb(), scene.depth(), scene.segmentation()
                render_s += time.perf_counter() - r0
                T_wc = scene.camera_pose_world()
                p_w = scene.ctm_world()
                p_c = T_wc[:3, :3].T @ (p_w - T_wc[:3, 3])
                uv = geom.project(p_c)
                to_cam = T_wc[:3, 3] - p_w
                cos_view = float(scene.ctm_normal_world() @ to_cam / np.linalg.norm(to_cam))
                vis[i, 0] = visibility(uv, float(p_c[2]), seg, depth, scene.neck_geoms, cos_view)
                kp[i, 0] = uv if np.all(np.isfinite(uv)) else (-1.0, -1.0)
                T_rc = scene.robot_from_world() @ T_wc
                streams["subject"][i] = s
                streams["ctm_cam_m"][i] = p_c
                streams["ctm_world_m"][i] = p_w
                streams["ctm_robot_m"][i] = (scene.robot_from_world() @ np.append(p_w, 1.0))[:3]
                streams["T_robot_camera"][i] = T_rc.ravel()
                streams["neck_motion_rad"][i] = (v.extension_rad, v.lateral_rad, v.rotation_rad)
                streams["ctm_px_per_m"][i] = geom.fy / max(float(p_c[2]), 1e-6)
                w.add(rgb=rgb, depth_m=depth, frame_index=i, time_s=float(i), file=f"{i:06d}.png")
        finally:
            if scene is not None:
                scene.close()
        w.finish()
        for k, a in streams.items():
            g["streams"][k][...] = a
        write_annotations(g, Annotations(camera=CAMERA, keypoints_px=kp, keypoints_visible=vis,
                                         keypoint_names=[KEYPOINT]))
        masks = fw.h5.require_group(IMAGE_MASK)
        for name, members in split.items():
            sg = masks.create_group(name)
            sg.create_dataset(EPISODE, data=np.flatnonzero(np.isin(subj, members)).astype(np.int64))
            sg.attrs["by"], sg.attrs["subjects"], sg.attrs["seed"] = "subject", str(members), int(seed)
            sg.attrs["ratios"] = f"{1 - test_fraction:g},{test_fraction:g}"
    wall = time.perf_counter() - t0
    lab = vis[:, 0] > 0
    ppm = streams["ctm_px_per_m"][lab] / 1000.0
    return {"out": str(out), "n_images": M, "n_subjects": n_subjects, "seed": int(seed),
            "visibility": {str(c): int(np.sum(vis[:, 0] == c)) for c in (0, 1, 2)},
            "splits": {n: int(np.isin(subj, m).sum()) for n, m in split.items()}, "test_subjects": split["test"],
            "px_per_mm_at_ctm": {"mean": float(ppm.mean()) if ppm.size else None,
                                 "min": float(ppm.min()) if ppm.size else None,
                                 "max": float(ppm.max()) if ppm.size else None},
            "size_wh": [cfg.width_px, cfg.height_px], "K": geom.K.tolist(), "wall_s": round(wall, 2),
            "render_s": round(render_s, 2), "s_per_image": round(wall / M, 4)}
