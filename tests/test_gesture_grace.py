"""GRACE camera controller: eq. 1, the per-gesture laws, 30 Hz gestures in a 100 Hz loop, closed loop."""
import numpy as np
import pytest
from conftest import run_cli

from surgkit.systems.gestures.policies import GraceCamera, project_on_line, zoom_tip
from surgkit.models.registry import make_controller

K = np.array([0.0, -0.04, 0.17])


def test_zoom_law_eq1():
    sc = np.array([0.01, 0.02, 0.02])
    for d in (0.0, 0.03, 0.1):
        ct = zoom_tip(sc, d, K)
        assert np.linalg.norm(sc - ct) == pytest.approx(0.09 + 0.35 * d)
        # on the keyhole -> SC ray, between the two
        u = (sc - K) / np.linalg.norm(sc - K)
        np.testing.assert_allclose(np.cross(ct - K, u), 0, atol=1e-12)
        assert np.dot(ct - K, u) > 0


def test_projection_on_preferential_line():
    line = [[0, 0, 0], [1, 0, 0]]
    np.testing.assert_allclose(project_on_line([0.3, 0.2, -0.1], line), [0.3, 0, 0])
    np.testing.assert_allclose(project_on_line([0.3, 0.2, -0.1], None), [0.3, 0.2, -0.1])


def _obs(t, p1, p2, left, right, ecm=(0.0, -0.02, 0.1)):
    return {"t_s": t, "dt_s": 0.01, "psm1_tip_m": np.asarray(p1, float), "psm2_tip_m": np.asarray(p2, float),
            "ecm_tip_m": np.asarray(ecm, float), "label/gesture_left": left, "label/gesture_right": right}


def test_laws_per_gesture_with_oracle_labels():
    c = GraceCamera(gestures="labels", keyhole_m=K, weight=0.5, max_speed_mps=10.0, follow_hz=0.0)
    c.reset()
    p1, p2 = np.array([0.02, 0.0, 0.02]), np.array([-0.02, 0.0, 0.02])
    start = np.array([0.0, -0.02, 0.1])
    # NH: hold where the camera is
    for i in range(10):
        out = c.step(_obs(i * 0.01, p1, p2, 0, 0, ecm=start))
    np.testing.assert_allclose(out, start)
    # NP: track SC = 0.5 M + 0.5 PSM1, zoomed by eq. 1
    for i in range(10, 20):
        out = c.step(_obs(i * 0.01, p1, p2, 0, 1))
    sc = 0.5 * (0.5 * (p1 + p2)) + 0.5 * p1
    np.testing.assert_allclose(out, zoom_tip(sc, np.linalg.norm(p1 - p2), K), atol=1e-9)
    # TB: frozen on entry even when the tools move
    for i in range(20, 30):
        out_tb = c.step(_obs(i * 0.01, p1 + 0.01 * (i - 20), p2, 0, 2))
    tb_first = zoom_tip(0.5 * (0.5 * (p1 + 0.0 + p2)) + 0.5 * p1, np.linalg.norm(p1 - p2), K)
    # the first TB tick may still hold the previous gesture (30 Hz grid); the view is then fixed
    assert np.linalg.norm(out_tb - tb_first) < 0.01
    a = c.step(_obs(0.30, p1 + 0.05, p2, 0, 2))
    b = c.step(_obs(0.31, p1 + 0.08, p2, 0, 2))
    np.testing.assert_allclose(a, b)
    # ST: weighted toward PSM2
    for i in range(32, 45):
        out = c.step(_obs(i * 0.01, p1, p2, 1, 0))
    sc = 0.5 * (0.5 * (p1 + p2)) + 0.5 * p2
    np.testing.assert_allclose(out, zoom_tip(sc, np.linalg.norm(p1 - p2), K), atol=1e-9)


def test_speed_limit_bounds_each_tick():
    c = GraceCamera(gestures="labels", keyhole_m=K, max_speed_mps=0.05)
    prev = None
    for i in range(50):
        out = c.step(_obs(i * 0.01, [0.05, 0.0, 0.02], [0.03, 0.0, 0.02], 1, 0))
        if prev is not None:
            assert np.linalg.norm(out - prev) <= 0.05 * 0.01 + 1e-12
        prev = out


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("grace")
    data = d / "syn.h5"
    assert run_cli("synth", "suturing", "-o", data, "--users", "2", "--trials", "1", "--stitches", "1")[0] == 0
    code, o, err = run_cli("train", "gesture", "--data", data, "--out", d / "run", "--epochs", "1", "--stride", "3")
    assert code == 0, err
    return data, d / "run"


def test_gestures_run_at_30hz_inside_a_100hz_loop(tiny_run):
    data, run = tiny_run
    from surgkit.data.format import open_file

    f = open_file(data)
    ep = f.load_episode("user1_1")
    c = make_controller("grace", checkpoint=run)
    c.reset()
    n_ticks = 100  # one second at 100 Hz, streams held from the 30 Hz recording
    for i in range(n_ticks):
        t = i / 100.0
        j = min(int(t * 30), ep.n - 1)
        obs = {k: v[j] for k, v in ep.streams.items()}
        obs.update({"t_s": t, "dt_s": 0.01, "ecm_tip_m": np.array([0.0, -0.02, 0.1])})
        out = c.step(obs)
        assert out.shape == (3,) and np.all(np.isfinite(out))
    assert len(c.log) == 30  # t = 0, 1/30, ..., 29/30
    assert all(g in ("NH", "NP", "TB", "ST") for _, g in c.log)


def test_closed_loop_in_the_sim(tiny_run, tmp_path):
    data, run = tiny_run
    out = tmp_path / "sim.json"
    code, o, err = run_cli("sim", "camera", "--controller", "grace", "--checkpoint", run / "all" / "right" / "model.pt",
                           "--data", data, "--episode", "user1_1", "--seconds", "2", "--actuation", "qpos",
                           "--json-out", out)
    assert code == 0, err
    import json

    d = json.loads(out.read_text())
    assert d["n"] >= 200 and d["blind_frames"] == 0  # 2 s at 100 Hz
    assert "ecm_path_m" in d
