"""The JACO reaching task as a gymnasium goal environment (seed 002 §2.2.2).

- **Observation** (``Dict``): ``observation`` = gripper position (m) and velocity (m/s) in the
  robot's frame (the paper's state), plus the six joint angles relative to :data:`jaco.Q_HOME`
  and their rates, which the servo dynamics depend on; ``achieved_goal`` = gripper position;
  ``desired_goal`` = the goal.
- **Action:** a Cartesian delta of the gripper in [-1, 1]^3, scaled by ``action_scale_m``
  (§2.2.2: "the relative movement of the robotic gripper in the workspace was used as the control
  input"). :func:`jaco.ik_step` turns it into a joint increment on the MuJoCo Jacobian, which
  is added to the measured joint angles and sent to the position servos; the same IK holds the
  gripper pointing down. Physics runs ``substeps`` MuJoCo steps of ``timestep_s`` per action.
  With ``target_margin_m`` set, the commanded target is kept within the workspace box grown by that
  margin (a workspace limit, as a real arm's controller would enforce).
- **Reward:** the paper's sparse reward, r = -(||ag - g|| > epsilon) (§2.2.2, "Rewards").
- **Goals and starts:** the goal and the gripper's start are drawn uniformly from the workspace box
  above the table (z = 0 is the table top); the start posture comes from IK, so every episode
  starts from a different gesture of the arm at rest.
- **Episodes** last ``episode_steps`` actions (truncated, never terminated); success is the final
  step's distance strictly below the threshold.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import gymnasium as gym
import numpy as np

from surgkit.systems.cricothyrotomy import jaco


@dataclass(frozen=True)
class EnvConfig:
    """The reaching task (flat, so that a recipe's ``[env]`` table and ``--set`` reach every field).

    :param x_min_m: workspace box (goals and starts), robot frame, table top at z = 0: x from.
    :param x_max_m: x to.
    :param y_min_m: y from.
    :param y_max_m: y to.
    :param z_min_m: z from (height of the grip site above the table).
    :param z_max_m: z to.
    :param episode_steps: actions per episode.
    :param substeps: MuJoCo steps per action (control period = substeps x timestep_s).
    :param timestep_s: MuJoCo timestep.
    :param action_scale_m: gripper displacement commanded per axis by an action component of 1 (m).
    :param epsilon_m: reward threshold epsilon of r = -(||ag - g|| > epsilon) (m).
    :param ik_damping: damping lambda of the least-squares IK step.
    :param kp_large: servo stiffness of joints 1-3 (N m / rad).
    :param kp_small: servo stiffness of joints 4-6 (N m / rad).
    :param force_large: torque limit of joints 1-3 (N m).
    :param force_small: torque limit of joints 4-6 (N m).
    :param target_margin_m: if set, the commanded gripper target (position + delta) is clipped to
        the workspace box grown by this margin, so that exploration cannot stretch the arm far
        outside the task's region; None: no limit.
    """

    x_min_m: float = 0.25
    x_max_m: float = 0.55
    y_min_m: float = -0.15
    y_max_m: float = 0.15
    z_min_m: float = 0.05
    z_max_m: float = 0.25
    episode_steps: int = 50
    substeps: int = 20
    timestep_s: float = 0.002
    action_scale_m: float = 0.02
    epsilon_m: float = 0.003
    ik_damping: float = 0.01
    kp_large: float = 2000.0
    kp_small: float = 500.0
    force_large: float = 40.0
    force_small: float = 15.0
    target_margin_m: float | None = None

    @property
    def arm(self) -> jaco.ArmConfig:
        return jaco.ArmConfig(timestep_s=self.timestep_s, kp_large=self.kp_large, kp_small=self.kp_small,
                              force_large=self.force_large, force_small=self.force_small)

    @property
    def lo(self) -> np.ndarray:
        return np.array([self.x_min_m, self.y_min_m, self.z_min_m])

    @property
    def hi(self) -> np.ndarray:
        return np.array([self.x_max_m, self.y_max_m, self.z_max_m])

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "EnvConfig":
        return cls(**d)


def goal_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.asarray(a) - np.asarray(b), axis=-1)


class JacoReachEnv(gym.Env):
    """The goal environment; see the module docstring."""

    metadata = {"render_modes": []}

    def __init__(self, cfg: EnvConfig = EnvConfig()):
        import mujoco

        self.cfg = cfg
        self.model = jaco.build_model(cfg.arm)
        self.data = mujoco.MjData(self.model)
        self._ik_data = mujoco.MjData(self.model)
        self.site = self.model.site(jaco.GRIP_SITE).id
        self.lo, self.hi = cfg.lo, cfg.hi
        n_obs = 6 + 2 * self.model.nv
        box = gym.spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float64)
        self.observation_space = gym.spaces.Dict({
            "observation": gym.spaces.Box(-np.inf, np.inf, shape=(n_obs,), dtype=np.float64),
            "achieved_goal": box,
            "desired_goal": box,
        })
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self.goal = 0.5 * (self.lo + self.hi)
        self.t = 0

    @property
    def control_dt_s(self) -> float:
        return self.cfg.substeps * self.cfg.arm.timestep_s

    def grip_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.site].copy()

    def _grip_vel(self) -> np.ndarray:
        import mujoco

        v = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self.site, v, 0)
        return v[3:]  # linear part, world frame

    def _obs(self) -> dict:
        pos = self.grip_pos()
        obs = np.concatenate([pos, self._grip_vel(), self.data.qpos - jaco.Q_HOME, self.data.qvel])
        return {"observation": obs, "achieved_goal": pos, "desired_goal": self.goal.copy()}

    def sample_point(self) -> np.ndarray:
        return self.np_random.uniform(self.lo, self.hi)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        import mujoco

        super().reset(seed=seed)
        options = options or {}
        start = np.asarray(options["start"], float) if "start" in options else self.sample_point()
        self.goal = np.asarray(options["goal"], float) if "goal" in options else self.sample_point()
        q, _ = jaco.solve_ik(self.model, self._ik_data, self.site, start)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = q
        self.data.ctrl[:] = q
        mujoco.mj_forward(self.model, self.data)
        self.t = 0
        return self._obs(), {"is_success": float(goal_distance(self.grip_pos(), self.goal) < self.cfg.epsilon_m)}

    def joint_command(self, action: np.ndarray) -> np.ndarray:
        """Servo targets for ``action``: measured angles + the resolved-rate IK increment."""
        dx = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0) * self.cfg.action_scale_m
        if self.cfg.target_margin_m is not None:
            p, m = self.grip_pos(), self.cfg.target_margin_m
            dx = np.clip(p + dx, self.lo - m, self.hi + m) - p
        dq = jaco.ik_step(self.model, self.data, self.site, dx, damping=self.cfg.ik_damping)
        return jaco.clip_to_limits(self.model, self.data.qpos + dq)

    def step(self, action):
        import mujoco

        self.data.ctrl[:] = self.joint_command(action)
        mujoco.mj_step(self.model, self.data, nstep=self.cfg.substeps)
        mujoco.mj_forward(self.model, self.data)  # kinematics and Jacobian at the new state
        self.t += 1
        obs = self._obs()
        d = float(goal_distance(obs["achieved_goal"], self.goal))
        reward = float(self.compute_reward(obs["achieved_goal"], self.goal, {}))
        info = {"is_success": float(d < self.cfg.epsilon_m), "distance_m": d}
        return obs, reward, False, self.t >= self.cfg.episode_steps, info

    def compute_reward(self, achieved_goal, desired_goal, info=None):
        """seed 002 §2.2.2: r = -(||ag - g|| > epsilon), over any leading batch shape (HER relabels)."""
        return -(goal_distance(achieved_goal, desired_goal) > self.cfg.epsilon_m).astype(np.float32)
