"""The 100 Hz closed loop: tools move, the controller asks for an ECM tip, the ECM goes there.

Each tick ``i``:

1. the replayed tool tips for tick ``i`` are set on the mocap bodies (shafts re-aimed at
   their ports);
2. the controller gets an observation: the tool tips (scene frame), the ECM tip *measured
   in the simulation* (the result of its own past commands, never the dataset's ECM), the
   ECM's *setpoint* (the tip of the joints last commanded, as the dVRK's ``setpoint_cp``
   reports it: ahead of the measured tip by the servo's lag), the time, and the recording's
   other streams in their source frame (see :func:`observation`);
3. a desired tip ``p`` becomes a pose by seed 000 eqs. 1-8 (:func:`surgkit.core.geometry.ecm_pose_towards`:
   g = p - k, c = b - k, R_cg by Rodrigues, R_desired = R_cg R_current, T = [R_desired p]),
   with ``b`` and ``R_current`` the measured tip pose;
4. the ECM inverse kinematics turn T into joints, clamped to the joint limits;
5. the joints are commanded (position servos, or set directly with ``actuation="qpos"``) and
   the physics is stepped for one tick (``1/rate`` s);
6. the measured tip and camera poses are read back from MuJoCo and recorded: frame ``i``
   is what the camera sees after tick ``i``.

A controller returning ``None`` (or a non-finite point) is *blind* for that tick: the ECM
holds its last command and the frame is counted in ``blind_frames``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from surgkit.core import geometry as camera_mod
from surgkit.core.geometry import unit
from surgkit.core.policy import Policy
from surgkit.sim.config import SceneConfig
from surgkit.sim.mjcf import CV_TO_MJ, Scene, build_scene, setup_gl
from surgkit.sim.replay import ToolMotion


def _shaft_quat(tip: np.ndarray, port: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) turning +z onto the tip->port direction (shortest arc)."""
    # scalar math: this runs twice per tick and numpy's per-call overhead dominates 3-vectors
    dx, dy, dz = float(port[0] - tip[0]), float(port[1] - tip[1]), float(port[2] - tip[2])
    n = math.sqrt(dx * dx + dy * dy + dz * dz) or 1.0
    dx, dy, dz = dx / n, dy / n, dz / n
    # shortest rotation from e_z to d: q = (1 + e_z.d, e_z x d), normalised
    w = 1.0 + dz
    if w < 1e-9:
        return np.array([0.0, 1.0, 0.0, 0.0])
    s = math.sqrt(w * w + dx * dx + dy * dy)
    return np.array([w / s, -dy / s, dx / s, 0.0])


class CameraSim:
    """The MuJoCo scene plus the few operations the loop needs."""

    def __init__(self, cfg: SceneConfig | None = None, scene: Scene | None = None):
        setup_gl()
        import mujoco

        self._mj = mujoco
        self.scene = scene or build_scene(cfg)
        self.cfg = self.scene.cfg
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        self.ecm = self.scene.ecm
        self.base_inv = np.linalg.inv(self.scene.base_T)
        self.keyhole = self.cfg.keyhole()
        self.ports = (np.asarray(self.cfg.psm1_port_m, float), np.asarray(self.cfg.psm2_port_m, float))
        if self.cfg.actuation not in ("position", "qpos"):
            from surgkit.core.errors import SurgkitError

            raise SurgkitError(f"unknown actuation {self.cfg.actuation!r}; use position or qpos", field="actuation")

    # -- state
    def reset(self, q: np.ndarray) -> None:
        """Zero the state with the ECM at ``q``, keeping the tools where they were last set."""
        mocap = (self.data.mocap_pos.copy(), self.data.mocap_quat.copy())
        self._mj.mj_resetData(self.model, self.data)
        self.data.mocap_pos[:], self.data.mocap_quat[:] = mocap
        self.data.qpos[self.scene.joint_qpos] = q
        self.data.ctrl[:] = q
        self._mj.mj_forward(self.model, self.data)

    def set_tools(self, p1: np.ndarray, p2: np.ndarray) -> None:
        d = self.data
        for k, p in enumerate((p1, p2)):
            d.mocap_pos[self.scene.mocap_tip[k]] = p
            d.mocap_pos[self.scene.mocap_shaft[k]] = p
            d.mocap_quat[self.scene.mocap_shaft[k]] = _shaft_quat(p, self.ports[k])

    def command(self, q: np.ndarray) -> None:
        if self.cfg.actuation == "qpos":
            self.data.qpos[self.scene.joint_qpos] = q
            self.data.qvel[self.scene.joint_dof] = 0.0
        self.data.ctrl[:] = q

    def advance(self) -> None:
        """One control tick of physics."""
        if self.cfg.actuation == "qpos":
            self._mj.mj_forward(self.model, self.data)
            self.data.time += self.cfg.dt_s
            return
        for _ in range(self.cfg.substeps):
            self._mj.mj_step(self.model, self.data)
        self._mj.mj_kinematics(self.model, self.data)  # poses of the final state, incl. mocap
        self._mj.mj_camlight(self.model, self.data)

    # -- measurements (scene frame)
    def tip_pose(self) -> tuple[np.ndarray, np.ndarray]:
        s = self.scene.tip_site
        return self.data.site_xpos[s].copy(), self.data.site_xmat[s].reshape(3, 3).copy()

    def camera_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Camera centre and camera-to-world rotation in OpenCV axes."""
        c = self.scene.camera_id
        return self.data.cam_xpos[c].copy(), self.data.cam_xmat[c].reshape(3, 3) @ CV_TO_MJ

    def q_measured(self) -> np.ndarray:
        return self.data.qpos[self.scene.joint_qpos].copy()

    # -- poses
    def setpoint_tip(self, q: np.ndarray) -> np.ndarray:
        """Scene-frame tip of joints ``q`` (forward kinematics): where a command sends the tip."""
        return (self.scene.base_T @ self.ecm.fk(q))[:3, 3]

    def solve(self, T_scene: np.ndarray):
        """IK (within limits) of a scene-frame tip pose."""
        return self.ecm.ik(self.base_inv @ T_scene)

    def q_looking_at(self, target: np.ndarray, distance: float) -> np.ndarray:
        """Joints with the tip on the keyhole ray to ``target``, ``distance`` short of it, zero roll."""
        g = np.asarray(target, float) - self.keyhole
        reach = max(float(np.linalg.norm(g)) - distance, self.ecm.insertion_offset_m)
        T = np.eye(4)
        T[:3, 3] = self.keyhole + reach * unit(g)
        q = self.solve(T).q
        q[3] = 0.0
        return q


@dataclass
class EpisodeRecord:
    """What the loop recorded for one episode (arrays over ticks, scene frame)."""

    t_s: np.ndarray
    psm1: np.ndarray
    psm2: np.ndarray
    ecm_tip: np.ndarray
    cam_pos: np.ndarray
    cam_R: np.ndarray
    desired: np.ndarray  # nan where blind
    q: np.ndarray
    blind: np.ndarray
    ik_clamped: np.ndarray
    wall_s: float
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(len(self.t_s))


def observation(motion: ToolMotion, i: int, ecm_tip: np.ndarray, R_tip: np.ndarray, q: np.ndarray,
                setpoint: np.ndarray | None = None) -> dict[str, Any]:
    """The controller's view of tick ``i``.

    Keys: ``psm1_tip_m``, ``psm2_tip_m`` (scene frame, m), ``ecm_tip_m`` (simulated,
    measured), ``ecm_setpoint_m`` (the tip of the last commanded joints; the measured tip
    when not given), ``ecm_R`` (measured tip rotation), ``ecm_q`` (measured joints), ``t_s``,
    ``dt_s``, ``tick``, ``frame`` (always ``scene`` for the positions above), every other
    stream of the recording by its name in the *source* frame (e.g. ``psm1_quat_xyzw``,
    ``psm1_linvel_mps``, ``psm1_jaw_rad``; the source-frame tips as ``psm1_tip_m_source``),
    and label streams as ``label/<name>`` integer codes.
    """
    obs: dict[str, Any] = {k: v[i] for k, v in motion.extras.items()}
    for k, v in motion.labels.items():
        obs[f"label/{k}"] = int(v[i])
    obs.update({
        "psm1_tip_m": motion.psm1[i], "psm2_tip_m": motion.psm2[i], "ecm_tip_m": ecm_tip,
        "ecm_setpoint_m": ecm_tip if setpoint is None else setpoint, "ecm_R": R_tip,
        "ecm_q": q, "t_s": float(motion.t_s[i]), "dt_s": float(motion.t_s[1] - motion.t_s[0]) if motion.n > 1 else 0.01,
        "tick": i, "frame": "scene",
    })
    return obs


def run_episode(sim: CameraSim, policy: Policy, motion: ToolMotion, *,
                on_tick: Callable[[int], None] | None = None) -> EpisodeRecord:
    """Run ``policy`` in closed loop over ``motion``; ``on_tick(i)`` is called after each tick (video)."""
    n = motion.n
    cfg = sim.cfg
    rec = {k: np.zeros((n, 3)) for k in ("ecm_tip", "cam_pos", "desired")}
    cam_R = np.zeros((n, 3, 3))
    qs = np.zeros((n, 4))
    blind = np.zeros(n, bool)
    clamped = np.zeros(n, bool)

    sim.set_tools(motion.psm1[0], motion.psm2[0])
    sim.reset(sim.q_looking_at(motion.midpoint()[0], cfg.init_distance_m))
    policy.reset()
    setpoint = sim.tip_pose()[0]
    t0 = time.perf_counter()
    for i in range(n):
        sim.set_tools(motion.psm1[i], motion.psm2[i])
        b, R_cur = sim.tip_pose()
        out = policy.step(observation(motion, i, b, R_cur, sim.q_measured(), setpoint))
        p = None if out is None else np.asarray(out, float).reshape(-1)
        if p is None or p.shape != (3,) or not np.all(np.isfinite(p)):
            blind[i] = True
            rec["desired"][i] = np.nan
        else:
            # seed 000 eqs. 1-8: desired tip -> pose through the keyhole (Rodrigues on the measured pose)
            T = camera_mod.ecm_pose_towards(p, b, R_cur, sim.keyhole)
            res = sim.solve(T)
            clamped[i] = res.clamped
            sim.command(res.q)
            setpoint = sim.setpoint_tip(res.q)
            rec["desired"][i] = p
        sim.advance()
        rec["ecm_tip"][i], _ = sim.tip_pose()
        rec["cam_pos"][i], cam_R[i] = sim.camera_pose()
        qs[i] = sim.q_measured()
        if on_tick is not None:
            on_tick(i)
    wall = time.perf_counter() - t0
    return EpisodeRecord(t_s=motion.t_s, psm1=motion.psm1, psm2=motion.psm2, ecm_tip=rec["ecm_tip"],
                         cam_pos=rec["cam_pos"], cam_R=cam_R, desired=rec["desired"], q=qs, blind=blind,
                         ik_clamped=clamped, wall_s=wall, info=dict(motion.info))


def figures(rec: EpisodeRecord, cfg: SceneConfig) -> dict[str, Any]:
    """The episode's figures (:mod:`surgkit.sim.metrics`) plus timing."""
    from surgkit.sim.metrics import episode_figures

    f = episode_figures(rec.psm1, rec.psm2, rec.ecm_tip, rec.cam_pos, rec.cam_R, rec.blind, cfg.dt_s, cfg.camera,
                        rec.ik_clamped)
    f["sim_s"] = float(rec.n * cfg.dt_s)
    f["wall_s"] = float(rec.wall_s)
    f["ticks_per_s"] = float(rec.n / rec.wall_s) if rec.wall_s > 0 else float("nan")
    f["realtime_factor"] = float(f["sim_s"] / rec.wall_s) if rec.wall_s > 0 else float("nan")
    return f
