"""The camera-control simulator (issue 6 §1): tool motion, autocamera teacher, joystick operator, file."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import run_cli

from surgkit.core.geometry import (CAMERA_DISTANCE_RANGE_M, DEFAULT_CAMERA, ECM_INSERTION_RANGE_M, KEYHOLE_M,
                            look_rotation, radial_fraction_fast)
from surgkit.systems.camera.policies.autocamera import MIN_VIEW_INSERTION_M, AutoCamera
from surgkit.systems.camera.policies.joystick import JoystickOperator
from surgkit.data.format import SurgFile
from surgkit.core.errors import SurgkitError
from surgkit.models.registry import make_controller
from surgkit.systems.camera import synth as sc

RATE = 100.0


@pytest.fixture(scope="module")
def motions():
    return [sc.simulate_tools(np.random.default_rng(i), 4000, sc.subject_style(i)) for i in range(6)]


def _drive(policy, p1, p2, ecm0=None):
    policy.reset()
    out = []
    for i in range(len(p1)):
        obs = {"psm1_tip_m": p1[i], "psm2_tip_m": p2[i], "t_s": i / RATE}
        if i == 0 and ecm0 is not None:
            obs["ecm_tip_m"] = ecm0
        out.append(policy.step(obs))
    return np.array(out)


def _hold(p, n, noise=0.0, rng=None):
    p = np.tile(np.asarray(p, float), (n, 1))
    return p + (rng.normal(0, noise, p.shape) if noise else 0.0)


# ---------------------------------------------------------------- tool motion

def test_moves_have_bell_shaped_speed_under_the_bound(motions):
    checked = 0
    for tm in motions:
        for clean in (tm.clean1, tm.clean2):
            speed = np.linalg.norm(np.diff(clean, axis=0), axis=1) * RATE
            assert speed.max() < 0.1  # well under 0.1 m/s
        for tool, i0, i1 in tm.moves:
            if i1 >= len(tm.clean1) or i1 - i0 < 30:
                continue
            clean = tm.clean1 if tool == 1 else tm.clean2
            v = np.linalg.norm(np.diff(clean[max(i0 - 1, 0):i1], axis=0), axis=1) * RATE
            peak = int(np.argmax(v))
            # bell: slow at both ends, fastest in the middle part of the move
            assert v[0] < 0.1 * v.max() and v[-1] < 0.1 * v.max()
            assert 0.2 * len(v) <= peak <= 0.8 * len(v)
            checked += 1
    assert checked > 50


def test_pauses_exist_and_both_tools_hold_still(motions):
    n_pauses = 0
    for tm in motions:
        for i0, i1 in tm.pauses:
            assert 0.1 - 1e-9 <= (i1 - i0) / RATE <= 3.0 + 1e-9
            seg = slice(i0, min(i1, len(tm.clean1)))
            assert np.ptp(tm.clean1[seg], axis=0).max() < 1e-12 and np.ptp(tm.clean2[seg], axis=0).max() < 1e-12
            n_pauses += 1
    assert n_pauses >= 6


def test_tool_separation_workspace_and_noise(motions):
    sep = np.concatenate([np.linalg.norm(tm.clean1 - tm.clean2, axis=1) for tm in motions])
    lo, hi = np.percentile(sep, [1, 99])
    assert 0.008 < lo < 0.02 and 0.05 < hi <= 0.10
    for tm in motions:
        pts = np.concatenate([tm.clean1, tm.clean2])
        extent = np.ptp(pts[:, :2], axis=0).max()
        assert 0.02 < extent < 0.16
        assert pts[:, 2].min() >= 0.0 and pts[:, 2].max() <= 0.05  # near the board
        # measured = clean + slow drift + white sensor noise: the tick-to-tick jitter is ~0.1 mm
        jitter = np.diff(tm.meas1 - tm.clean1, axis=0).std() / np.sqrt(2)
        assert 0.7e-4 < jitter < 1.3e-4


# ---------------------------------------------------------------- autocamera teacher

def test_radial_fraction_fast_matches_camera_model():
    rng = np.random.default_rng(3)
    for _ in range(20):
        e = rng.uniform(-0.05, 0.05, 3) + [0, 0, 0.1]
        u = rng.normal(size=3) + [0, 0, -2.0]
        u /= np.linalg.norm(u)
        p = e + 0.1 * u + rng.normal(0, 0.02, 3)
        ref = DEFAULT_CAMERA.radial_fraction(p[None], e, look_rotation(u))[0]
        assert np.isclose(radial_fraction_fast(*p, *e, *u, DEFAULT_CAMERA.fx / DEFAULT_CAMERA.width_px), ref)


def test_teacher_keeps_tip_on_keyhole_aim_line_and_midpoint_within_dead_zone(motions):
    tm = motions[0]
    teacher = AutoCamera()
    teacher.reset()
    p1, p2 = tm.meas1, tm.meas2
    for i in range(len(p1)):
        e = teacher.step({"psm1_tip_m": p1[i], "psm2_tip_m": p2[i], "t_s": i / RATE})
        axis = (teacher.aim_m - KEYHOLE_M) / np.linalg.norm(teacher.aim_m - KEYHOLE_M)
        assert np.linalg.norm(np.cross(e - KEYHOLE_M, axis)) < 1e-9  # tip on the keyhole-aim line
        assert np.isclose(np.linalg.norm(e - KEYHOLE_M), teacher.insertion_m)
        m = 0.5 * (p1[i] + p2[i])
        assert np.linalg.norm(m - teacher.aim_m) <= 1e-3 + 1e-12  # re-aims once the midpoint leaves the dead zone


def test_dead_zone_ecm_does_not_chase_noise():
    rng = np.random.default_rng(0)
    n = 1000
    # tools 4 cm apart, 10 cm from the camera: both project between the zones, so no zoom either
    m = np.array([0.0, 0.03, 0.02])
    p1 = _hold(m + [0.02, 0, 0], n, 1e-4, rng)
    p2 = _hold(m - [0.02, 0, 0], n, 1e-4, rng)
    ecm0 = sc.initial_ecm(m, m, 0.10)
    cmd = _drive(AutoCamera(), p1, p2, ecm0)
    assert np.abs(np.diff(cmd, axis=0)).max() == 0.0
    # without the dead zone the same noise moves the camera on almost every tick
    cmd0 = _drive(AutoCamera(dead_zone_m=0.0), p1, p2, ecm0)
    assert (np.linalg.norm(np.diff(cmd0, axis=0), axis=1) > 0).mean() > 0.9


def test_zoom_waits_for_0p3_s_of_stillness_and_steps_1mm_per_tick():
    n = 200
    m = np.array([0.0, 0.03, 0.02])
    rng = np.random.default_rng(1)
    # tools 1 cm apart at 15 cm: inside the inner zone, so the teacher should zoom in
    p1 = _hold(m + [0.005, 0, 0], n, 1e-4, rng)
    p2 = _hold(m - [0.005, 0, 0], n, 1e-4, rng)
    p1[:50, 1] += np.linspace(0, 0.01, 50)  # PSM1 moves until tick 49 (steps > 1 mm every few ticks)
    teacher = AutoCamera()
    ins = []
    ecm0 = sc.initial_ecm(p1[0], p2[0], 0.15)
    teacher.reset()
    for i in range(n):
        obs = {"psm1_tip_m": p1[i], "psm2_tip_m": p2[i], "ecm_tip_m": ecm0}
        teacher.step(obs)
        ins.append(teacher.insertion_m)
    dins = np.diff(np.array(ins), prepend=ins[0])
    # the last re-anchoring of PSM1 is the last tick on which it moved > 1 mm from its anchor
    anchor, last = p1[0], 0
    for i in range(n):
        if np.linalg.norm(p1[i] - anchor) > 1e-3:
            anchor, last = p1[i], i
    zooming = np.flatnonzero(np.abs(dins) > 1e-9)
    assert zooming[0] == last + 30  # exactly 0.3 s after both tools came to rest
    assert np.allclose(dins[zooming[0]:zooming[0] + 20], 0.001)  # 1 mm per tick, inward


def test_teacher_clamps_distance_and_insertion():
    n = 400
    # tools 2 mm apart: zooms in until the 5 cm distance floor
    m = np.array([0.0, 0.03, 0.02])
    p1, p2 = _hold(m + [0.001, 0, 0], n), _hold(m - [0.001, 0, 0], n)
    cmd = _drive(AutoCamera(), p1, p2, sc.initial_ecm(m, m, 0.12))
    d = np.linalg.norm(m - cmd, axis=1)
    assert d.min() >= CAMERA_DISTANCE_RANGE_M[0] - 1e-12 and np.isclose(d[-1], CAMERA_DISTANCE_RANGE_M[0])
    # tools 30 cm apart, 30 cm from the keyhole: zooms out until the 20 cm ceiling
    # (nearer the keyhole the zero-insertion end would stop it first)
    m2 = KEYHOLE_M + [0.0, 0.0, -0.30]
    p1, p2 = _hold(m2 + [0.15, 0, 0], n), _hold(m2 - [0.15, 0, 0], n)
    cmd = _drive(AutoCamera(), p1, p2, sc.initial_ecm(m2, m2, 0.12))
    d = np.linalg.norm(m2 - cmd, axis=1)
    assert d.max() <= CAMERA_DISTANCE_RANGE_M[1] + 1e-12 and np.isclose(d[-1], CAMERA_DISTANCE_RANGE_M[1])
    # a target 40 cm below the keyhole with tiny tools: insertion stops at the ECM's 0.255 m
    far = KEYHOLE_M + [0.0, 0.0, -0.40]
    p1, p2 = _hold(far + [0.001, 0, 0], n), _hold(far - [0.001, 0, 0], n)
    teacher = AutoCamera()
    cmd = _drive(teacher, p1, p2, KEYHOLE_M + [0, 0, -0.2])
    ins = np.linalg.norm(cmd - KEYHOLE_M, axis=1)
    assert ins.max() <= ECM_INSERTION_RANGE_M[1] + 1e-12 and np.isclose(ins[-1], ECM_INSERTION_RANGE_M[1])
    # widely spread tools close under the keyhole: zooming out stops at the smallest viewing insertion
    near = KEYHOLE_M + [0.0, 0.0, -0.12]
    p1, p2 = _hold(near + [0.1, 0, 0], n), _hold(near - [0.1, 0, 0], n)
    cmd = _drive(AutoCamera(), p1, p2, sc.initial_ecm(near, near, 0.06))
    ins = np.linalg.norm(cmd - KEYHOLE_M, axis=1)
    assert ins.min() >= MIN_VIEW_INSERTION_M - 1e-12 and np.isclose(ins[-1], MIN_VIEW_INSERTION_M)
    assert MIN_VIEW_INSERTION_M >= ECM_INSERTION_RANGE_M[0]


def test_teacher_output_depends_on_history():
    # identical tool positions on the last tick, different histories -> different commands,
    # which is why a frame-wise model cannot learn the zoom
    m = np.array([0.0, 0.03, 0.02])
    still1, still2 = _hold(m + [0.004, 0, 0], 100), _hold(m - [0.004, 0, 0], 100)
    moved1 = still1.copy()
    moved1[:90, 0] += np.linspace(0.02, 0.0, 90)
    ecm0 = sc.initial_ecm(m, m, 0.15)
    a = _drive(AutoCamera(), still1, still2, ecm0)[-1]
    b = _drive(AutoCamera(), moved1, still2, ecm0)[-1]
    assert np.linalg.norm(a - b) > 0.01


# ---------------------------------------------------------------- joystick operator

def _jump_scene(n=300, jump_at=100):
    m = np.array([0.0, 0.03, 0.02])
    p1, p2 = _hold(m + [0.02, 0, 0], n), _hold(m - [0.02, 0, 0], n)
    p1[jump_at:] += [0.05, 0, 0]
    p2[jump_at:] += [0.05, 0, 0]
    return p1, p2, sc.initial_ecm(m, m, 0.12)


def test_joystick_reacts_after_200_to_400_ms_with_a_smooth_burst():
    p1, p2, ecm0 = _jump_scene()
    delays = []
    for seed in range(12):
        op = JoystickOperator(seed=seed, lapse_prob=0.0)
        cmd = _drive(op, p1, p2, ecm0)
        assert op.triggers[0] == 100  # the jump takes the midpoint out of the comfort zone
        moving = np.flatnonzero(np.linalg.norm(np.diff(cmd, axis=0), axis=1) > 0) + 1
        delays.append((moving[0] - 100) / RATE)
        step = np.linalg.norm(np.diff(cmd[moving[0] - 1:], axis=0), axis=1)
        burst = step[: np.flatnonzero(step > 0)[-1] + 1] if (step > 0).any() else step
        assert burst[0] < 0.1 * burst.max() and burst[-1] < 0.1 * burst.max()  # smooth start and stop
    assert min(delays) >= 0.2 and max(delays) <= 0.4
    assert len(set(delays)) > 3  # varies from event to event


def test_joystick_sometimes_lets_a_tool_leave_the_view():
    ep = sc.make_episode("j", "joystick", 4, 1, 5, 60.0)
    # the operator waits in a comfort zone, so the camera is still most of the time
    still = (np.linalg.norm(np.diff(ep.streams["ecm_cmd_m"], axis=0), axis=1) == 0).mean()
    assert still > 0.5
    lapse = JoystickOperator(seed=0, lapse_prob=1.0)
    p1, p2, ecm0 = _jump_scene(600)
    cmd = _drive(lapse, p1, p2, ecm0)
    moving = np.flatnonzero(np.linalg.norm(np.diff(cmd, axis=0), axis=1) > 0) + 1
    assert moving[0] - 100 >= 50  # a lapse: the operator ignored the trigger for >= 0.5 s


# ---------------------------------------------------------------- episodes, file, CLI

def test_plan_mix_and_splits():
    plan = sc.plan_episodes(100.0, 3)
    assert len(plan) == 100
    ops = [p["operator"] for p in plan]
    assert ops.count("autocamera") == 70  # 70:30 by duration (episodes are equally long)
    assert len({p["subject"] for p in plan}) == 20
    splits = sc.make_splits(plan, 3)
    ids = {p["id"] for p in plan}
    for prefix in ("", "gru/"):
        parts = [set(splits[prefix + s]) for s in ("train", "valid", "test")]
        assert set.union(*parts) == ids and sum(map(len, parts)) == len(ids)
    assert splits["test"] == splits["gru/test"]
    assert [len(splits[k]) for k in ("train", "valid", "test")] == [70, 20, 10]
    assert [len(splits[k]) for k in ("gru/train", "gru/valid", "gru/test")] == [60, 30, 10]
    op_of = {p["id"]: p["operator"] for p in plan}
    assert sum(op_of[e] == "autocamera" for e in splits["test"]) == 7  # stratified by operator
    # short datasets: equal episodes no longer than --episode-seconds
    plan = sc.plan_episodes(1.5, 0, episode_seconds=60)
    assert len(plan) == 2 and all(np.isclose(p["seconds"], 45.0) for p in plan)


def test_generate_writes_streams_attrs_and_splits(tmp_path):
    out = tmp_path / "cam.h5"
    summary = sc.generate(out, 0.5, 7, episode_seconds=3.0)
    assert summary["frames"] == 3000 and summary["episodes"] == 10
    assert summary["autocamera_fraction"] == 0.7
    f = SurgFile(out)
    eid = f.split("test")[0]
    assert f.split("test") == f.split("gru/test")
    assert set(f.split("train")) | set(f.split("valid")) == set(f.split("gru/train")) | set(f.split("gru/valid"))
    a = f.episode_attrs(eid)
    for k in ("operator", "user", "trial", "seed", "rate_hz", "source_file", "frame", "keyhole_m"):
        assert k in a
    assert a["rate_hz"] == 100.0 and a["frame"] == "scene" and a["source_file"] == "synth camera"
    for e in f.episode_ids():
        n = f.n_frames(e)
        for s in ("psm1_tip_m", "psm2_tip_m", "ecm_tip_m", "ecm_cmd_m"):
            assert f.stream(e, s).shape == (n, 3) and np.isfinite(f.stream(e, s)).all()
        cmd = f.stream(e, "ecm_cmd_m")
        act = f.stream(e, "teacher_active")
        assert act.shape == (n,)
        step = np.r_[0.0, np.linalg.norm(np.diff(cmd, axis=0), axis=1)]
        assert np.all(act[step > 3e-4] == 1)
        # the recorded ECM follows the command closely (servo lag + encoder noise)
        assert np.linalg.norm(f.stream(e, "ecm_tip_m") - cmd, axis=1).max() < 0.01
        ins = f.stream(e, "ecm_insertion_m")
        assert np.allclose(ins, np.linalg.norm(f.stream(e, "ecm_tip_m") - KEYHOLE_M, axis=1))
        assert ins.min() > MIN_VIEW_INSERTION_M - 1e-3  # the camera direction tip - keyhole is well defined
    f.close()


def test_generation_is_deterministic_for_a_seed(tmp_path):
    a = sc.make_episode("e", "autocamera", 2, 1, 11, 5.0)
    b = sc.make_episode("e", "autocamera", 2, 1, 11, 5.0)
    c = sc.make_episode("e", "autocamera", 2, 1, 12, 5.0)
    for k in a.streams:
        assert np.array_equal(a.streams[k], b.streams[k])
    assert not np.array_equal(a.streams["psm1_tip_m"], c.streams["psm1_tip_m"])
    sc.generate(tmp_path / "a.h5", 0.1, 5, episode_seconds=2.0)
    sc.generate(tmp_path / "b.h5", 0.1, 5, episode_seconds=2.0)
    fa, fb = SurgFile(tmp_path / "a.h5"), SurgFile(tmp_path / "b.h5")
    assert fa.episode_ids() == fb.episode_ids() and fa.split("gru/valid") == fb.split("gru/valid")
    for e in fa.episode_ids():
        assert fa.episode_attrs(e)["operator"] == fb.episode_attrs(e)["operator"]
        assert np.array_equal(fa.stream(e, "ecm_tip_m"), fb.stream(e, "ecm_tip_m"))


def test_cli_generates_and_rejects_bad_input(tmp_path):
    out = tmp_path / "c.h5"
    code, stdout, _ = run_cli("synth", "camera", "-o", out, "--minutes", "0.05", "--seed", "1", "--episode-seconds", "1.5")
    assert code == 0 and out.exists() and '"frames": 300' in stdout
    before = out.read_bytes()
    code, _, err = run_cli("synth", "camera", "-o", out, "--minutes", "0.05")
    assert code == 2 and "--force" in err and out.read_bytes() == before
    for bad in (["--minutes", "0"], ["--minutes", "-1"], ["--minutes", "1", "--autocamera-fraction", "1.5"],
                ["--minutes", "1", "--episode-seconds", "0"]):
        code, _, err = run_cli("synth", "camera", "-o", tmp_path / "x.h5", *bad)
        assert code == 2 and err.startswith("error:") and len(err.strip().splitlines()) == 1
        assert not (tmp_path / "x.h5").exists()
    with pytest.raises(SurgkitError):
        sc.make_episode("e", "clutch", 0, 1, 0, 1.0)


def test_registry_controllers_step_and_scan_tracks_at_fixed_distance():
    m = np.array([0.01, 0.03, 0.02])
    obs = {"psm1_tip_m": m + [0.02, 0, 0], "psm2_tip_m": m - [0.02, 0, 0],
           "ecm_tip_m": sc.initial_ecm(m, m, 0.1), "t_s": 0.0}
    for name in ("autocamera", "scan", "joystick"):
        pol = make_controller(name, camera=DEFAULT_CAMERA, seed=0)
        pol.reset()
        assert np.asarray(pol.step(obs)).shape == (3,)
    scan = make_controller("scan")
    scan.reset()
    scan.step(obs)
    for dx in np.linspace(0, 0.03, 10):  # follows every motion, keeps the 10 cm distance
        o = dict(obs, psm1_tip_m=obs["psm1_tip_m"] + [dx, 0, 0], psm2_tip_m=obs["psm2_tip_m"] + [dx, 0, 0])
        e = scan.step(o)
        mid = m + [dx, 0, 0]
        assert np.isclose(np.linalg.norm(mid - e), 0.1)
        assert np.linalg.norm(np.cross(e - KEYHOLE_M, mid - KEYHOLE_M)) < 1e-12


def test_lowpass_matches_the_recursion():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 2))
    a, y0 = 0.8, np.array([1.0, -2.0])
    ref, prev = np.empty_like(x), y0.copy()
    for i in range(len(x)):
        prev = a * prev + (1 - a) * x[i]
        ref[i] = prev
    assert np.allclose(sc.lowpass1(x, a, y0), ref, atol=1e-10)


def test_fast_teacher_loop_equals_the_policy_interface(motions):
    # the simulator's plain-float loop and Policy.step (what eval and the sim call) agree exactly
    tm = motions[1]
    p1, p2 = tm.meas1[:1500], tm.meas2[:1500]
    ecm0 = sc.initial_ecm(p1[0], p2[0], 0.1)
    fast, _, _ = sc.run_autocamera(AutoCamera(), p1, p2, ecm0)
    assert np.array_equal(fast, _drive(make_controller("autocamera"), p1, p2, ecm0))


def test_tool_speed_scale_speeds_up_the_tools_and_is_recorded(tmp_path):
    eps = {k: sc.make_episode("e", "autocamera", 3, 1, 11, 20.0, speed_scale=k) for k in (1.0, 2.2)}
    peak = {k: float(np.max(np.linalg.norm(np.diff(e.streams["psm1_tip_m"], axis=0), axis=1))) * 100.0
            for k, e in eps.items()}
    assert peak[2.2] > 1.6 * peak[1.0]  # m/s; the noise floor keeps it short of the full 2.2
    assert eps[2.2].attrs["tool_speed_scale"] == 2.2
    code, _, err = run_cli("synth", "camera", "-o", tmp_path / "x.h5", "--minutes", "0.1", "--tool-speed-scale", "0")
    assert code == 2 and "--tool-speed-scale" in err and not (tmp_path / "x.h5").exists()


def test_one_arm_episodes_hold_one_tool_still_and_leave_the_rest_of_the_plan_unchanged(tmp_path):
    ep = sc.make_episode("e", "autocamera", 4, 1, 12, 20.0, hold_tool=1)
    p1, p2 = ep.streams["psm1_tip_m"], ep.streams["psm2_tip_m"]
    # the held tool wanders only by the hand drift and sensor noise (sub-mm); the other moves cm
    assert np.ptp(p2, axis=0).max() < 2e-3 and np.ptp(p1, axis=0).max() > 1e-2
    assert ep.attrs["hold_tool"] == 1
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    sc.generate(a, 1.0, 5, episode_seconds=10.0)
    sc.generate(b, 1.0, 5, episode_seconds=10.0, one_arm_fraction=0.5)
    fa, fb = SurgFile(a), SurgFile(b)
    holds = [fb.episode_attrs(e)["hold_tool"] for e in fb.episode_ids()]
    assert any(h >= 0 for h in holds) and any(h < 0 for h in holds)
    for e in fa.episode_ids():  # the two-tool episodes are the very same as without the option
        if fb.episode_attrs(e)["hold_tool"] < 0:
            np.testing.assert_array_equal(fa.stream(e, "psm1_tip_m"), fb.stream(e, "psm1_tip_m"))


def test_pause_free_episodes_never_let_the_autocamera_zoom_and_leave_the_rest_unchanged(tmp_path):
    from surgkit.systems.camera.policies.autocamera import AutoCamera, teacher_trace

    kw = dict(hold_tool=0, speed_scale=2.2)
    paused = sc.make_episode("e", "autocamera", 6, 1, 13, 30.0, **kw)
    free = sc.make_episode("e", "autocamera", 6, 1, 13, 30.0, pause_free=True, **kw)
    assert free.attrs["pause_free"] == 1 and paused.attrs["pause_free"] == 0
    still = {}
    for name, ep in (("paused", paused), ("free", free)):
        tr = teacher_trace(AutoCamera(), ep.streams["psm1_tip_m"], ep.streams["psm2_tip_m"], ep.streams["ecm_cmd_m"][0])
        still[name] = float(np.mean(tr["still"]))
    # the teacher's zoom gate (both tools still for 0.3 s) opens in the paused episode's pauses; without
    # pauses only on the odd tick before the first move starts
    assert still["paused"] > 0.05 and still["free"] < 0.002
    ins = free.streams["ecm_insertion_m"]
    assert np.ptp(ins[5:]) < 1e-3  # no zoom: only the servo's settling and the encoder noise
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    sc.generate(a, 2.0, 5, episode_seconds=10.0)
    sc.generate(b, 2.0, 5, episode_seconds=10.0, pause_free_fraction=0.5)
    fa, fb = SurgFile(a), SurgFile(b)
    flags = [fb.episode_attrs(e)["pause_free"] for e in fb.episode_ids()]
    assert 0 < sum(flags) < len(flags)
    for e in fa.episode_ids():
        if not fb.episode_attrs(e)["pause_free"]:
            np.testing.assert_array_equal(fa.stream(e, "psm1_tip_m"), fb.stream(e, "psm1_tip_m"))
    code, _, err = run_cli("synth", "camera", "-o", tmp_path / "x.h5", "--minutes", "0.1", "--pause-free-fraction", "2")
    assert code == 2 and "--pause-free-fraction" in err and not (tmp_path / "x.h5").exists()


def test_tool_spread_scale_widens_the_far_separations_and_is_recorded(tmp_path):
    eps = {k: sc.make_episode("e", "autocamera", 2, 1, 14, 120.0, spread_scale=k) for k in (1.0, 1.8)}
    sep = {k: np.linalg.norm(e.streams["psm1_tip_m"] - e.streams["psm2_tip_m"], axis=1) for k, e in eps.items()}
    # the near end of the range is kept, the far end stretched (the board clips the widest targets)
    assert np.percentile(sep[1.8], 95) > 1.3 * np.percentile(sep[1.0], 95)
    assert eps[1.8].attrs["tool_spread_scale"] == 1.8
    code, _, err = run_cli("synth", "camera", "-o", tmp_path / "x.h5", "--minutes", "0.1", "--tool-spread-scale", "0")
    assert code == 2 and "--tool-spread-scale" in err and not (tmp_path / "x.h5").exists()
