"""Moving the SCARA through its actuators and picking with the suction cup.

Nothing here sets a joint: :class:`Arm` writes set-points to the three position servos
(``theta1``, ``theta2``, ``d``) along minimum-jerk paths and steps the physics until the measured
joints arrive, and the cup holds an object by the scene's suction weld, which switches on only
while the cup touches it (:meth:`ConveyorScene.suction`).

Inverse kinematics is the closed form of eqs. 6-9 (:meth:`Scara.ik_all`): of the elbow solutions
inside the joint limits, the one nearest the current joints is taken.  A held object hangs off the
quill, which turns with ``theta1 + theta2`` (the SCARA has no wrist), so the tool point that puts the
object's centre on a target is found by turning the grasp offset with the quill (a fixed point of
``tool = target - Rz(theta1 + theta2) offset``; it converges in a few rounds).
"""
from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from surgkit.core.errors import SurgkitError

PRESS_M = 0.003  # how far below the contact height the cup is driven, to seal
APPROACH_M = 0.03  # the cup stops this far above the object before it descends
RELEASE_GAP_M = 0.004  # a placed object is let go this far above its surface


def _rz(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s], [s, c]])


class Arm:
    """The SCARA driven through its servos in a :class:`ConveyorScene`.

    :param scene: the scene.
    :param on_step: called after every physics step (video frames), or None.
    :param speed: joint speeds of a move (rad/s for theta1/theta2, m/s for d).
    """

    def __init__(self, scene, on_step: Callable[[], None] | None = None, speed: tuple = (2.5, 2.5, 0.8)):
        self.scene = scene
        self.arm = scene.arm
        self.on_step = on_step
        self.speed = np.asarray(speed, float)

    # -- stepping
    def step(self, n: int = 1) -> None:
        if self.on_step is None:
            self.scene.step(n)
            return
        for _ in range(int(n)):
            self.scene.step(1)
            self.on_step()

    def wait(self, seconds: float) -> None:
        self.step(int(round(seconds / self.scene.model.opt.timestep)))

    # -- moves
    def move(self, q_target: Any, settle_s: float = 1.0, tol: float = 5e-4, min_s: float = 0.15) -> dict:
        """Drive the servos to ``q_target`` (minimum-jerk set-points), then hold until there.

        :returns: ``reached``, ``time_s`` (simulated), ``error`` (max joint error, rad or m).
        """
        sc = self.scene
        q1 = np.asarray(q_target, float)
        if not self.arm.within_limits(q1):
            raise SurgkitError(f"joint target {np.round(q1, 4).tolist()} is outside the arm's limits", field="q")
        q0 = sc.data.ctrl[sc.arm_act].copy()
        dur = max(min_s, float(np.max(np.abs(q1 - q0) / self.speed)))
        t0, dt = sc.time_s, sc.model.opt.timestep
        n = max(1, int(round(dur / dt)))
        for i in range(1, n + 1):
            s = i / n
            sc.data.ctrl[sc.arm_act] = q0 + (q1 - q0) * (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5)
            self.step()
        for _ in range(int(round(settle_s / dt))):
            if (np.max(np.abs(sc.joints() - q1)) < tol
                    and np.max(np.abs(sc.data.qvel[sc.arm_qvel])) < 0.02):
                break
            self.step()
        err = float(np.max(np.abs(sc.joints() - q1)))
        return {"reached": err < 10 * tol, "time_s": sc.time_s - t0, "error": err}

    def nearest(self, solutions: list[np.ndarray]) -> np.ndarray:
        """The IK solution closest to the current set-points (theta moves weigh 0.3 m per rad)."""
        if not solutions:
            raise SurgkitError("no inverse-kinematics solution within the joint limits", field="target")
        now = self.scene.data.ctrl[self.scene.arm_act]
        w = np.array([0.3, 0.3, 1.0])
        return min(solutions, key=lambda q: float(np.sum(w * np.abs(q - now))))

    def tool_q(self, xyz: Any) -> np.ndarray:
        """Joints putting the cup's tip at ``xyz`` (both elbows tried, limits kept)."""
        return self.nearest(self.arm.ik_all(xyz))

    def camera_q(self, xy: Any) -> np.ndarray:
        """Joints putting the camera's optical centre over ``xy`` (quill retracted); an ``xy`` beyond
        the camera's reach (a - c .. a + c) is pulled in along its ray."""
        xy = np.asarray(xy, float)
        r = float(np.hypot(*xy))
        lo, hi = abs(self.arm.a - self.arm.c) + 1e-3, self.arm.a + self.arm.c - 1e-3
        if r > hi or r < lo:
            xy = xy * (min(max(r, lo), hi) / max(r, 1e-9))
        sols = []
        for elbow in (1, -1):
            try:
                sols.append(self.arm.ik_camera(xy, elbow=elbow, d=0.0))
            except SurgkitError:
                pass
        return self.nearest(sols)

    def retract(self) -> dict:
        """Lift the quill fully (d = 0) where the arm is."""
        q = self.scene.data.ctrl[self.scene.arm_act].copy()
        q[2] = 0.0
        return self.move(q, settle_s=0.3)

    # -- pick and place
    def pick(self, xy: Any, contact_z: float) -> dict:
        """Cup over ``xy``, down to ``contact_z`` less :data:`PRESS_M`, suction on, lift.

        :returns: ``held`` (pool index or None), ``tip_xy`` and ``tip_z`` (the tool at the grasp,
            from the joints by FK), ``yaw`` (theta1 + theta2 at the grasp), ``reached``.
        """
        sc, xy = self.scene, np.asarray(xy, float)
        q_above = self.tool_q([xy[0], xy[1], min(contact_z + APPROACH_M, self.arm.b - self.arm.h)])
        q_above[2] = 0.0  # travel with the quill up; descend only over the target
        r1 = self.move(q_above)
        held, reached = None, r1["reached"]
        for extra in (0.0, 0.006):  # a second, deeper press when the first seals on nothing
            q_down = self.tool_q([xy[0], xy[1], contact_z - PRESS_M - extra])
            reached &= self.move(q_down, settle_s=0.3, tol=1e-3)["reached"]
            self.wait(0.05)
            held = sc.suction(True)
            if held is not None:
                break
        q_g = sc.joints()
        tip = self.arm.fk(q_g)
        self.retract()
        return {"held": held, "tip_xy": tip[:2], "tip_z": float(tip[2]), "yaw": float(q_g[0] + q_g[1]),
                "reached": bool(reached)}

    def place(self, grasp: dict, centre_xy: Any, hang_m: float, target_xy: Any, surface_z: float) -> dict:
        """Carry the held object so that its centre comes over ``target_xy``, lower it to stand on
        ``surface_z``, release and lift.

        :param grasp: what :meth:`pick` returned.
        :param centre_xy: the object's centre at the grasp (estimated).
        :param hang_m: how far the object's bottom hung below the tool tip at the grasp.
        """
        offset = _rz(-grasp["yaw"]) @ (np.asarray(centre_xy, float) - grasp["tip_xy"])  # in the quill's frame
        z = surface_z + hang_m + RELEASE_GAP_M
        target_xy = np.asarray(target_xy, float)
        tool = target_xy.copy()
        q = None
        for _ in range(6):  # the quill's yaw depends on the tool point: iterate to the fixed point
            q = self.tool_q([tool[0], tool[1], z])
            new = target_xy - _rz(q[0] + q[1]) @ offset
            if np.linalg.norm(new - tool) < 1e-6:
                break
            tool = new
        q = self.tool_q([tool[0], tool[1], z])
        q_over = q.copy()
        q_over[2] = 0.0
        r1 = self.move(q_over)
        r2 = self.move(q, settle_s=0.4, tol=5e-4)
        self.wait(0.05)
        self.scene.suction(False)
        self.wait(0.1)
        self.retract()
        return {"reached": bool(r1["reached"] and r2["reached"]), "tool_xy": tool, "release_z": z}
