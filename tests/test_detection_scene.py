"""Seed 004's conveyor scene: MuJoCo's arm against eqs. 7-9, depth, a physical pick, the image set, calibration."""
from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import run_cli
from surgkit.data.camera_model import CameraGeometry
from surgkit.data.format import SurgFile
from surgkit.data.splits import image_split
from surgkit.sim.mjcf import CV_TO_MJ
from surgkit.systems.detection.camera import SceneCamera
from surgkit.systems.detection.scara import backproject
from surgkit.systems.detection.scene import ConveyorScene


@pytest.fixture(scope="module")
def scene():
    return ConveyorScene()


@pytest.fixture(scope="module")
def cam(scene):
    c = SceneCamera(scene)
    yield c
    c.close()


def test_mujoco_arm_is_eqs_7_to_9(scene):
    rng = np.random.default_rng(0)
    arm = scene.arm
    for _ in range(20):
        q = rng.uniform([-2.5, -2.5, 0.0], [2.5, 2.5, 0.3])
        scene.reset(q)
        T = arm.camera_pose(q)
        assert np.allclose(scene.data.cam_xpos[scene.camera_id], T[:3, 3], atol=1e-9)
        # MuJoCo's camera looks along its -z with +y up: OpenCV's axes times diag(1, -1, -1)
        assert np.allclose(scene.data.cam_xmat[scene.camera_id].reshape(3, 3), T[:3, :3] @ CV_TO_MJ, atol=1e-9)
        assert np.allclose(scene.tool_position(), arm.fk(q), atol=1e-9)


def test_depth_backprojects_onto_the_belt_and_optical_axis_pixel(scene, cam):
    q = scene.arm.ik_camera((scene.cfg.belt_x_m, 0.0))
    scene.reset(q)
    geom = cam.geometry()
    depth = cam.depth()
    seg = cam.segmentation()
    assert (seg < 0).all()  # every object parked out of view
    v, u = np.mgrid[40:88, 40:88]
    p = backproject(geom, u, v, depth[40:88, 40:88], q=q)
    # the belt's top, from depth through K (eq. 5) and H^-1 (eq. 7)
    assert np.allclose(p[..., 2], scene.cfg.belt_top_m, atol=2e-4)
    # MuJoCo's optical axis meets the image between its two middle pixels (index 63.5 of 0..127):
    # a ball centred on the axis is rendered symmetric about that point
    ball = next(o for o in scene.objects if o.kind == "ball")
    centre = scene.arm.camera_to_base(q, np.array([0.0, 0.0, 0.2]))
    scene.place(ball.index, centre - [0, 0, 0.030], 0.0)
    scene.forward()
    ys, xs = np.nonzero(cam.segmentation() == ball.index)
    assert xs.mean() == pytest.approx((scene.cfg.width_px - 1) / 2, abs=1e-9) == geom.cx
    assert ys.mean() == pytest.approx((scene.cfg.height_px - 1) / 2, abs=1e-9) == geom.cy
    assert geom.K[0, 0] == pytest.approx((128 / 2) / np.tan(np.radians(59.5) / 2))


def test_suction_picks_an_object_through_the_actuators(scene):
    scene.reset()
    wheel = next(o for o in scene.objects if o.kind == "wheel")
    scene.set_scale(wheel.index, 1.0)
    scene.update_constants()
    target = np.array([scene.cfg.belt_x_m, 0.05, scene.cfg.belt_top_m + 0.001])
    scene.place(wheel.index, target, 0.3)
    scene.settle(0.3)
    top = scene.object_poses()[0]["top_m"]
    above = scene.arm.ik([target[0], target[1], top + 0.05], elbow=1)
    assert scene.move_to(above)["reached"]
    assert scene.suction(True) is None  # nothing touched yet
    down = scene.arm.ik([target[0], target[1], top - 0.004], elbow=1)  # press 4 mm into the top
    scene.move_to(down, settle_s=0.3)
    assert scene.touching() == [wheel.index]
    assert scene.suction(True) == wheel.index and scene.grasped() == wheel.index
    z0 = float(scene.data.xpos[wheel.body][2])
    res = scene.move_to(above)
    z1 = float(scene.data.xpos[wheel.body][2])
    assert res["reached"] and z1 - z0 > 0.045  # lifted with the quill
    scene.suction(False)
    scene.settle(0.6)
    assert scene.grasped() is None
    assert float(scene.data.xpos[wheel.body][2]) < z0 + 0.005  # fell back onto the belt
    with pytest.raises(Exception, match="outside the arm's limits"):
        scene.move_to([0.0, 0.0, 0.5])


def test_synth_conveyor_file(tmp_path):
    out = tmp_path / "c.h5"
    code, stdout, err = run_cli("synth", "conveyor", "-o", out, "--seed", "3", "--images", "6")
    assert code == 0, err
    summary = json.loads(stdout)
    assert summary["n_images"] == 6 and summary["splits"] == {"train": 5, "test": 1}
    with SurgFile(out) as f:
        a = f.annotations("conveyor")
        geom = f.camera_geometry("conveyor", "scara")
        exact = CameraGeometry.from_fovy(59.5, 128, 128)
        assert np.array_equal(geom.K, exact.K)
        b = a.boxes_xyxy_px
        assert len(b) == summary["n_boxes"] > 0
        w, h = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
        assert (w >= 30).all() and (h >= 30).all() and (b >= 0).all() and (b <= 128).all()
        assert set(a.boxes_class.tolist()) <= {0, 1, 2} and a.class_names == ["transformer", "sensor", "wheel"]
        occ = f.group("conveyor")["annotations/boxes_occlusion"][()]
        assert ((occ >= 0) & (occ < 1)).all()
        for i in range(6):
            d = f.depth("conveyor", "scara", i)
            assert f.image("conveyor", "scara", i).shape == (128, 128, 3)
            assert d.dtype == np.float32 and 0.05 < d.min() and d.max() < 0.36  # metres from the lens (floor: 0.35)
        sp = image_split(f, "train")["conveyor"].tolist() + image_split(f, "test")["conveyor"].tolist()
        assert sorted(sp) == list(range(6))
    # the same seed gives the same images
    code, _, _ = run_cli("synth", "conveyor", "-o", tmp_path / "d.h5", "--seed", "3", "--images", "2")
    with SurgFile(out) as f, SurgFile(tmp_path / "d.h5") as g:
        assert f.image_bytes("conveyor", "scara", 1) == g.image_bytes("conveyor", "scara", 1)
    code, _, err = run_cli("synth", "conveyor", "-o", out, "--images", "6")
    assert code == 2 and "exists" in err
    code, _, err = run_cli("synth", "conveyor", "-o", tmp_path / "e.h5", "--images", "1")
    assert code == 2 and "--images" in err


def test_calibrate_estimates_k(tmp_path):
    from surgkit.systems.detection.calibrate import calibrate

    out = tmp_path / "calib.json"
    rep = calibrate(views=10, seed=1, json_out=out, distortion=False)
    assert rep["n_used"] >= 6 and rep["rms_reprojection_px"] < 0.2
    assert abs(rep["error_px"]["fx"]) < 0.5 and abs(rep["error_px"]["fy"]) < 0.5
    assert rep["max_abs_error_px"] < 1.0
    assert json.loads(out.read_text())["K_true"] == rep["K_true"]
    with pytest.raises(Exception, match="exists"):
        calibrate(views=3, seed=1, json_out=out)


def test_belt_carries_objects(scene):
    scene.reset()
    wheel = next(o for o in scene.objects if o.kind == "wheel")
    scene.place(wheel.index, (scene.cfg.belt_x_m, 0.0, scene.cfg.belt_top_m + 0.001), 0.0)
    scene.settle(0.3)
    y0 = float(scene.data.xpos[wheel.body][1])
    scene.run_belt(0.1)
    scene.settle(1.0)
    moved = float(scene.data.xpos[wheel.body][1]) - y0
    assert 0.08 < moved < 0.101  # 0.1 m/s for 1 s, less the belt's short run-up
    scene.run_belt(0.0)
