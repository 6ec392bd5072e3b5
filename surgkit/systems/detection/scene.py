"""The conveyor scene at run time: physics, the arm's servos, suction, objects and appearance.

:class:`ConveyorScene` holds one compiled model (:mod:`surgkit.systems.detection.mjcf`) and
offers what the data generator and the later closed-loop tasks need:

* :meth:`ConveyorScene.move_to`: drive the arm's position servos to a joint target along a
  minimum-jerk path and step the physics until it arrives (nothing is teleported);
* :meth:`ConveyorScene.suction`: switch the cup on (it seals onto the object it touches: a
  weld constraint at the current relative pose, so the object then hangs from the quill
  under gravity and contact) or off; :meth:`ConveyorScene.grasped` says what it holds;
* :meth:`ConveyorScene.object_poses`: every object's pose in the base frame;
* :meth:`ConveyorScene.scatter`: random clutter on the belt under a camera position,
  dropped and settled in the physics; :meth:`ConveyorScene.restyle`: per-image colours,
  textures, sizes and lighting.

Only data generation sets joints directly (:meth:`ConveyorScene.set_arm`, for a viewpoint);
picking goes through the actuators.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.sim.mjcf import mat_to_quat, setup_gl
from surgkit.systems.detection import objects as obj
from surgkit.systems.detection.mjcf import OBJECT_MATERIALS, ConveyorConfig, build_xml
from surgkit.systems.detection.scara import Scara

ARM_JOINTS = ("theta1", "theta2", "d")


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


@dataclass
class SceneObject:
    """One body of the object pool.

    :param index: its place in the pool (body ``obj<index>``).
    :param kind: class or distractor name.
    :param class_id: index into :data:`objects.CLASSES`, or -1 for a distractor.
    """

    index: int
    kind: str
    class_id: int
    body: int
    qpos: int
    qvel: int
    geoms: np.ndarray
    eq: int
    scale: float = 1.0
    active: bool = False


class ConveyorScene:
    """The compiled scene plus its state (see the module docstring).

    :param cfg: layout, camera and physics settings.
    :param arm: the SCARA's constants (eqs. 6-9).
    :param extra_world: more static worldbody MJCF (the closed loop's bins, stack base and tray).
    """

    def __init__(self, cfg: ConveyorConfig | None = None, arm: Scara | None = None, extra_world: str = ""):
        setup_gl()
        import mujoco

        self._mj = mujoco
        self.cfg, self.arm = cfg or ConveyorConfig(), arm or Scara()
        self.xml = build_xml(self.cfg, self.arm, extra_world)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        name = lambda t, n: mujoco.mj_name2id(m, t, n)  # noqa: E731
        jids = [name(mujoco.mjtObj.mjOBJ_JOINT, j) for j in ARM_JOINTS]
        self.arm_qpos = np.array([m.jnt_qposadr[j] for j in jids])
        self.arm_qvel = np.array([m.jnt_dofadr[j] for j in jids])
        self.arm_act = np.array([name(mujoco.mjtObj.mjOBJ_ACTUATOR, j) for j in ARM_JOINTS])
        self.belt_act = name(mujoco.mjtObj.mjOBJ_ACTUATOR, "belt")
        self.belt_qpos = m.jnt_qposadr[name(mujoco.mjtObj.mjOBJ_JOINT, "belt_slide")]
        self.quill_body = name(mujoco.mjtObj.mjOBJ_BODY, "scara_quill")
        self.cup_geom = name(mujoco.mjtObj.mjOBJ_GEOM, "suction_cup")
        self.tool_site = name(mujoco.mjtObj.mjOBJ_SITE, "tool_tip")
        self.camera_site = name(mujoco.mjtObj.mjOBJ_SITE, "camera_centre")
        self.camera_id = name(mujoco.mjtObj.mjOBJ_CAMERA, "scara_camera")
        self.board_mocap = int(m.body_mocapid[name(mujoco.mjtObj.mjOBJ_BODY, "chessboard")])
        self.objects: list[SceneObject] = []
        for k, kind in enumerate(self.cfg.pool()):
            b = name(mujoco.mjtObj.mjOBJ_BODY, f"obj{k}")
            j = m.body_jntadr[b]
            geoms = np.flatnonzero(m.geom_bodyid == b)
            self.objects.append(SceneObject(k, kind, obj.CLASSES.index(kind) if kind in obj.CLASSES else -1, b,
                                            int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j]), geoms,
                                            name(mujoco.mjtObj.mjOBJ_EQUALITY, f"suck{k}")))
        # geom -> pool index (-1 for anything that is not an object), for segmentation renders
        self.geom_object = np.full(m.ngeom, -1, dtype=np.int64)
        for o in self.objects:
            self.geom_object[o.geoms] = o.index
        self._base = {"size": m.geom_size.copy(), "pos": m.geom_pos.copy(), "rbound": m.geom_rbound.copy(),
                      "aabb": m.geom_aabb.copy(), "mass": m.body_mass.copy(), "ipos": m.body_ipos.copy(), "inertia": m.body_inertia.copy(),
                      "light_dir": m.light_dir.copy(), "light_pos": m.light_pos.copy()}
        self.materials = np.array([name(mujoco.mjtObj.mjOBJ_MATERIAL, n) for n in OBJECT_MATERIALS])
        self.reset()

    # -- state
    def reset(self, q: np.ndarray | None = None) -> None:
        """Zero the state, park every object, arm at ``q`` (default: camera over the belt centre)."""
        self._mj.mj_resetData(self.model, self.data)
        for o in self.objects:
            self.park(o.index)
        self.set_arm(q if q is not None else self.arm.ik_camera((self.cfg.belt_x_m, 0.0), elbow=1))
        self.forward()

    def forward(self) -> None:
        self._mj.mj_forward(self.model, self.data)

    def park(self, k: int) -> None:
        """Move object ``k`` to its parking place off the belt (out of every view)."""
        o = self.objects[k]
        x, y = self.cfg.park_xy(k)
        self.data.qpos[o.qpos:o.qpos + 7] = (x, y, 0.002, 1, 0, 0, 0)
        self.data.qvel[o.qvel:o.qvel + 6] = 0
        self.data.eq_active[o.eq] = 0
        self._collide(o, False)
        o.active = False

    def _collide(self, o: SceneObject, on: bool) -> None:
        # a parked object floats without contacts (gravity compensated), so it costs the solver nothing
        self.model.geom_contype[o.geoms] = int(on)
        self.model.geom_conaffinity[o.geoms] = int(on)
        self.model.body_contype[o.body] = int(on)  # the broad phase filters bodies by these first
        self.model.body_conaffinity[o.body] = int(on)
        self.model.body_gravcomp[o.body] = 0.0 if on else 1.0

    def set_arm(self, q) -> None:
        """Put the arm at joints ``q`` at rest and hold it there (viewpoints for data, not picking)."""
        q = np.asarray(q, float)
        if not self.arm.within_limits(q):
            raise SurgkitError(f"joints {np.round(q, 4).tolist()} are outside the arm's limits", field="q")
        self.data.qpos[self.arm_qpos] = q
        self.data.qvel[self.arm_qvel] = 0
        self.data.ctrl[self.arm_act] = q

    def joints(self) -> np.ndarray:
        """The arm's measured joints (theta1, theta2, d)."""
        return self.data.qpos[self.arm_qpos].copy()

    def step(self, n: int = 1) -> None:
        self._mj.mj_step(self.model, self.data, nstep=int(n))

    @property
    def time_s(self) -> float:
        return float(self.data.time)

    # -- the arm through its actuators
    def move_to(self, q_target, duration_s: float | None = None, settle_s: float = 2.0, tol: float = 1e-3) -> dict:
        """Drive the position servos to ``q_target`` and step the physics until the arm is there.

        The set-point follows a minimum-jerk path from the current joints over ``duration_s``
        (default: from the largest joint move at 2 rad/s and 0.5 m/s, at least 0.2 s), then holds
        until every joint is within ``tol`` (rad or m) and nearly still, or ``settle_s`` passes.

        :returns: ``{"reached": bool, "time_s": simulated seconds, "error": max joint error}``.
        """
        q1 = np.asarray(q_target, float)
        if not self.arm.within_limits(q1):
            raise SurgkitError(f"joint target {np.round(q1, 4).tolist()} is outside the arm's limits", field="q")
        q0 = self.data.ctrl[self.arm_act].copy()
        if duration_s is None:
            dq = np.abs(q1 - q0)
            duration_s = max(0.2, float(max(dq[0] / 2.0, dq[1] / 2.0, dq[2] / 0.5)))
        t0, dt = self.time_s, self.model.opt.timestep
        n = max(1, int(round(duration_s / dt)))
        for i in range(1, n + 1):
            s = i / n
            self.data.ctrl[self.arm_act] = q0 + (q1 - q0) * (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5)
            self.step()
        err = np.inf
        for _ in range(int(round(settle_s / dt))):
            err = float(np.max(np.abs(self.joints() - q1)))
            if err < tol and float(np.max(np.abs(self.data.qvel[self.arm_qvel]))) < 0.02:
                break
            self.step()
        err = float(np.max(np.abs(self.joints() - q1)))
        return {"reached": err < tol, "time_s": self.time_s - t0, "error": err}

    def tool_position(self) -> np.ndarray:
        """The suction cup's tip in the base frame, as MuJoCo measures it."""
        return self.data.site_xpos[self.tool_site].copy()

    # -- suction
    def touching(self) -> list[int]:
        """Pool indices of the objects the cup touches now."""
        out = set()
        for c in self.data.contact[: self.data.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            if self.cup_geom in (g1, g2):
                other = g2 if g1 == self.cup_geom else g1
                k = int(self.geom_object[other])
                if k >= 0:
                    out.add(k)
        return sorted(out)

    def suction(self, on: bool) -> int | None:
        """Switch the cup on or off; on, it seals onto the object it touches (if any).

        :returns: the pool index of the object held, or None (nothing touched, or switched off).
        """
        for o in self.objects:
            self.data.eq_active[o.eq] = 0
        if not on:
            return None
        touched = self.touching()
        if not touched:
            return None
        # the object whose centre is closest to the cup's axis, if it touches more than one
        tip = self.tool_position()
        k = min(touched, key=lambda j: float(np.linalg.norm(self.data.xpos[self.objects[j].body][:2] - tip[:2])))
        o = self.objects[k]
        p1, p2 = self.data.xpos[self.quill_body], self.data.xpos[o.body]
        R1 = self.data.xmat[self.quill_body].reshape(3, 3)
        q1, q2 = self.data.xquat[self.quill_body], self.data.xquat[o.body]
        # weld data: anchor (3), body2's pose in body1's frame (3 + 4), torque scale
        self.model.eq_data[o.eq, 0:3] = 0.0
        self.model.eq_data[o.eq, 3:6] = R1.T @ (p2 - p1)
        self.model.eq_data[o.eq, 6:10] = _quat_mul(_quat_conj(q1), q2)
        self.data.eq_active[o.eq] = 1
        return k

    def grasped(self) -> int | None:
        """The pool index of the object the cup holds, or None."""
        for o in self.objects:
            if self.data.eq_active[o.eq]:
                return o.index
        return None

    # -- objects
    def object_poses(self, active_only: bool = True) -> list[dict]:
        """Each object's kind, class id and pose in the base frame (``pos_m``, ``quat_wxyz``)."""
        return [{"index": o.index, "kind": o.kind, "class_id": o.class_id, "scale": o.scale,
                 "pos_m": self.data.xpos[o.body].copy(), "quat_wxyz": self.data.xquat[o.body].copy(),
                 "top_m": float(self.data.xpos[o.body][2] + obj.height(o.kind) * o.scale)}
                for o in self.objects if o.active or not active_only]

    def place(self, k: int, xyz, yaw: float, tilt: tuple[float, float] = (0.0, 0.0)) -> None:
        """Put object ``k`` at ``xyz`` (its footprint centre), turned by ``yaw`` about z, at rest."""
        o = self.objects[k]
        cz, sz = np.cos(yaw), np.sin(yaw)
        rx, ry = tilt
        Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        Rx = np.array([[1, 0, 0], [0, np.cos(rx), -np.sin(rx)], [0, np.sin(rx), np.cos(rx)]])
        Ry = np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
        self.data.qpos[o.qpos:o.qpos + 3] = xyz
        self.data.qpos[o.qpos + 3:o.qpos + 7] = mat_to_quat(Rz @ Rx @ Ry)
        self.data.qvel[o.qvel:o.qvel + 6] = 0
        self._collide(o, True)
        o.active = True

    def set_scale(self, k: int, s: float) -> None:
        """Scale object ``k``'s geometry by ``s`` (sizes, offsets, bounds, mass ~ s^3, inertia ~ s^5).

        Call :meth:`update_constants` after the last change (``restyle`` does).
        """
        o, b, m = self.objects[k], self._base, self.model
        g = o.geoms
        m.geom_size[g] = b["size"][g] * s
        m.geom_pos[g] = b["pos"][g] * s
        m.geom_rbound[g] = b["rbound"][g] * s
        m.geom_aabb[g] = b["aabb"][g] * s
        m.body_ipos[o.body] = b["ipos"][o.body] * s
        m.body_mass[o.body] = b["mass"][o.body] * s ** 3
        m.body_inertia[o.body] = b["inertia"][o.body] * s ** 5
        o.scale = float(s)

    def scatter(self, rng: np.random.Generator, centre_xy, kinds: list[int], spread_m: float,
                settle_s: float = 0.4) -> None:
        """Drop the objects ``kinds`` (pool indices) at random poses around ``centre_xy`` on the belt.

        An object whose footprint overlaps one placed before it starts just above that one's top,
        so objects land on and against one another (clutter, partial occlusion) without starting
        interpenetrated; the physics then settles them.
        """
        cfg = self.cfg
        placed: list[tuple[np.ndarray, float, float]] = []  # (xy, footprint radius, top z)
        for k in kinds:
            o = self.objects[k]
            r = obj.footprint_radius(o.kind) * o.scale
            half_w = cfg.belt_width_m / 2 - r - 0.005  # never spawned inside a rail
            xy = np.array([np.clip(centre_xy[0] + rng.uniform(-spread_m, spread_m),
                                   cfg.belt_x_m - half_w, cfg.belt_x_m + half_w),
                           centre_xy[1] + rng.uniform(-spread_m, spread_m)])
            z = cfg.belt_top_m + 0.002
            for pxy, pr, ptop in placed:
                if np.linalg.norm(xy - pxy) < r + pr:
                    z = max(z, ptop + 0.004)
            tilt = tuple(rng.normal(0, 0.12, 2)) if rng.random() < 0.3 else (0.0, 0.0)
            z += r * float(np.sin(min(0.5, np.hypot(*tilt))))  # a tilted footprint starts clear of the belt
            self.place(k, (xy[0], xy[1], z), rng.uniform(-np.pi, np.pi), tilt)
            placed.append((xy, r, z + obj.height(o.kind) * o.scale + 0.01))
        self.forward()
        self.settle(settle_s)

    def settle_until_still(self, max_s: float = 1.2, speed_tol: float = 0.05, chunk_s: float = 0.05) -> float:
        """Step until every active object moves slower than ``speed_tol`` (m/s and rad/s) or ``max_s`` passes.

        :returns: the simulated seconds it took.
        """
        t0, n = self.time_s, int(round(chunk_s / self.model.opt.timestep))
        dofs = np.concatenate([np.arange(o.qvel, o.qvel + 6) for o in self.objects if o.active] or [np.zeros(0, int)])
        while self.time_s - t0 < max_s:
            if not dofs.size or float(np.max(np.abs(self.data.qvel[dofs]))) < speed_tol:
                break
            self.step(n)
        return self.time_s - t0

    def settle(self, seconds: float) -> None:
        """Step the physics with the arm holding still (objects drop and come to rest)."""
        self.step(int(round(seconds / self.model.opt.timestep)))

    def off_belt(self) -> list[int]:
        """Active objects that fell off the belt or its rails."""
        cfg, out = self.cfg, []
        for o in self.objects:
            p = self.data.xpos[o.body]
            if o.active and (abs(p[0] - cfg.belt_x_m) > cfg.belt_width_m / 2 + 0.02 or p[2] < cfg.belt_top_m - 0.02):
                out.append(o.index)
        return out

    # -- appearance
    def restyle(self, rng: np.random.Generator) -> None:
        """Draw colours, textures and sizes of every object, and the lighting, for the next image."""
        m, b = self.model, self._base
        for o in self.objects:
            self.set_scale(o.index, float(rng.uniform(0.88, 1.15)))
            for j, g in enumerate(o.geoms):
                role = obj.SHAPES[o.kind][j].role
                m.geom_rgba[g] = obj.draw_colour(rng, o.kind, role)
                m.geom_matid[g] = self.materials[rng.integers(len(self.materials))]
        # lighting: key light direction and strength, a fill light, the headlight
        d = np.array([rng.normal(0, 0.35), rng.normal(0, 0.35), -1.0])
        m.light_dir[0] = d / np.linalg.norm(d)
        m.light_diffuse[0] = rng.uniform(0.3, 0.8) * np.clip(1 + rng.normal(0, 0.06, 3), 0.8, 1.2)
        m.light_pos[1] = b["light_pos"][1] + rng.uniform(-0.4, 0.4, 3)
        m.light_diffuse[1] = rng.uniform(0.0, 0.4)
        m.vis.headlight.ambient[:] = rng.uniform(0.15, 0.4)
        m.vis.headlight.diffuse[:] = rng.uniform(0.2, 0.5)
        self.update_constants()

    def update_constants(self) -> None:
        """Recompute the model's derived constants after masses or sizes change (the state is kept).

        The constraint solver scales each contact by the bodies' inverse weights computed at
        compile time; left stale after rescaling, they make stacked objects spin up until the
        simulation diverges.
        """
        state = (self.data.qpos.copy(), self.data.qvel.copy(), self.data.ctrl.copy(), self.data.eq_active.copy(),
                 self.data.time)
        self._mj.mj_setConst(self.model, self.data)
        self.data.qpos[:], self.data.qvel[:], self.data.ctrl[:], self.data.eq_active[:], self.data.time = state
        self.forward()

    # -- the belt
    def run_belt(self, speed_m_s: float) -> None:
        """Set the belt's speed along +y (m/s); objects ride on it by friction."""
        self.data.ctrl[self.belt_act] = float(speed_m_s)
