"""The radial fraction (how far a point sits from the image centre, over the image width): one
implementation in surgkit.core.geometry with one guard, and the places that read it."""
import math

import numpy as np
import pytest
import torch

from surgkit.core.geometry import (DEFAULT_CAMERA, KEYHOLE_M, RADIAL_MIN_DEPTH_M, look_rotation, radial_fraction,
                                   radial_fraction_fast)

FXW = DEFAULT_CAMERA.fx / DEFAULT_CAMERA.width_px


def _scene(n=400, seed=0):
    """Cameras looking down from around the keyhole, points spread in front, beside and behind them."""
    rng = np.random.default_rng(seed)
    cam = KEYHOLE_M + rng.uniform(-0.03, 0.03, (n, 3))
    u = rng.normal(size=(n, 3)) + [0.0, 0.3, -2.0]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    p = cam + rng.uniform(-0.05, 0.2, (n, 1)) * u + rng.normal(0, 0.03, (n, 3))
    return p, cam, u


def test_matches_the_pinhole_projection():
    """Independent: project through the camera's rotation and intrinsics, measure px from the centre."""
    p, cam, u = _scene()
    r = radial_fraction(p, cam, u, FXW)[:, 0]
    for i in range(len(p)):
        uv, front = DEFAULT_CAMERA.project(p[i][None], cam[i], look_rotation(u[i]))
        px = math.hypot(uv[0, 0] - DEFAULT_CAMERA.cx, uv[0, 1] - DEFAULT_CAMERA.cy)
        if front[0]:
            assert r[i] == pytest.approx(px / DEFAULT_CAMERA.width_px, rel=1e-9)
        else:
            assert r[i] == math.inf
    assert np.isfinite(r).sum() > 100 and np.isinf(r).sum() > 10


def test_scalar_torch_and_camera_model_paths_are_the_same_function():
    p, cam, u = _scene(seed=1)
    r = radial_fraction(p, cam, u, FXW)[:, 0]
    fast = np.array([radial_fraction_fast(*p[i], *cam[i], *u[i], FXW) for i in range(len(p))])
    np.testing.assert_array_equal(fast, r)  # the same arithmetic, operation by operation
    t = radial_fraction(torch.from_numpy(p), torch.from_numpy(cam), torch.from_numpy(u), FXW)[:, 0].numpy()
    np.testing.assert_allclose(t, r, rtol=1e-12)
    R = np.stack([look_rotation(v) for v in u])
    np.testing.assert_allclose(DEFAULT_CAMERA.radial_fraction(p, cam, R), r, rtol=1e-12)


def test_one_guard_depth_at_or_below_a_micrometre_is_infinite():
    cam, u = np.zeros(3), np.array([0.0, 0.0, 1.0])
    for z, want in ((RADIAL_MIN_DEPTH_M, math.inf), (-0.01, math.inf), (2e-6, FXW * 1e-3 / 2e-6),
                    (5e-3, FXW * 1e-3 / 5e-3)):  # a tool 5 mm in front, 1 mm off axis: its fraction, not a cap
        p = np.array([1e-3, 0.0, z])
        assert radial_fraction_fast(*p, *cam, *u, FXW) == pytest.approx(want)
        assert radial_fraction(p, cam, u, FXW)[0] == pytest.approx(want)
        assert float(radial_fraction(torch.tensor(p), torch.tensor(cam), torch.tensor(u), FXW)[0]) == pytest.approx(want)


def test_gru_zone_measure_and_its_policy_twin_read_it_capped():
    """camera_zone's zone slot (torch) and the streaming policy's plain-float twin: the farther tool's
    radial fraction, capped at ZONE_MAX, a tool at or behind the camera reading the cap."""
    from surgkit.systems.camera.models.gru import ZONE_MAX, ZONE_SCALE, Config, Model, zone_measure
    from surgkit.systems.camera.policies.learned import GRUPolicy

    p1, cam, _ = _scene(seed=2)
    p2 = p1[::-1].copy()
    K = np.asarray(KEYHOLE_M)
    u = (cam - K) / np.linalg.norm(cam - K, axis=1, keepdims=True)
    want = np.minimum(np.maximum(radial_fraction(p1, cam, u, FXW), radial_fraction(p2, cam, u, FXW)), ZONE_MAX)
    got = zone_measure(torch.from_numpy(p1), torch.from_numpy(p2), torch.from_numpy(cam), torch.from_numpy(K))
    np.testing.assert_allclose(got.numpy() * ZONE_SCALE, want, rtol=1e-12)
    assert (want == ZONE_MAX).sum() > 10
    pol = GRUPolicy(Model(Config(input_frame="camera_zone")))
    twin = np.array([pol._zone(*p1[i], *p2[i], *cam[i]) for i in range(len(p1))])
    np.testing.assert_allclose(twin * ZONE_SCALE, want[:, 0], rtol=1e-12)


def test_teacher_zoom_rule_scalar_and_array_paths_agree():
    """ZoomRule is the autocamera's zoom gate and clamps for both its per-tick loop and the vectorised
    teacher that labels training rows: the float and the array path give the same numbers."""
    from surgkit.systems.camera.policies.autocamera import AutoCamera

    rule = AutoCamera().rule
    rng = np.random.default_rng(3)
    r = rng.uniform(0.0, 0.5, 500)
    still = rng.random(500) < 0.7
    ins = rng.uniform(0.0, 0.3, 500)
    L = rng.uniform(0.0, 0.5, 500)
    arr_zoom, arr_clamp = rule.zoom(r, still), rule.clamp(ins, L)
    for i in range(500):
        assert rule.zoom(float(r[i]), bool(still[i])) == arr_zoom[i]
        assert rule.clamp(float(ins[i]), float(L[i])) == arr_clamp[i]
    assert set(np.unique(arr_zoom)) == {-rule.zoom_step_m, 0.0, rule.zoom_step_m}
