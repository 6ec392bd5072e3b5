"""Seed 002 reaching: the JACO goal environment, its servos and IK, the reward, the checkpoint, train and eval."""
from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from conftest import run_cli

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("dm_control")

from surgkit.systems.cricothyrotomy import jaco  # noqa: E402
from surgkit.systems.cricothyrotomy.reach_env import EnvConfig, JacoReachEnv  # noqa: E402


@pytest.fixture(scope="module")
def env():
    return JacoReachEnv(EnvConfig())


def test_goal_env_passes_gymnasium_and_sb3_checkers():
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # float64 boxes and an unbounded observation are fine here
        gym_check(JacoReachEnv(EnvConfig()), skip_render_check=True)
        sb3_check(JacoReachEnv(EnvConfig()), warn=False)  # includes the goal-env compute_reward contract
    e = JacoReachEnv(EnvConfig())
    obs, _ = e.reset(seed=3)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    assert np.all(obs["desired_goal"] >= e.cfg.lo) and np.all(obs["desired_goal"] <= e.cfg.hi)


def test_arm_has_joint_servos_and_no_mocap():
    m = jaco.build_model()
    d = mujoco.MjData(m)
    assert (m.nq, m.nv, m.nu, m.nmocap) == (6, 6, 6, 0)  # fingers fixed, six arm servos, nothing welded
    assert all(m.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT for i in range(m.nu))
    assert [m.joint(m.actuator_trnid[i, 0]).name for i in range(m.nu)] == list(jaco.ARM_JOINTS)
    assert m.actuator_gainprm[0, 0] == pytest.approx(2000.0) and m.actuator_gainprm[5, 0] == pytest.approx(500.0)
    d.qpos[:] = jaco.Q_HOME
    d.ctrl[:] = jaco.Q_HOME
    mujoco.mj_step(m, d, nstep=250)  # 0.5 s holding the posture: gravity is compensated
    assert np.max(np.abs(d.qpos - jaco.Q_HOME)) < 2e-3
    d.ctrl[0] += 0.2
    d.ctrl[1] -= 0.1
    mujoco.mj_step(m, d, nstep=500)  # 1 s: the servos turn the joints to the command
    assert d.qpos[0] - jaco.Q_HOME[0] == pytest.approx(0.2, abs=5e-3)
    assert d.qpos[1] - jaco.Q_HOME[1] == pytest.approx(-0.1, abs=5e-3)
    assert np.max(np.abs(d.actuator_force)) > 0


def test_ik_step_reduces_cartesian_error_and_keeps_the_gripper_down():
    m = jaco.build_model()
    d = mujoco.MjData(m)
    site = m.site(jaco.GRIP_SITE).id
    q, err = jaco.solve_ik(m, d, site, np.array([0.40, 0.0, 0.15]))
    assert err < 1e-4
    R = d.site_xmat[site].reshape(3, 3)
    assert R[:, 2] @ np.array([0.0, 0.0, -1.0]) > 0.9999  # approach axis (site z) points at the floor
    goal = np.array([0.43, 0.02, 0.13])
    before = np.linalg.norm(goal - d.site_xpos[site])
    mujoco.mj_comPos(m, d)
    d.qpos[:] = q + jaco.ik_step(m, d, site, goal - d.site_xpos[site])
    mujoco.mj_kinematics(m, d)
    after = np.linalg.norm(goal - d.site_xpos[site])
    assert after < 0.1 * before  # one linearised step of 4 cm leaves a few mm
    mujoco.mj_comPos(m, d)
    d.qpos[:] += jaco.ik_step(m, d, site, goal - d.site_xpos[site])
    mujoco.mj_kinematics(m, d)
    assert np.linalg.norm(goal - d.site_xpos[site]) < 0.1 * after


def test_cartesian_actions_reach_a_goal_through_the_servos(env):
    """A proportional Cartesian controller drives the joints to the goal: the task is solvable to < 2 mm."""
    obs, _ = env.reset(seed=0, options={"start": [0.30, -0.10, 0.20], "goal": [0.50, 0.10, 0.08]})
    start_err = np.linalg.norm(obs["desired_goal"] - obs["achieved_goal"])
    q0 = env.data.qpos.copy()
    for _ in range(env.cfg.episode_steps):
        a = np.clip((obs["desired_goal"] - obs["achieved_goal"]) / env.cfg.action_scale_m, -1, 1)
        obs, r, term, trunc, info = env.step(a)
    assert trunc and not term
    assert start_err > 0.25 and info["distance_m"] < 0.002
    assert r == 0.0 and info["is_success"] == 1.0
    assert np.max(np.abs(env.data.qpos - q0)) > 0.3  # it got there by turning its joints


def test_target_margin_keeps_the_gripper_near_the_workspace():
    e = JacoReachEnv(EnvConfig(target_margin_m=0.05))
    e.reset(seed=0, options={"start": [0.5, 0.1, 0.2], "goal": [0.4, 0.0, 0.1]})
    for _ in range(30):
        obs, *_ = e.step(np.ones(3))
    assert np.all(obs["achieved_goal"] <= e.cfg.hi + 0.05 + 1e-3)
    assert np.all(obs["achieved_goal"] > e.cfg.hi + 0.04)  # it did go up to the limit


def test_compute_reward_vectorised_matches_scalar_and_hand_cases(env):
    rng = np.random.default_rng(0)
    ag = rng.uniform(-0.01, 0.01, (4, 5, 3))
    g = np.zeros((4, 5, 3))
    batch = env.compute_reward(ag, g, [{}] * 20)
    assert batch.shape == (4, 5)
    scalar = np.array([[env.compute_reward(ag[i, j], g[i, j], {}) for j in range(5)] for i in range(4)])
    np.testing.assert_array_equal(batch, scalar)
    eps = env.cfg.epsilon_m  # 3 mm: r = -(d > eps)
    cases = np.array([[0.002, 0, 0], [0.0029, 0, 0], [0.004, 0, 0], [0, 0.03, 0.04]])
    np.testing.assert_array_equal(env.compute_reward(cases, np.zeros_like(cases), None), [0.0, 0.0, -1.0, -1.0])
    assert eps == 0.003


def test_reach_scores_hand_worked():
    from surgkit.systems.cricothyrotomy.reach_eval import reach_scores

    s = reach_scores(np.array([0.001, 0.002, 0.0049, 0.005, 0.06]))
    assert s["success_2mm"] == pytest.approx(1 / 5)  # strictly below: 2.0 mm is not a success at 2 mm
    assert s["success_5mm"] == pytest.approx(3 / 5)
    assert s["success_5cm"] == pytest.approx(4 / 5)
    assert s["median_mm"] == pytest.approx(4.9) and s["max_mm"] == pytest.approx(60.0)
    assert s["n_goals"] == s["n"] == 5


def test_exported_actor_matches_sb3_and_loads_without_pickle(tmp_path):
    import torch

    from surgkit.models import checkpoint
    from surgkit.systems.cricothyrotomy import reach_policy
    from surgkit.systems.cricothyrotomy.reach_train import TrainConfig, make_agent

    e = JacoReachEnv(EnvConfig())
    agent = make_agent(e, TrainConfig(layers=3, units=32, learning_starts=10), seed=0)
    norm = agent.get_vec_normalize_env()
    rng = np.random.default_rng(0)
    for k, rms in norm.obs_rms.items():  # statistics as after training, so the test sees them applied
        rms.mean = rng.normal(0.3, 0.1, rms.mean.shape)
        rms.var = rng.uniform(0.01, 0.5, rms.var.shape)
    cfg, state = reach_policy.from_sb3(agent)
    assert cfg.hidden == [32, 32, 32] and cfg.obs_keys == ["achieved_goal", "desired_goal", "observation"]
    assert cfg.clip_obs == 5.0
    checkpoint.save(tmp_path / "model.pt", model_name=reach_policy.MODEL_NAME, config=cfg, state_dict=state,
                    extra={"env": EnvConfig().to_dict()})
    raw = torch.load(tmp_path / "model.pt", weights_only=True)  # no unpickling of objects
    assert raw["model"] == "reach_actor"
    model, extra = reach_policy.load(tmp_path)
    obs, _ = e.reset(seed=1)
    for _ in range(3):
        expect, _ = agent.predict(norm.normalize_obs(obs), deterministic=True)
        np.testing.assert_allclose(model.act(obs), expect, atol=1e-5)
        obs, *_ = e.step(e.action_space.sample())
    assert EnvConfig.from_dict(extra["env"]) == EnvConfig()


def test_train_then_eval_through_the_cli(tmp_path):
    run = tmp_path / "run"
    code, out, err = run_cli("train", "reach", "--config", "configs/cricothyrotomy/reach.toml", "--out", run,
                             "--seed", "0", "--set", "steps=240", "--set", "learning_starts=60",
                             "--set", "units=32", "--set", "gradient_steps=4", "--set", "env.episode_steps=20",
                             "--set", "snapshot_every=120")
    assert code == 0, err
    summary = json.loads(out)
    assert summary["steps"] == 240 and summary["episodes"] == 12
    assert (run / "model.pt").is_file() and (run / "snapshots" / "00000120" / "model.pt").is_file()
    recipe = json.loads((run / "config.json").read_text())
    assert recipe["env"]["episode_steps"] == 20 and recipe["train"]["units"] == 32 and recipe["seed"] == 0
    assert not list(run.glob("*.zip"))
    code, _, err = run_cli("train", "reach", "--out", run, "--set", "steps=10")
    assert code == 2 and "exists" in err and len(err.strip().splitlines()) == 1

    j = tmp_path / "reach.json"
    code, _, err = run_cli("eval", "--metric", "reach", "--checkpoint", run, "--goals", "3", "--seed", "5",
                           "--json-out", j)
    assert code == 0, err
    res = json.loads(j.read_text())
    assert res["n_goals"] == res["n"] == 3
    for k in ("success_5mm", "success_2mm", "success_5cm"):
        assert 0.0 <= res[k] <= 1.0
    assert res["success_2mm"] <= res["success_5mm"] <= res["success_5cm"]
    assert 0 <= res["median_mm"] <= res["max_mm"]


def test_reach_checkpoint_of_another_kind_and_bad_options_exit_2(tmp_path):
    import torch

    from surgkit.models import checkpoint

    checkpoint.save(tmp_path / "other" / "model.pt", model_name="dense", config={}, state_dict={"w": torch.zeros(1)})
    code, _, err = run_cli("eval", "--metric", "reach", "--checkpoint", tmp_path / "other", "--goals", "2")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "'dense' model, expected reach_actor" in err
    code, _, err = run_cli("eval", "--metric", "reach", "--checkpoint", tmp_path / "other", "--data", tmp_path / "x.h5")
    assert code == 2 and "takes no --data" in err
    code, _, err = run_cli("eval", "--metric", "pd", "--checkpoint", tmp_path / "other")
    assert code == 2 and "needs --data" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli("train", "reach", "--out", tmp_path / "r", "--set", "env.nope=1")
    assert code == 2 and len(err.strip().splitlines()) == 1


def test_grid_gathers_runs_and_picks_the_best(tmp_path):
    from surgkit.systems.cricothyrotomy.reach_grid import gather

    (tmp_path / "e").mkdir()
    for name, s5, med in (("l2_u128", 0.5, 4.0), ("l3_u256", 0.9, 1.0), ("l4_u512", 0.9, 2.0)):
        (tmp_path / "e" / f"{name}.json").write_text(json.dumps({"success_5mm": s5, "median_mm": med}))
    res = gather(tmp_path / "runs", tmp_path / "e")
    assert len(res["grid"]) == 9 and res["n"] == 3
    assert res["best"] == {"layers": 3, "units": 256, "success_5mm": 0.9, "median_mm": 1.0}
