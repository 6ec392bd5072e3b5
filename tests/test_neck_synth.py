"""synth neck (seed 002's stand-in data): a valid file, exact K, visibility codes, splits by subject."""
from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from conftest import run_cli


@pytest.fixture(scope="module")
def neck(tmp_path_factory):
    path = tmp_path_factory.mktemp("neck") / "neck.h5"
    code, out, err = run_cli("synth", "neck", "-o", path, "--seed", "3", "--subjects", "3", "--images", "9")
    assert code == 0, err
    return path, json.loads(out)


def test_file_validates_and_summary(neck):
    path, summary = neck
    code, out, err = run_cli("data", "validate", path)
    assert code == 0, out + err
    assert summary["n_images"] == 9 and sum(summary["visibility"].values()) == 9
    assert summary["size_wh"] == [216, 144]
    with h5py.File(path, "r") as f:
        ep = f["episodes/neck"]
        assert ep["images/kinect/calibration/K"].shape == (3, 3)
        assert ep["annotations/keypoints_px"].shape == (9, 1, 2)
        for s in ("ctm_cam_m", "ctm_robot_m", "ctm_world_m"):
            assert ep[f"streams/{s}"].shape == (9, 3)
        assert ep["streams/T_robot_camera"].shape == (9, 16)


def test_k_exact_label_is_the_projection_and_lies_on_the_depth(neck):
    """The labelled pixel back-projected through K with the rendered depth under it is the stored
    CTM in the camera frame (the CTM lies on the skin), and the robot-frame CTM is T_robot_camera of it."""
    from surgkit.data.format import SurgFile

    path, _ = neck
    with SurgFile(path) as f:
        geom = f.camera_geometry("neck", "kinect")
        ann = f.annotations("neck")
        cam = f.stream("neck", "ctm_cam_m")
        rob = f.stream("neck", "ctm_robot_m")
        T = f.stream("neck", "T_robot_camera").reshape(-1, 4, 4)
        vis = ann.keypoints_visible[:, 0]
        assert (vis == 2).any()
        for i in np.flatnonzero(vis == 2):
            uv = ann.keypoints_px[i, 0]
            np.testing.assert_allclose(geom.project(cam[i]), uv, atol=1e-3)
            depth = f.depth("neck", "kinect", int(i))
            z = depth[int(round(uv[1])), int(round(uv[0]))]
            p = geom.backproject(uv[0], uv[1], z)
            assert np.linalg.norm(p - cam[i]) < 0.004  # pixel rounding on a curved neck, 0.1 mm depth units
            np.testing.assert_allclose(T[i, :3, :3] @ cam[i] + T[i, :3, 3], rob[i], atol=1e-9)


def test_projected_ctm_lands_on_its_rendered_marker():
    """Independent of K: render the CTM site as a sphere in the segmentation pass; its pixels'
    centroid is the projection through K (within half a pixel)."""
    import mujoco

    from surgkit.data.camera_model import CameraGeometry
    from surgkit.systems.cricothyrotomy.neck_scene import NeckConfig, NeckScene, Subject, View

    cfg = NeckConfig()
    geom = CameraGeometry.from_fovy(cfg.fovy_deg, cfg.width_px, cfg.height_px)
    with NeckScene(Subject.draw(np.random.default_rng(5)), cfg) as sc:
        m = sc.model
        m.site_size[sc.ctm_site] = [0.003, 0, 0]
        opt = mujoco.MjvOption()
        opt.sitegroup[5] = 1
        for g in range(len(opt.geomgroup)):
            opt.geomgroup[g] = 0  # the marker alone: nothing hides it
        r = mujoco.Renderer(m, cfg.height_px, cfg.width_px)
        try:
            for i in range(3):
                v = View.draw(np.random.default_rng([9, i]), cfg)
                v.aim_offset_m = [0.0, 0.0, 0.0]
                sc.set_view(v)
                T = sc.camera_pose_world()
                uv = geom.project(T[:3, :3].T @ (sc.ctm_world() - T[:3, 3]))
                r.enable_segmentation_rendering()
                r.update_scene(sc.data, camera=sc.cam_id, scene_option=opt)
                seg = r.render()
                r.disable_segmentation_rendering()
                ys, xs = np.nonzero(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_SITE))
                assert xs.size > 4
                np.testing.assert_allclose([xs.mean(), ys.mean()], uv, atol=0.5)
        finally:
            r.close()


def test_visibility_codes_by_hand():
    from surgkit.systems.cricothyrotomy.neck_scene import visibility

    seg = np.full((10, 12), 7)
    seg[:, :3] = 1  # geom 1 (the chin) covers the left columns
    depth = np.full((10, 12), 0.40, np.float32)
    depth[8:, :] = 0.30  # something 10 cm nearer over the bottom rows
    neck = {7}
    uv = np.array([6.2, 4.8])
    assert visibility(uv, 0.40, seg, depth, neck, cos_view=0.9) == 2
    assert visibility(uv, 0.40, seg, depth, neck, cos_view=0.3) == 1  # grazing: no distinct feature
    assert visibility(np.array([1.0, 4.0]), 0.40, seg, depth, neck, 0.9) == 0  # another geom's pixel
    assert visibility(np.array([6.0, 9.0]), 0.40, seg, depth, neck, 0.9) == 0  # a nearer surface
    assert visibility(np.array([12.6, 4.0]), 0.40, seg, depth, neck, 0.9) == 0  # outside the image
    assert visibility(np.array([np.nan, np.nan]), -0.1, seg, depth, neck, 0.9) == 0  # behind the camera


def test_file_visibility_codes_and_split_by_subject(neck):
    from surgkit.data.format import SurgFile
    from surgkit.data.splits import image_split

    path, summary = neck
    with SurgFile(path) as f:
        vis = f.annotations("neck").keypoints_visible[:, 0]
        subject = f.stream("neck", "subject").astype(int)
    assert set(np.unique(vis)) <= {0, 1, 2}
    tr, te = image_split(path, "train")["neck"], image_split(path, "test")["neck"]
    assert not set(tr) & set(te) and sorted([*tr, *te]) == list(range(9))
    assert not set(subject[tr]) & set(subject[te])  # no test subject is seen in training
    assert sorted(set(subject[te])) == summary["test_subjects"]


def test_bad_counts_one_line_exit_2(tmp_path):
    code, _, err = run_cli("synth", "neck", "-o", tmp_path / "x.h5", "--subjects", "1", "--images", "4")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--subjects" in err
