"""Seed 003's drilling simulator: removal model, window criterion, camera K, outcomes, synth and sim."""
from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from conftest import run_cli
from surgkit.metrics.smoothness import ldlj, mean_squared_jerk, wilson_ci
from surgkit.systems.drilling.config import DrillConfig, sample_shell
from surgkit.systems.drilling.shell import ShellModel


def test_wilson_matches_scipy():
    from scipy.stats import binomtest

    for k, n in ((0, 12), (11, 12), (5, 10), (60, 60), (37, 61)):
        ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        assert wilson_ci(k, n) == pytest.approx((ci.low, ci.high), abs=1e-9)


def test_jerk_hand_worked():
    dt = 1e-3
    t = np.arange(0, 1 + dt / 2, dt)
    assert mean_squared_jerk(t ** 3, dt) == pytest.approx(36.0, rel=1e-6)  # d3/dt3 t^3 = 6
    tau = t / t[-1]
    x = 0.02 * (10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5)  # minimum jerk: integral j^2 = 720 A^2 / T^5
    assert ldlj(x, dt) == pytest.approx(-math.log(720 / 1.875 ** 2), abs=0.02)
    assert ldlj(3.0 * x, dt) == pytest.approx(ldlj(x, dt), abs=1e-9)  # scale-free


def _model(**kw):
    cfg = replace(DrillConfig(), **kw)
    return cfg, ShellModel(cfg, sample_shell(0, cfg=cfg))


def test_removal_is_rate_limited_and_force_from_residual():
    cfg, m = _model()
    rb, rate = cfg.burr_radius_m, m.shell.cut_rate_mps
    i = m.n // 2
    z0 = float(m.top[i, i])
    x, y = m.xs[i], m.xs[i]
    dt = 0.01  # cuts at most rate * dt = 1 um per step
    r = m.step(np.array([x, y, z0 - 10e-6 + rb]), dt)  # ball bottom 10 um into the apex cell
    assert float(m.top[i, i]) == pytest.approx(z0 - rate * dt, abs=1e-12)
    # the residual interference (not yet cut) is what pushes: F = k_f * sum(residual) * area
    assert r.force_n > 0 and r.removed_m3 > 0
    before = m.top.copy()
    for _ in range(200):  # long enough to cut all the interference: the ball's shape is left
        r = m.step(np.array([x, y, z0 - 10e-6 + rb]), dt)
    assert r.force_n == 0.0
    assert float(m.top[i, i]) == pytest.approx(z0 - 10e-6, abs=1e-9)
    assert m.removed_m3 > 0 and (m.top <= before).all()
    assert m.broken is None


def test_plunge_cracks_and_membrane_limit():
    cfg, m = _model()
    i = m.n // 2
    c = np.array([m.xs[i], m.xs[i], float(m.bottom[i, i]) - 0.1e-3 + cfg.burr_radius_m])  # pressed too deep
    m.step(c, 0.05)
    assert m.broken == "crack"
    cfg, m = _model()
    for d in np.arange(0, m.shell.thickness_m + 20e-6, 2e-6):  # slow plunge: cuts without cracking
        m.step(np.array([m.xs[i], m.xs[i], float(m.top0[i, i]) - d + cfg.burr_radius_m]), 0.1)
        assert m.broken is None
    assert m.through()[i, i] and m.max_penetration_m < cfg.membrane_limit_m
    # 0.1 mm below the inner surface, slowly enough (10 s) that the walls are cut, not pushed
    m.step(np.array([m.xs[i], m.xs[i], float(m.bottom[i, i]) - 0.1e-3 + cfg.burr_radius_m]), 10.0)
    assert m.broken == "membrane" and m.max_penetration_m == pytest.approx(0.1e-3, rel=0.02)


def test_window_criterion():
    cfg, m = _model()
    R, rb = cfg.window_radius_m, cfg.burr_radius_m
    ring = np.abs(m.r - R) < 0.15e-3
    ang = np.degrees(np.arctan2(*np.meshgrid(m.xs, m.xs)[::-1]))
    m.top[ring & (np.abs(ang) > 6)] = m.bottom[ring & (np.abs(ang) > 6)]  # a 12 deg gap at 0 deg
    assert not m.window_free() and m.through_fraction() == pytest.approx(70 / 72)
    m.top[ring] = m.bottom[ring]
    assert m.window_free() and m.through_fraction() == 1.0
    inside = m.r < 0.3e-3
    m.top[inside] = m.bottom[inside]  # a hole in the window itself
    assert not m.window_free()


def test_side_camera_K_is_exact():
    from surgkit.sim.video import make_renderer
    from surgkit.systems.drilling.scene import DrillSim, camera_geometry

    cfg = DrillConfig()
    shell = sample_shell(4, cfg=cfg)
    sim = DrillSim(cfg, shell)
    try:
        sim.reset(np.array([0.6e-3, -0.4e-3, 0.4e-3]))
        geom = camera_geometry(cfg, shell)
        assert geom.K[0, 0] == pytest.approx(32.0 / math.tan(math.radians(cfg.camera_fovy_deg) / 2))
        r = make_renderer(sim, cfg.image_px, cfg.image_px)
        r.enable_segmentation_rendering()
        r.update_scene(sim.data, camera=sim.scene.camera_id)
        seg = r.render()[:, :, 0]
        r.close()
        T = geom.T_frame_camera
        p_cam = T[:3, :3].T @ (sim.burr() - T[:3, 3])
        u, v = geom.project(p_cam)
        assert seg[int(v), int(u)] == sim.scene.burr_geom
        assert sim.image().shape == (64, 64, 3)
    finally:
        sim.close()


class _Plunge:
    name, needs_image = "plunge", False

    def reset(self):
        pass

    def step(self, obs):
        return obs["burr_m"] - np.array([0.0, 0.0, 0.4e-3])


class _Hover(_Plunge):
    def step(self, obs):
        return obs["burr_m"]


class _Circle(_Plunge):
    """Circles at the surface, removing a little, never going deeper."""

    def step(self, obs):
        cfg = DrillConfig()
        a = 2 * math.pi * obs["t_s"] / 10
        R = cfg.window_radius_m
        return np.array([R * math.cos(a), R * math.sin(a), float(cfg.outer_z(R, 0)) + cfg.burr_radius_m - 5e-6])


def test_outcomes():
    from surgkit.systems.drilling.expert import ExpertPolicy
    from surgkit.systems.drilling.loop import run_episode

    cfg = replace(DrillConfig(), time_limit_s=8.0, idle_s=3.0)
    shell = sample_shell(1, cfg=cfg)
    assert run_episode(cfg, shell, _Plunge()).outcome == "breakthrough"
    assert run_episode(cfg, shell, _Hover()).outcome == "incomplete_window"
    assert run_episode(cfg, shell, _Circle()).outcome == "time_out"
    stalled = run_episode(replace(DrillConfig(), stall_s=5.0), shell, _Hover())  # hovering: nothing removed
    assert stalled.outcome == "incomplete_window" and stalled.time_s == pytest.approx(5.0)
    rec = run_episode(DrillConfig(), shell, ExpertPolicy(seed=0))
    assert rec.outcome == "success" and 100 < rec.time_s < 240
    assert rec.info["max_penetration_m"] < DrillConfig().membrane_limit_m


def test_synth_and_sim_cli(tmp_path):
    from surgkit.data.camera_model import CameraGeometry
    from surgkit.data.format import open_file

    out = tmp_path / "drill.h5"
    code, stdout, err = run_cli("synth", "drilling", "-o", out, "--seed", "3", "--demos", "1")
    assert code == 0, err
    assert json.loads(stdout)["episodes"] == 1
    code, _, err = run_cli("data", "validate", out)
    assert code == 0, err
    f = open_file(out)
    (eid,) = f.episode_ids()
    n = len(f.stream(eid, "action_m"))
    assert f.n_images(eid, "side") == n and f.image(eid, "side", n - 1).shape == (64, 64, 3)
    assert f.stream(eid, "burr_substeps_m").shape == (n, 30)
    K = f.camera_geometry(eid, "side").K
    assert np.allclose(K, CameraGeometry.from_fovy(DrillConfig().camera_fovy_deg, 64, 64).K)
    assert run_cli("synth", "drilling", "-o", out, "--demos", "1")[0] == 2  # exists, no --force

    j = tmp_path / "r.json"
    code, _, err = run_cli("sim", "drilling", "--controller", "expert", "--shells", "1", "--seed", "0",
                           "--json-out", j)
    assert code == 0, err
    r = json.loads(j.read_text())
    assert r["n"] == 1 and r["success"] == 1.0 and set(r["failures"]) == {"breakthrough", "incomplete_window",
                                                                            "time_out"}
    assert r["success_ci95"] == pytest.approx(list(wilson_ci(1, 1)))
    assert run_cli("sim", "drilling", "--controller", "nope", "--shells", "1", "--json-out", j, "--force")[0] == 2
