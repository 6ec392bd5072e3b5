"""sim conveyor (seed 004's closed loop): eq. 5 against the projection, H^-1 by hand, the height-map
centre on a hand-built block, one real pick and place through the actuators, the report's
fractions on hand-made records, one-line errors."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import run_cli

from surgkit.data.camera_model import CameraGeometry
from surgkit.systems.detection.pointcloud import depth_to_base, locate
from surgkit.systems.detection.scara import Scara

GEOM = CameraGeometry.from_fovy(59.5, 128, 128)


def test_eq5_backprojection_round_trips_through_project():
    rng = np.random.default_rng(0)
    p = np.stack([rng.uniform(-0.1, 0.1, 200), rng.uniform(-0.1, 0.1, 200), rng.uniform(0.1, 0.4, 200)], -1)
    uv = GEOM.project(p)
    back = GEOM.backproject(uv[:, 0], uv[:, 1], p[:, 2])
    assert np.allclose(back, p, atol=1e-12)
    # eq. 5 written out: [X', Y', Z'] = K^-1 [u Z', v Z', Z']
    eq5 = np.linalg.solve(GEOM.K, np.stack([uv[:, 0] * p[:, 2], uv[:, 1] * p[:, 2], p[:, 2]])).T
    assert np.allclose(eq5, p, atol=1e-12)
    # the principal point back-projects onto the optical axis
    assert np.allclose(GEOM.backproject(63.5, 63.5, 0.25), [0, 0, 0.25])


def test_camera_to_base_by_hand():
    arm = Scara()
    # q = 0: the camera sits at (a + c, 0, b - e), its x along base x, its y and z along -y and -z (Rx(pi))
    assert np.allclose(arm.camera_to_base([0, 0, 0], [0.01, 0.02, 0.25]), [0.56, -0.02, 0.10], atol=1e-12)
    # theta1 = 90 deg turns all of it about the base z: (x, y) -> (-y, x)
    assert np.allclose(arm.camera_to_base([math.pi / 2, 0, 0], [0.01, 0.02, 0.25]), [0.02, 0.56, 0.10], atol=1e-12)
    # theta2 = 90 deg: the camera at (a, c), its x along base y
    assert np.allclose(arm.camera_to_base([0, math.pi / 2, 0], [0.01, 0.0, 0.25]), [0.35, 0.21, 0.10], atol=1e-12)
    # a whole depth map: every pixel through eq. 5 then H^-1, the same as pixel by pixel
    q = np.array([0.3, -0.7, 0.0])
    depth = np.full((128, 128), 0.25) + np.linspace(0, 0.01, 128)[None]
    pts = depth_to_base(GEOM, depth, q, arm)
    for v, u in ((0, 0), (5, 100), (127, 64)):
        assert np.allclose(pts[v, u], arm.camera_to_base(q, GEOM.backproject(u, v, depth[v, u])), atol=1e-12)


def test_height_map_centre_of_a_block_seen_from_above():
    """A 60 x 40 x 30 mm block on the belt, rendered by hand (ray to its top face, else to the belt)."""
    arm = Scara()
    q = arm.ik_camera((0.45, 0.0))
    T = arm.camera_pose(q)
    cam_z, belt = T[2, 3], 0.10
    centre, half, top = np.array([0.452, -0.003]), np.array([0.030, 0.020]), belt + 0.030
    v, u = np.mgrid[0:128, 0:128]
    ray = arm.camera_to_base(q, GEOM.backproject(u, v, 1.0)) - T[:3, 3]  # base-frame directions, z' = 1
    hit_top = T[:2, 3] + ray[..., :2] * (cam_z - top) / -ray[..., 2:3]
    on_top = np.all(np.abs(hit_top - centre) <= half, -1)
    depth = np.where(on_top, cam_z - top, cam_z - belt)
    pts = depth_to_base(GEOM, depth, q, arm)
    e = locate(pts, depth, (0, 0, 128, 128), belt)
    assert e is not None and e.top_z == pytest.approx(top, abs=1e-9)
    assert np.allclose(e.centre[:2], centre, atol=1e-3)  # pixel footprints are ~1.7 mm at the top
    assert e.centre[2] == pytest.approx(belt + 0.015, abs=1e-9)  # halfway up a uniform solid
    assert e.contact_z == pytest.approx(top, abs=1e-9)


@pytest.fixture(scope="module")
def loop():
    import torchvision.models.detection  # noqa: F401  (first: imported after an EGL context exists, it crashes here)

    from surgkit.systems.detection.closed_loop import ConveyorLoop
    from surgkit.systems.detection.detectors import OracleDetector

    lp = ConveyorLoop("stack", OracleDetector())
    yield lp
    lp.close()


def test_one_pick_lifts_and_places_through_the_actuators(loop):
    from surgkit.systems.detection.pointcloud import lowest_z, true_centre

    sc = loop.scene
    wheel = next(o for o in sc.objects if o.kind == "wheel")
    for o in sc.objects:
        sc.park(o.index)
    sc.set_scale(wheel.index, 1.0)
    sc.update_constants()
    sc.place(wheel.index, (0.47, 0.03, sc.cfg.belt_top_m + 0.001), 0.4)
    sc.forward()
    sc.settle(0.3)
    sc.forward()
    start = true_centre(sc, wheel.index)
    seen = {"z": -1.0, "ctrl_moves": 0}
    last = sc.data.ctrl[sc.arm_act].copy()

    def watch():
        seen["z"] = max(seen["z"], float(sc.data.xipos[wheel.body][2]))
        if np.any(sc.data.ctrl[sc.arm_act] != last):
            seen["ctrl_moves"] += 1
            last[:] = sc.data.ctrl[sc.arm_act]

    loop.arm.on_step = watch
    loop.state.new_wave()
    q0 = sc.joints()
    try:
        rec = loop.cycle()
    finally:
        loop.arm.on_step = None
    assert rec["outcome"] == "released" and rec["held"] == wheel.index and rec["label"] == 2
    assert rec["loc_error_m"] < 2e-3  # the detection's 3-D centre against the true centre of mass
    loop.arm.wait(0.5)
    sc.forward()
    end = true_centre(sc, wheel.index)
    axis = np.array(loop.stations.stack_xy)
    assert np.linalg.norm(end[:2] - axis) < 5e-3  # on the stack's axis
    assert abs(lowest_z(sc, wheel.index) - loop.stations.surface_z_m) < 2e-3  # standing on its base
    assert seen["z"] > start[2] + 0.15  # it was carried up, not slid
    assert seen["ctrl_moves"] > 100 and not np.allclose(sc.joints(), q0)  # servo set-points, not teleports
    assert sc.grasped() is None


def test_report_fractions_by_hand():
    from surgkit.systems.detection.closed_loop import report

    def rec(held, held_class, label, placed, err=0.002, outcome="released"):
        return {"outcome": outcome, "held": held, "held_class": held_class, "label": label, "placed": placed, "score": 1.0,
                "dest": {"kind": "bin", "slot": label * 4, "name": f"bin{label}.0", "xy": [0.0, 0.0]},
                "correct": placed and held_class == label, "place_error_m": err, "nearest_class": held_class,
                "loc_error_m": 0.001 * (held + 1), "loc_error_xyz_m": [0.001 * (held + 1), 0, 0], "sim_s": 4.0,
                "wall_s": 1.0}

    waves = [{"presented": [0, 1, 2], "distractors": [9],
              "records": [rec(0, 0, 0, True), rec(1, 1, 2, True), rec(9, -1, 1, True)]},
             {"presented": [3], "distractors": [], "records": [rec(3, 2, 2, False, err=0.05)]}]
    r = report(waves)
    assert r["n_objects"] == r["n"] == 4 and r["n_distractors"] == 1
    assert r["pick_success"] == pytest.approx(2 / 4)  # objects 0 and 1 placed; 2 missed, 3 misplaced
    assert r["sort_accuracy"] == pytest.approx(1 / 3) and r["n_placed"] == 3  # 1 -> wheel slot, 9 a look-alike
    assert r["missed_objects"] == 1 and r["false_picks"] == 1 and r["misplaced"] == 1
    assert r["localisation_error_mm"]["n"] == 3  # the look-alike is not an object to locate
    assert r["localisation_error_mm"]["median"] == pytest.approx(2.0)
    assert r["placement_error_mm"]["median"] == pytest.approx(2.0) and r["placement_error_mm"]["n"] == 4


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    from surgkit.models import checkpoint as ckpt

    code, _, err = run_cli("sim", "conveyor", "--checkpoint", "oracle", "--task", "juggle", "--objects", "3",
                           "--json-out", tmp_path / "r.json")
    assert code == 2 and "unknown task" in err and len(err.strip().splitlines()) == 1
    other = ckpt.save(tmp_path / "other" / "model.pt", model_name="dense", config={"hidden": 4}, state_dict={})
    code, _, err = run_cli("sim", "conveyor", "--checkpoint", other.parent, "--task", "sort", "--objects", "3",
                           "--json-out", tmp_path / "r.json")
    assert code == 2 and "'dense' model, expected" in err and "detector" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli("sim", "conveyor", "--checkpoint", tmp_path / "nothing", "--objects", "3",
                           "--json-out", tmp_path / "r.json")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r.json").exists()
    (tmp_path / "r.json").write_text("{}")
    code, _, err = run_cli("sim", "conveyor", "--checkpoint", "oracle", "--json-out", tmp_path / "r.json")
    assert code == 2 and "exists" in err and json.loads((tmp_path / "r.json").read_text()) == {}


@pytest.mark.parametrize("channels", [3, 4])
def test_checkpoint_detector_runs_on_the_live_render(tmp_path, loop, channels):
    """An untrained detector checkpoint, fed the render as training fed the stored images."""
    from surgkit.models import checkpoint as ckpt
    from surgkit.systems.detection.detectors import CheckpointDetector, make_detector
    from surgkit.systems.detection.models.detector import Config, Model

    extra = {"image_mean": [0.485, 0.456, 0.406, 0.2], "image_std": [0.229, 0.224, 0.225, 0.05]} if channels == 4 else {}
    cfg = Config(in_channels=channels, score_thresh=0.0, **extra)
    path = ckpt.save(tmp_path / "det" / "model.pt", model_name="detector", config=cfg,
                     state_dict=Model(cfg).state_dict())
    det = make_detector(path.parent)
    assert isinstance(det, CheckpointDetector) and det.depth == (channels == 4)
    det.score_min = 0.0
    found = det(loop.look())
    assert found and all(0 <= d.label < 3 and d.box_xyxy.shape == (4,) for d in found)
    assert all(0 <= d.score <= 1 for d in found)


def test_destinations_and_judge_by_hand():
    from surgkit.systems.detection.tasks import TaskState, judge

    st = TaskState("stack")
    assert st.wanted() == [2, 0, 1]  # wheel, transformer, sensor
    d = st.destination(2)
    assert d.kind == "stack" and d.surface_z == pytest.approx(0.10)
    st.placed(d, 0.04)
    assert st.wanted() == [0, 1] and st.destination(0).surface_z == pytest.approx(0.14)
    ok, e = judge(d, np.array([-0.45 + 0.012, -0.10 + 0.0159, 0.12]), 0.101)
    assert ok and e == pytest.approx(math.hypot(0.012, 0.0159))
    assert not judge(d, np.array([-0.45 + 0.013, -0.10 + 0.016, 0.12]), 0.101)[0]  # 20.6 mm off the axis
    assert not judge(d, np.array([-0.45, -0.10, 0.12]), 0.101, support_z=0.12)[0]  # not on what is below
    pk = TaskState("pack")
    c = pk.destination(1)
    pk.placed(c, 0.05)
    assert np.allclose(c.xy, [-0.165, -0.45]) and np.allclose(pk.destination(1).xy, [-0.055, -0.45])
    srt = TaskState("sort")
    b = srt.destination(0)
    assert np.allclose(b.xy, [0.10, 0.50]) and b.name == "bin0.0"  # the first of the bin's four places
    assert judge(b, np.array([0.05 + 0.085, 0.45 - 0.085, 0.13]), 0.11, bin_xy=(0.05, 0.45))[0]
    assert not judge(b, np.array([0.05 + 0.095, 0.45, 0.13]), 0.11, bin_xy=(0.05, 0.45))[0]  # on the wall
    with pytest.raises(Exception, match="unknown task"):
        TaskState("juggle")
