"""The Kinova JACO arm and three-finger hand of dm-control, with joint actuators added in code.

dm-control ships ``jaco_arm.xml`` (6 hinge joints, no actuators: nq = 6, nu = 0) and
``jaco_hand.xml``. :func:`build_model` loads both with ``mujoco.MjSpec``, attaches the hand at the
arm's ``wristsite``, deletes the three finger joints (seed 002 §2.2.2: "the finger actuators of the
gripper are fixed"), puts the arm's base on a table whose top is z = 0 (arm and hand collide with
the table, not with themselves), and adds one position servo per arm joint:

    tau_i = kp_i (q_cmd_i - q_i) - kv_i qdot_i + g_i(q),   |kp (q_cmd - q) - kv qdot| <= force_i

with kv_i from a damping ratio of 1 on the joint's own inertia, and gravity compensation g(q)
routed through the actuators (MuJoCo's body ``gravcomp`` with joint ``actgravcomp``), so it counts
against the force limit. The shipped joints keep their armature and dry friction (2 N m on the
large joints, 1 N m on the small ones); the servo gains are chosen so that friction leaves less
than about 1 mrad of dead band (friction / kp). Nothing is welded to a mocap body: the hand
moves only because the servos turn the joints.

:func:`ik_step` is the resolved-rate step: a damped least-squares solve of the 6-D task
(gripper position delta plus the orientation error to the fixed "pointing down" frame) on the
MuJoCo site Jacobian.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

ARM_JOINTS = tuple(f"joint_{i}" for i in range(1, 7))
GRIP_SITE = "hand/gripsite"  # between the fingers, on the hand's axis; its +z is the approach direction
# The gripper pointing down with a fixed yaw: the grip site's z axis along -z of the world, its x
# axis along +x of the world (seed 002 §2.2.2: "the gripper orientation is fixed toward the floor").
R_DOWN = np.diag([1.0, -1.0, -1.0])
# A comfortable elbow-up posture, pointing down over the middle of the workspace; resets solve IK
# from here so that every episode starts on the same branch of the arm's inverse kinematics.
Q_HOME = np.array([3.350, 3.779, 1.207, 3.312, 5.622, 1.949])


@dataclass(frozen=True)
class ArmConfig:
    """The arm's physics and servos.

    :param timestep_s: MuJoCo timestep.
    :param kp_large: servo stiffness of joints 1-3 (N m / rad).
    :param kp_small: servo stiffness of joints 4-6 (N m / rad).
    :param force_large: torque limit of joints 1-3 (N m).
    :param force_small: torque limit of joints 4-6 (N m).
    :param dampratio: servo damping ratio (1: critically damped on the joint's inertia).
    """

    timestep_s: float = 0.002
    kp_large: float = 2000.0
    kp_small: float = 500.0
    force_large: float = 40.0
    force_small: float = 15.0
    dampratio: float = 1.0


def _kinova_dir() -> str:
    import dm_control

    return os.path.join(os.path.dirname(dm_control.__file__), "third_party", "kinova")


def build_spec(cfg: ArmConfig = ArmConfig()):
    """The arm + hand + table as an ``MjSpec`` (actuators added), not yet compiled."""
    import mujoco

    d = _kinova_dir()
    arm = mujoco.MjSpec.from_file(os.path.join(d, "jaco_arm.xml"))
    hand = mujoco.MjSpec.from_file(os.path.join(d, "jaco_hand.xml"))
    for j in list(hand.joints):  # fingers fixed: welded at their rest pose
        hand.delete(j)
    arm.site("wristsite").attach_body(hand.body("hand"), "hand/", "")
    arm.option.timestep = cfg.timestep_s
    arm.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.6, 0.6, 0.02],
                           pos=[0.25, 0.0, -0.02], rgba=[0.55, 0.45, 0.35, 1.0], contype=0, conaffinity=2)
    arm.worldbody.add_light(pos=[0.3, 0.0, 1.5], dir=[0.0, 0.0, -1.0])
    for body in arm.bodies:
        if body.name != "world":
            body.gravcomp = 1.0
    for geom in arm.geoms:  # the arm and hand touch the table only: no self-collision checks
        if geom.name != "table":
            geom.contype, geom.conaffinity = 2, 0
    for body in ("b_base", "b_1"):  # bolted to the table, or too high above it to touch it
        arm.add_exclude(bodyname1="world", bodyname2=body)
    for i, name in enumerate(ARM_JOINTS):
        large = i < 3
        arm.joint(name).actgravcomp = True
        act = arm.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=cfg.kp_large if large else cfg.kp_small, dampratio=cfg.dampratio)
        f = cfg.force_large if large else cfg.force_small
        act.forcelimited = True
        act.forcerange = [-f, f]
        act.ctrllimited = False
    return arm


def build_model(cfg: ArmConfig = ArmConfig()):
    """The compiled ``MjModel`` (nq = nu = 6, no mocap bodies)."""
    return build_spec(cfg).compile()


def rot_error(R: np.ndarray, R_target: np.ndarray) -> np.ndarray:
    """Axis-angle vector w with exp([w]x) R = R_target (world frame)."""
    import mujoco

    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, (R_target @ R.T).ravel())
    w = np.empty(3)
    mujoco.mju_quat2Vel(w, quat, 1.0)
    return w


def ik_step(model, data, site_id: int, dx: np.ndarray, *, damping: float = 1e-2,
            rot_gain: float = 1.0) -> np.ndarray:
    """Joint increment dq that moves the site by ``dx`` (m) and turns it toward :data:`R_DOWN`.

    Resolved-rate control: dq = J^T (J J^T + lambda^2 I)^-1 [dx; k_r e_R], with J the site's 6 x nv
    Jacobian (``mj_jacSite``) at the current state and e_R the orientation error. The damping
    lambda keeps dq bounded near singular postures. ``data`` must hold current kinematics.
    """
    import mujoco

    jp = np.zeros((3, model.nv))
    jr = np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jp, jr, site_id)
    J = np.vstack([jp, jr])
    e = np.concatenate([dx, rot_gain * rot_error(data.site_xmat[site_id].reshape(3, 3), R_DOWN)])
    return J.T @ np.linalg.solve(J @ J.T + damping ** 2 * np.eye(6), e)


def solve_ik(model, data, site_id: int, target: np.ndarray, q0: np.ndarray = Q_HOME, *,
             iters: int = 100, tol: float = 1e-5) -> tuple[np.ndarray, float]:
    """Joint angles putting the site at ``target`` pointing down (kinematics only, no dynamics).

    Iterates :func:`ik_step` from ``q0``; returns ``(q, position error in m)``. ``data`` is
    overwritten.
    """
    import mujoco

    data.qpos[:] = q0
    err = np.inf
    for _ in range(iters):
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        dx = target - data.site_xpos[site_id]
        err = float(np.linalg.norm(dx))
        if err < tol and np.linalg.norm(rot_error(data.site_xmat[site_id].reshape(3, 3), R_DOWN)) < 1e-4:
            break
        data.qpos[:] = clip_to_limits(model, data.qpos + ik_step(model, data, site_id, dx))
    mujoco.mj_kinematics(model, data)
    return data.qpos.copy(), float(np.linalg.norm(target - data.site_xpos[site_id]))


def clip_to_limits(model, q: np.ndarray) -> np.ndarray:
    """``q`` clipped into the limited joints' ranges."""
    lo = np.where(model.jnt_limited.astype(bool), model.jnt_range[:, 0], -np.inf)
    hi = np.where(model.jnt_limited.astype(bool), model.jnt_range[:, 1], np.inf)
    return np.clip(q, lo, hi)
