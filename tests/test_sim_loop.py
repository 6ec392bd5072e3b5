"""The closed loop: RCM invariant, seed 000 eqs. 1-8 pose, blind frames, measured ECM feedback, replay."""
import numpy as np
import pytest

from surgkit.core import geometry as camera_mod
from surgkit.core.geometry import KEYHOLE_M, unit
from surgkit.systems.camera.policies.static import StaticController
from surgkit.data.format import Episode, open_file, write_file
from surgkit.core.errors import SurgkitError
from surgkit.sim.config import SceneConfig
from surgkit.sim.loop import CameraSim, figures, run_episode
from surgkit.sim.replay import CART_TO_SCENE_R, ToolMotion, load_motion


def _motion(n=120, seed=0):
    t = np.arange(n) * 0.01
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0, np.pi, 4)
    p1 = np.stack([0.03 + 0.02 * np.sin(3 * t + ph[0]), 0.02 * np.cos(2 * t + ph[1]), 0.02 + 0 * t], 1)
    p2 = np.stack([-0.03 + 0.02 * np.sin(2 * t + ph[2]), 0.02 * np.sin(3 * t + ph[3]), 0.02 + 0.005 * np.sin(t)], 1)
    return ToolMotion(t_s=t, psm1=p1, psm2=p2)


class MidpointTracker:
    """Test controller: the tip 8 cm from the midpoint along the keyhole ray, plus a sway."""

    name = "midpoint"

    def __init__(self, sway=0.0):
        self.sway = sway
        self.seen = []

    def reset(self):
        self.seen = []
        self.i = 0

    def step(self, obs):
        self.seen.append(np.array(obs["ecm_tip_m"]))
        m = 0.5 * (obs["psm1_tip_m"] + obs["psm2_tip_m"]) + [self.sway * np.sin(0.1 * self.i), 0, 0]
        self.i += 1
        return m - 0.08 * unit(m - KEYHOLE_M)


@pytest.fixture(scope="module")
def sim_qpos():
    return CameraSim(SceneConfig(actuation="qpos"))


@pytest.fixture(scope="module")
def sim_pos():
    return CameraSim(SceneConfig())


@pytest.mark.parametrize("which", ["sim_qpos", "sim_pos"])
def test_rcm_invariant_tip_on_keyhole_ray(which, request):
    sim = request.getfixturevalue(which)
    rec = run_episode(sim, MidpointTracker(sway=0.02), _motion())
    k = sim.cfg.keyhole()
    for i in range(0, rec.n, 7):
        v = rec.ecm_tip[i] - k
        axis = rec.cam_R[i][:, 2]  # straight scope: optical axis = shaft axis
        assert np.linalg.norm(np.cross(unit(v), axis)) < 1e-9
        assert v @ axis > 0
    assert not rec.ik_clamped.any()


def test_rodrigues_pose_is_what_the_ecm_reaches(sim_qpos, monkeypatch):
    poses = []
    real = camera_mod.ecm_pose_towards

    def spy(p, b, R, keyhole=KEYHOLE_M):
        T = real(p, b, R, keyhole)
        poses.append((np.array(p), np.array(b), np.array(R), T))
        return T

    monkeypatch.setattr(camera_mod, "ecm_pose_towards", spy)
    rec = run_episode(sim_qpos, MidpointTracker(sway=0.01), _motion(60))
    assert len(poses) == rec.n  # one eqs. 1-8 pose per non-blind tick
    for i, (p, b, R, T) in enumerate(poses):
        # inputs are the measured pose before the tick (b = previous tick's measured tip)
        if i > 0:
            np.testing.assert_allclose(b, rec.ecm_tip[i - 1], atol=1e-12)
        # R_desired's shaft axis points along g = p - k (eqs. 1, 3-7) and T carries p (eq. 8)
        np.testing.assert_allclose(T[:3, 2], unit(p - KEYHOLE_M), atol=1e-9)
        np.testing.assert_allclose(T[:3, 3], p)
        # with direct joint setting the measured tip pose is exactly T (reachable, roll in range)
        np.testing.assert_allclose(rec.ecm_tip[i], p, atol=1e-9)
        tip_R = sim_qpos.data.site_xmat[sim_qpos.scene.tip_site].reshape(3, 3) if i == rec.n - 1 else None
        if tip_R is not None:
            np.testing.assert_allclose(tip_R, T[:3, :3], atol=1e-9)


class Flaky:
    """None for the first 5 ticks, NaN at tick 8, a wrong shape at tick 9, else a fixed point."""

    name = "flaky"

    def reset(self):
        self.i = -1

    def step(self, obs):
        self.i += 1
        if self.i < 5:
            return None
        if self.i == 8:
            return np.array([np.nan, 0.0, 0.0])
        if self.i == 9:
            return np.zeros(2)
        return np.array([0.0, 0.0, 0.08])


def test_blind_frames_counted_and_ecm_holds(sim_qpos):
    rec = run_episode(sim_qpos, Flaky(), _motion(20))
    f = figures(rec, sim_qpos.cfg)
    assert f["blind_frames"] == 7
    assert rec.blind.tolist() == [True] * 5 + [False] * 3 + [True, True] + [False] * 10
    # while blind at the start the ECM stays at its initial pose
    np.testing.assert_allclose(rec.ecm_tip[:5], np.tile(rec.ecm_tip[0], (5, 1)), atol=1e-12)
    # after tick 7 reached the point, the blind ticks 8-9 hold it
    np.testing.assert_allclose(rec.ecm_tip[8], rec.ecm_tip[7], atol=1e-12)
    assert np.isnan(rec.desired[8]).all()


def test_controller_reads_simulated_ecm_not_the_datasets(tmp_path, sim_pos):
    n = 50
    t = np.arange(n) * 0.01
    mo = _motion(n)
    decoy = np.tile([0.5, 0.5, 0.5], (n, 1))  # a dataset ECM the sim must never hand over
    f = write_file(tmp_path / "d.h5", [Episode(id="e", time_s=t, streams={
        "psm1_tip_m": mo.psm1, "psm2_tip_m": mo.psm2, "ecm_tip_m": decoy}, attrs={"frame": "scene"})], "test")
    motion = load_motion(open_file(f), "e", sim_pos.cfg)
    pol = MidpointTracker()
    rec = run_episode(sim_pos, pol, motion)
    seen = np.array(pol.seen)
    # tick i sees the tip measured after tick i-1 (its own past commands through the servos)
    np.testing.assert_allclose(seen[1:], rec.ecm_tip[:-1], atol=1e-12)
    assert np.linalg.norm(seen - 0.5, axis=1).min() > 0.3
    # position servos lag: the measured tip is not exactly the command
    assert np.abs(rec.ecm_tip[1:10] - rec.desired[1:10]).max() > 1e-5


class SetpointSpy(MidpointTracker):
    def reset(self):
        super().reset()
        self.setpoints = []

    def step(self, obs):
        self.setpoints.append(np.array(obs["ecm_setpoint_m"]))
        return super().step(obs)


@pytest.mark.parametrize("which", ["sim_qpos", "sim_pos"])
def test_setpoint_is_where_the_last_command_sent_the_tip(which, request):
    sim = request.getfixturevalue(which)
    pol = SetpointSpy()
    rec = run_episode(sim, pol, _motion(60))
    sp, seen = np.array(pol.setpoints), np.array(pol.seen)
    # tick 0: nothing commanded yet, the setpoint is the measured start; then the reachable command itself
    np.testing.assert_allclose(sp[0], seen[0], atol=1e-12)
    assert not rec.ik_clamped.any()
    np.testing.assert_allclose(sp[1:], rec.desired[:-1], atol=1e-9)
    lead = np.linalg.norm(sp[1:] - seen[1:], axis=1)
    if which == "sim_qpos":  # joints set directly: the tip is where it was sent
        assert lead.max() < 1e-9
    else:  # the servo lags: the measured tip trails the setpoint by a lot more than noise
        assert lead[5:].mean() > 1e-4


def test_static_never_moves(sim_pos):
    rec = run_episode(sim_pos, StaticController(), _motion(80))
    f = figures(rec, sim_pos.cfg)
    assert f["ecm_path_m"] < 1e-9
    assert f["blind_frames"] == 0


def _write(tmp_path, eps, splits=None):
    return write_file(tmp_path / "r.h5", eps, "test", splits=splits)


def test_replay_cart_frame_resampled_and_centred(tmp_path):
    cfg = SceneConfig()
    t = np.arange(31) / 30.0  # 1 s at 30 Hz
    p1 = np.stack([-0.03 + 0.01 * t, 1.19 + 0 * t, 0.71 + 0.01 * t], 1)
    p2 = p1 + [0.04, 0.0, 0.0]
    f = _write(tmp_path, [Episode(id="g", time_s=t + 100.0, streams={"psm1_tip_m": p1, "psm2_tip_m": p2},
                                  attrs={"frame": "cart"})])
    m = load_motion(open_file(f), "g", cfg)
    assert m.n == 101 and m.t_s[0] == 0.0 and m.t_s[-1] == pytest.approx(1.0)
    np.testing.assert_allclose(np.diff(m.t_s), 0.01)
    # mean midpoint on the work point
    np.testing.assert_allclose(m.midpoint().mean(0), cfg.work_point_m, atol=1e-12)
    # rotation is the documented half turn: PSM1 (smaller cart x) ends up on the scene's right
    assert (m.psm1[:, 0] > m.psm2[:, 0]).all()
    d_cart = p2[0] - p1[0]
    np.testing.assert_allclose(m.psm2[0] - m.psm1[0], CART_TO_SCENE_R @ d_cart, atol=1e-12)
    # linear interpolation: the 100 Hz sample at t=0.5 s lies between the 30 Hz samples
    x_cart = np.interp(0.5, t, p1[:, 2])
    np.testing.assert_allclose(m.psm1[50, 2] - m.psm1[0, 2], x_cart - p1[0, 2], atol=1e-12)


@pytest.mark.parametrize("mode", ["hold", "mirror"])
def test_replay_one_arm(tmp_path, mode):
    cfg = SceneConfig(one_arm=mode)
    t = np.arange(200) * 0.01
    p2 = np.stack([0.2 + 0.03 * np.sin(t), -0.05 + 0 * t, 0.13 + 0.01 * np.cos(t)], 1)
    f = _write(tmp_path, [Episode(id="bag", time_s=t, streams={"psm2_tip_m": p2}, attrs={"frame": "cart"})])
    m = load_motion(open_file(f), "bag", cfg)
    assert m.info["one_arm"]["present"] == "psm2"
    np.testing.assert_allclose(m.midpoint().mean(0), cfg.work_point_m, atol=1e-12)
    gap = m.psm1.mean(0) - m.psm2.mean(0)
    np.testing.assert_allclose(gap, [2 * cfg.one_arm_half_gap_m, 0, 0], atol=1e-12)
    if mode == "hold":
        assert np.ptp(m.psm1, axis=0).max() == 0.0
    else:
        # mirrored left/right: x moves opposite, y and z move together
        np.testing.assert_allclose(m.psm1[:, 0] - m.psm1[0, 0], -(m.psm2[:, 0] - m.psm2[0, 0]), atol=1e-12)
        np.testing.assert_allclose(m.psm1[:, 1:], m.psm2[:, 1:], atol=1e-12)


def test_replay_rejects_nan_and_missing_tips(tmp_path):
    t = np.arange(10) * 0.01
    bad = np.zeros((10, 3))
    bad[4, 1] = np.nan
    f = _write(tmp_path, [Episode(id="nan", time_s=t, streams={"psm1_tip_m": bad, "psm2_tip_m": bad * 0}),
                          Episode(id="none", time_s=t, streams={"x": np.zeros(10)})])
    sf = open_file(f)
    with pytest.raises(SurgkitError, match="not finite.*row 4"):
        load_motion(sf, "nan", SceneConfig())
    with pytest.raises(SurgkitError, match="neither"):
        load_motion(sf, "none", SceneConfig())
