"""GRACE against SCAN: the paper's SCAN (eq. 1), the hold rules, the follower, the path measure, the study."""
import itertools
import json

import numpy as np
import pytest
from conftest import run_cli

from surgkit.systems.gestures.policies import Follower, GraceCamera, ScanEq1, zoom_tip
from surgkit.systems.gestures import scan_study as S

K = np.array([0.0, 0.0, 0.2])


def _obs(t, p1, p2, left=0, right=0, ecm=(0.0, 0.0, 0.1)):
    return {"t_s": t, "dt_s": 0.01, "psm1_tip_m": np.asarray(p1, float), "psm2_tip_m": np.asarray(p2, float),
            "ecm_tip_m": np.asarray(ecm, float), "label/gesture_left": left, "label/gesture_right": right}


def test_paper_scan_is_midpoint_plus_eq1_hand_worked():
    # M = origin, d = 4 cm, keyhole straight above: CT = M - (0.09 + 0.35 * 0.04) * (0, 0, -1)
    c = ScanEq1(keyhole_m=K)
    out = c.step(_obs(0.0, [0.02, 0, 0], [-0.02, 0, 0]))
    np.testing.assert_allclose(out, [0, 0, 0.104], atol=1e-12)
    # tools apart by 10 cm: the camera backs off along the same ray to 0.09 + 0.035 m
    out = c.step(_obs(0.01, [0.05, 0, 0], [-0.05, 0, 0]))
    np.testing.assert_allclose(out, [0, 0, 0.125], atol=1e-12)


def test_surgkit_scan_keeps_its_distance_where_the_papers_zooms():
    from surgkit.systems.camera.policies.scan import Scan

    fixed, eq1 = Scan(K), ScanEq1(keyhole_m=K)
    d_fixed, d_eq1 = [], []
    for k, half in enumerate((0.01, 0.03, 0.05)):
        o = _obs(0.01 * k, [half, 0, 0], [-half, 0, 0], ecm=(0, 0, 0.1))
        d_fixed.append(np.linalg.norm(fixed.step(o)))
        d_eq1.append(np.linalg.norm(eq1.step(o)))
    np.testing.assert_allclose(d_fixed, 0.1, atol=1e-12)
    np.testing.assert_allclose(d_eq1, [0.09 + 0.35 * 2 * h for h in (0.01, 0.03, 0.05)], atol=1e-12)


def test_hold_pose_against_hold_centre():
    p1, p2 = np.array([0.02, 0.01, 0.0]), np.array([-0.02, -0.01, 0.0])
    q1, q2 = np.array([0.05, 0.01, 0.0]), np.array([-0.05, -0.01, 0.0])  # same midpoint, tools apart
    kw = dict(gestures="labels", keyhole_m=K, weight=1.0, follow_hz=0.0, max_speed_mps=0.0)
    for hold in ("pose", "centre"):
        c = GraceCamera(hold=hold, **kw)
        np_out = c.step(_obs(0.0, p1, p2, left=0, right=1))  # NP: SC = M, eq. 1
        np.testing.assert_allclose(np_out, zoom_tip(0.5 * (p1 + p2), np.linalg.norm(p1 - p2), K), atol=1e-12)
        nh_out = c.step(_obs(1 / 30, q1, q2, left=0, right=0))  # NH with the tools further apart
        if hold == "pose":
            np.testing.assert_allclose(nh_out, np_out, atol=1e-12)  # the tip does not move
        else:
            np.testing.assert_allclose(nh_out, zoom_tip(0.5 * (p1 + p2), np.linalg.norm(q1 - q2), K), atol=1e-12)
    from surgkit.core.errors import SurgkitError

    with pytest.raises(SurgkitError):
        GraceCamera(gestures="labels", hold="zoom")


def test_law_for_each_gesture_with_weight_and_line():
    line = [[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]
    p1, p2 = np.array([0.03, 0.02, 0.01]), np.array([-0.01, -0.04, 0.01])
    d = np.linalg.norm(p1 - p2)
    P = np.array([0.01, 0.0, 0.0])  # midpoint (0.01, -0.01, 0.01) on the x axis
    c = GraceCamera(gestures="labels", keyhole_m=K, weight=0.25, line=line, follow_hz=0.0, max_speed_mps=0.0)
    out = c.step(_obs(0.0, p1, p2, 0, 1))  # NP: 0.25 P + 0.75 PSM1
    np.testing.assert_allclose(out, zoom_tip(0.25 * P + 0.75 * p1, d, K), atol=1e-12)
    out = c.step(_obs(1 / 30, p1, p2, 1, 1))  # ST wins over the right arm: 0.25 P + 0.75 PSM2
    np.testing.assert_allclose(out, zoom_tip(0.25 * P + 0.75 * p2, d, K), atol=1e-12)
    tb = c.step(_obs(2 / 30, p1, p2, 0, 2))  # TB: frozen on entry
    np.testing.assert_allclose(tb, zoom_tip(0.25 * P + 0.75 * p1, d, K), atol=1e-12)
    out = c.step(_obs(3 / 30, p1 + 0.01, p2 - 0.01, 0, 2))
    np.testing.assert_allclose(out, tb, atol=1e-12)


def test_follower_passthrough_speed_limit_and_step_response():
    f = Follower(0.0, 0.0)
    f.reset(np.zeros(3))
    np.testing.assert_allclose(f.step(np.array([0.3, 0, 0]), 0.01), [0.3, 0, 0], atol=1e-12)
    f = Follower(0.0, 0.05)
    f.reset(np.zeros(3))
    assert np.linalg.norm(f.step(np.array([0.3, 0, 0]), 0.01)) == pytest.approx(0.05 * 0.01)
    # critically damped: x(t) = g (1 - (1 + w t) e^{-w t}), no overshoot
    f, g, dt = Follower(1.0, 0.0), 0.02, 1e-4
    f.reset(np.zeros(3))
    w = 2 * np.pi
    xs = [f.step(np.array([g, 0, 0]), dt)[0] for _ in range(int(1.0 / dt))]
    assert max(xs) <= g + 1e-12
    assert xs[-1] == pytest.approx(g * (1 - (1 + w) * np.exp(-w)), rel=2e-3)


def test_preferential_line_recovers_a_known_line():
    u = np.array([1.0, 2.0, 0.5]) / np.linalg.norm([1.0, 2.0, 0.5])
    c = np.array([0.01, -0.02, 0.03])
    t = np.linspace(-0.03, 0.05, 9)
    v = np.cross(u, [0.0, 0.0, 1.0])
    v /= np.linalg.norm(v)
    off = 0.002 * np.array([1.0, -1.0] * 4 + [0.0])  # +-2 mm across the line, mean 0
    off -= off.mean()
    pts = c + np.outer(t, u) + np.outer(off, v)
    mask = np.ones(len(pts), bool)
    mask_extra = np.concatenate([mask, [False]])
    L = S.preferential_line(np.vstack([pts, [[9.0, 9.0, 9.0]]]), mask_extra)  # masked-out point ignored
    a, b = np.asarray(L["points"])
    assert L["n"] == 9
    assert abs(abs(np.dot((b - a) / np.linalg.norm(b - a), u)) - 1) < 1e-3
    assert L["length_m"] == pytest.approx(0.08, rel=1e-2)
    assert L["rms_off_line_m"] == pytest.approx(np.sqrt(np.mean(off ** 2)), rel=5e-2)
    assert S.preferential_line(pts, np.zeros(len(pts), bool)) is None


def test_path_measure_on_a_hand_worked_trajectory():
    from surgkit.sim.config import SceneConfig
    from surgkit.sim.loop import EpisodeRecord

    cfg = SceneConfig()
    k = cfg.keyhole()
    th = 0.3
    # 5 cm in along the keyhole ray, then a 0.3 rad swing at 15 cm (no insertion change), then 3 cm sideways
    tip = k + np.array([[0, 0, -0.10], [0, 0, -0.15], [0.15 * np.sin(th), 0, -0.15 * np.cos(th)],
                        [0.15 * np.sin(th) + 0.03, 0, -0.15 * np.cos(th)]])
    chord = 2 * 0.15 * np.sin(th / 2)
    desired = tip.copy()
    desired[1] = np.nan  # a blind tick: the commanded path joins the commands on either side
    n = len(tip)
    rec = EpisodeRecord(t_s=np.arange(n) * 0.01, psm1=np.zeros((n, 3)), psm2=np.zeros((n, 3)), ecm_tip=tip,
                        cam_pos=tip, cam_R=np.tile(np.eye(3), (n, 1, 1)), desired=desired, q=np.zeros((n, 4)),
                        blind=np.isnan(desired[:, 0]), ik_clamped=np.zeros(n, bool), wall_s=1.0)
    full = S.trial_figures(rec, cfg)
    assert full["ecm_path_m"] == pytest.approx(0.05 + chord + 0.03)
    assert full["cmd_path_m"] == pytest.approx(np.linalg.norm(tip[2] - tip[0]) + 0.03)
    last_r = np.linalg.norm(tip[3] - k)
    assert full["insertion_path_m"] == pytest.approx(0.05 + (last_r - 0.15))
    assert full["frames"] == 4
    pre = S.trial_figures(rec, cfg, 3)
    assert pre["ecm_path_m"] == pytest.approx(0.05 + chord) and pre["frames"] == 3
    assert pre["insertion_path_m"] == pytest.approx(0.05)


def _signed_rank_brute(d):
    # independent: the statistic's distribution by enumerating all sign flips of the ranks (no ties here)
    r = np.argsort(np.argsort(np.abs(d))) + 1
    w = r[np.asarray(d) > 0].sum()
    ws = [sum(ri for ri, s in zip(r, signs) if s) for signs in itertools.product((0, 1), repeat=len(d))]
    lo = np.mean([x <= w for x in ws])
    hi = np.mean([x >= w for x in ws])
    return min(1.0, 2 * min(lo, hi))


def test_signed_rank_p():
    assert S.signed_rank_p([1.0, 2.0, 3.0, 4.0, 5.0]) == pytest.approx(2 / 32)  # all one sign, n = 5
    assert S.signed_rank_p([]) == 1.0
    rng = np.random.default_rng(0)
    for _ in range(10):
        d = rng.normal(0.3, 1.0, size=7)
        assert S.signed_rank_p(d) == pytest.approx(_signed_rank_brute(d))


def test_study_on_a_tiny_synthetic_file(suturing_h5, tmp_path):
    out = tmp_path / "study.json"
    conds = ["scan", "scan_eq1+f", "grace_lab w.5 f", "grace_lab w1 line f"]
    code = S.main(["--grace-data", str(suturing_h5), "--seconds", "2", "--prefix-s", "1", "--trials", "user1_1",
                   "user2_1", "--conditions", *conds, "--out", str(out)])
    assert code == 0
    res = json.loads(out.read_text())
    assert list(res["conditions"]) == conds
    for name in conds:
        r = res["conditions"][name]
        assert r["full"]["frames"] == sum(t["frames"] for t in res["trials"].values()) >= 2 * 200
        assert r["prefix"]["frames"] == 2 * 100  # 1 s at 100 Hz per trial
        assert 0 <= r["prefix"]["ecm_path_m"] <= r["full"]["ecm_path_m"]
        tot = sum(t["full"]["ecm_path_m"] for t in r["trials"].values())
        assert r["full"]["ecm_path_m"] == pytest.approx(tot)
    cmp_ = res["comparisons"]["grace_lab w1 line f"]["scan_eq1+f"]["full"]
    assert cmp_["n"] == 2 and 0 < cmp_["p_signed_rank"] <= 1
    assert res["trials"]["user1_1"]["line"]["n"] > 0
    # no --force: the output is not overwritten; bad --conditions / --run are one-line errors
    before = out.read_text()
    assert S.main(["--grace-data", str(suturing_h5), "--seconds", "1", "--conditions", "scan", "--out", str(out)]) == 2
    assert out.read_text() == before
    other = tmp_path / "other.json"
    assert S.main(["--grace-data", str(suturing_h5), "--conditions", "nope", "--out", str(other)]) == 2
    assert S.main(["--grace-data", str(suturing_h5), "--run", str(tmp_path), "--out", str(other)]) == 2
    assert not other.exists()
