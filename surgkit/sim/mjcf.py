"""MJCF for the closed-loop camera scene, generated from :class:`SceneConfig`.

Bodies: the ECM chain built link by link from its modified-DH table (so MuJoCo's
kinematics are the same as :class:`EcmKinematics`, which a test checks), with the
endoscope camera at its tip; two mocap tool tips, each with a mocap shaft re-aimed at
its port every tick; a checkered task board; an external overview camera.
Contacts are disabled (nothing in the check needs them) and gravity is off because the
dVRK controller compensates the arm's weight.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from surgkit.core.geometry import look_rotation
from surgkit.sim.config import SceneConfig
from surgkit.sim.ecm import EcmKinematics, homogeneous, load_ecm, post_joint, pre_joint, rot_z, tip_to_camera

# OpenCV camera axes (+z forward, +y down) -> MuJoCo camera axes (-z forward, +y up)
CV_TO_MJ = np.diag([1.0, -1.0, -1.0])

TIP_GEOMS = ("psm1_tip", "psm2_tip")
ECM_JOINTS = ("ecm_yaw", "ecm_pitch", "ecm_insertion", "ecm_roll")


def setup_gl() -> str:
    """Pick a headless OpenGL backend before mujoco is imported: EGL, else OSMesa.

    An explicit ``MUJOCO_GL`` wins.  Without one, EGL is used when libEGL is installed,
    otherwise OSMesa when libOSMesa is (software rendering, slower but display-free).
    """
    if "MUJOCO_GL" not in os.environ:
        import ctypes.util

        egl = ctypes.util.find_library("EGL")
        osmesa = ctypes.util.find_library("OSMesa")
        os.environ["MUJOCO_GL"] = "egl" if egl or not osmesa else "osmesa"
    if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    return os.environ["MUJOCO_GL"]


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z), MuJoCo's order."""
    R = np.asarray(R, float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def _v(x) -> str:
    return " ".join(f"{float(a):.9g}" for a in np.ravel(x))


def _pose_attrs(T: np.ndarray) -> str:
    return f'pos="{_v(T[:3, 3])}" quat="{_v(mat_to_quat(T[:3, :3]))}"'


def ecm_base_pose(cfg: SceneConfig) -> np.ndarray:
    """Scene <- ECM RCM base frame: at the keyhole, rotated about +z by ``ecm_base_yaw_deg``."""
    return homogeneous(rot_z(np.deg2rad(cfg.ecm_base_yaw_deg)), cfg.keyhole())


def overview_xyaxes(cfg: SceneConfig) -> np.ndarray:
    """MuJoCo xyaxes (image right, image up) of the overview camera looking at its target."""
    pos, tgt = np.asarray(cfg.overview_pos_m), np.asarray(cfg.overview_target_m)
    fwd = tgt - pos
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    R_cv = look_rotation(fwd, right)
    return np.concatenate([R_cv[:, 0], -R_cv[:, 1]])


@dataclass
class Scene:
    """A compiled scene: the MuJoCo model plus the ids the loop needs."""

    cfg: SceneConfig
    ecm: EcmKinematics
    xml: str
    model: object  # mujoco.MjModel
    base_T: np.ndarray  # scene <- ECM base
    joint_qpos: np.ndarray  # qpos addresses of the ECM joints
    joint_dof: np.ndarray
    tip_site: int
    camera_id: int
    overview_id: int
    mocap_tip: tuple[int, int]
    mocap_shaft: tuple[int, int]
    tip_geoms: tuple[int, int]


def build_xml(cfg: SceneConfig, ecm: EcmKinematics) -> str:
    """The scene's MJCF text."""
    base_T = ecm_base_pose(cfg)
    w = 2.0 * np.pi * cfg.servo_bandwidth_hz
    kp = cfg.joint_armature * w * w
    kv = 2.0 * cfg.joint_armature * w  # critical damping of armature + servo
    bx, by, bz = cfg.board_size_m

    # ECM chain: each body's fixed pose = previous link's post-joint part @ this link's pre-joint part
    chain = []
    prev_post = base_T
    for i, (ln, jname) in enumerate(zip(ecm.links, ECM_JOINTS)):
        T = prev_post @ pre_joint(ln)
        jtype = "hinge" if ln.kind == "revolute" else "slide"
        chain.append((jname, T, jtype, ln.qmin, ln.qmax))
        prev_post = post_joint(ln)
    tip_local = prev_post  # tip frame in the roll body
    R_cam = tip_local[:3, :3] @ tip_to_camera(cfg.scope_deg) @ CV_TO_MJ
    cam_T = homogeneous(R_cam, tip_local[:3, 3])
    tip_z = tip_local[2, 3]

    inertial = '<inertial pos="0 0 0" mass="0.01" diaginertia="1e-6 1e-6 1e-6"/>'
    opened = []
    for jname, T, jtype, lo, hi in chain:
        opened.append(f'<body name="{jname}_link" {_pose_attrs(T)}>{inertial}'
                      f'<joint name="{jname}" type="{jtype}" axis="0 0 1" range="{lo:.9g} {hi:.9g}" '
                      f'armature="{cfg.joint_armature:.9g}" damping="0"/>')
    scope_geom = (f'<geom name="ecm_scope" type="capsule" size="{cfg.scope_radius_m:.9g}" '
                  f'fromto="0 0 {tip_z - cfg.scope_length_m:.9g} 0 0 {tip_z - cfg.scope_radius_m - 0.002:.9g}" '
                  f'rgba="0.15 0.15 0.18 1"/>')
    tip_site = f'<site name="ecm_tip" {_pose_attrs(tip_local)} size="0.002" rgba="1 1 0 1"/>'
    camera = f'<camera name="endoscope" {_pose_attrs(cam_T)} fovy="{cfg.camera.fovy_deg:.9g}"/>'
    ecm_xml = "".join(opened) + scope_geom + tip_site + camera + "</body>" * len(opened)

    tools = []
    for arm, rgba in (("psm1", "0.85 0.25 0.2 1"), ("psm2", "0.2 0.45 0.9 1")):
        r = cfg.tool_tip_radius_m
        tools.append(f'<body name="{arm}_tip" mocap="true"><geom name="{arm}_tip" type="sphere" '
                     f'size="{r:.9g}" rgba="{rgba}"/></body>')
        tools.append(f'<body name="{arm}_shaft" mocap="true"><geom name="{arm}_shaft" type="capsule" '
                     f'size="{cfg.tool_shaft_radius_m:.9g}" fromto="0 0 {1.2 * r:.9g} 0 0 {cfg.tool_shaft_length_m:.9g}" '
                     f'rgba="0.75 0.75 0.78 1"/></body>')
    ports = "".join(f'<site name="{arm}_port" pos="{_v(p)}" size="0.006" rgba="0.3 0.9 0.3 0.5"/>'
                    for arm, p in (("psm1", cfg.psm1_port_m), ("psm2", cfg.psm2_port_m)))
    actuators = "".join(f'<position name="{j}" joint="{j}" kp="{kp:.9g}" kv="{kv:.9g}" '
                        f'ctrlrange="{lo:.9g} {hi:.9g}" ctrllimited="true"/>' for j, _, _, lo, hi in chain)
    n_check = max(1, int(round(bx / cfg.board_checker_m)))
    return f"""<mujoco model="surgkit_camera_scene">
  <compiler angle="radian"/>
  <option timestep="{cfg.physics_timestep_s:.9g}" gravity="0 0 0" integrator="implicitfast">
    <flag contact="disable"/>
  </option>
  <visual>
    <quality shadowsize="0"/>
    <global offwidth="{max(640, cfg.camera.width_px)}" offheight="{max(480, cfg.camera.height_px)}"/>
    <map znear="0.005" zfar="5"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/>
  </visual>
  <statistic extent="1" center="0 0 0.05"/>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.32 0.38 0.46" rgb2="0.04 0.05 0.07" width="64" height="64"/>
    <texture name="board" type="2d" builtin="checker" rgb1="0.82 0.78 0.62" rgb2="0.62 0.55 0.42" width="512" height="512"/>
    <material name="board" texture="board" texrepeat="{n_check / 2:.9g} {n_check / 2 * by / bx:.9g}"/>
  </asset>
  <worldbody>
    <light name="top" directional="true" pos="0 0 1" dir="0 0 -1" diffuse="0.6 0.6 0.6"/>
    <geom name="board" type="box" size="{bx / 2:.9g} {by / 2:.9g} {bz / 2:.9g}" pos="0 0 {-bz / 2:.9g}" material="board"/>
    <site name="keyhole" pos="{_v(cfg.keyhole())}" size="0.006" rgba="0.9 0.9 0.2 0.5"/>
    {ports}
    <camera name="overview" pos="{_v(cfg.overview_pos_m)}" xyaxes="{_v(overview_xyaxes(cfg))}" fovy="{cfg.overview_fovy_deg:.9g}"/>
    {ecm_xml}
    {''.join(tools)}
  </worldbody>
  <actuator>{actuators}</actuator>
</mujoco>
"""


def build_scene(cfg: SceneConfig | None = None, ecm: EcmKinematics | None = None) -> Scene:
    """Compile the scene for ``cfg`` (MuJoCo is imported here, with a headless GL backend)."""
    setup_gl()
    import mujoco

    cfg = cfg or SceneConfig()
    ecm = ecm or load_ecm(cfg.ecm_json)
    xml = build_xml(cfg, ecm)
    model = mujoco.MjModel.from_xml_string(xml)
    jid = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in ECM_JOINTS]
    body = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
    geom = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    return Scene(
        cfg=cfg, ecm=ecm, xml=xml, model=model, base_T=ecm_base_pose(cfg),
        joint_qpos=np.array([model.jnt_qposadr[j] for j in jid]),
        joint_dof=np.array([model.jnt_dofadr[j] for j in jid]),
        tip_site=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "ecm_tip"),
        camera_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "endoscope"),
        overview_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "overview"),
        mocap_tip=tuple(int(model.body_mocapid[body(f"{a}_tip")]) for a in ("psm1", "psm2")),
        mocap_shaft=tuple(int(model.body_mocapid[body(f"{a}_shaft")]) for a in ("psm1", "psm2")),
        tip_geoms=tuple(geom(g) for g in TIP_GEOMS),
    )
