"""The MuJoCo drilling scene: eggshell dome on a stand, a ball burr on a Cartesian stage, a side camera.

Scene frame: metres, z up, origin at the apex of the intact dome (the window's centre).

* **Dome**: a sphere of ``egg_radius_m`` (its apex at the origin) sitting in a cup-shaped stand
  on a table.  Around the apex, a static 21 x 21 heightfield carries the shell's outer surface
  and a texture of the depth map (:class:`~surgkit.systems.drilling.shell.ShellModel`, one
  texel per cell): the shell's colour, darker the deeper the cut, and the membrane's colour
  where the shell is cut through.  Only the texture changes while cutting: a fine heightfield
  costs ~15 ms per 64 x 64 frame in software GL, the texture 0.4 ms.
* **Stage**: three slide joints (x, y, z) in a chain, each driven by a position servo of
  ``servo_hz`` bandwidth (critically damped); the burr's centre is the joints' values.
  Contacts and gravity are off: the shell's response is the removal model, not MuJoCo's.
* **Burr**: a 1 mm ball (Table I) on a vertical shank under a handpiece.
* **Cameras**: ``side``, looking at the apex from -y, tilted down by ``camera_elevation_deg``
  (seed 003 §IV-A puts the camera at the side, perpendicular to the rod; the tilt lets the
  top of the dome, where the groove is, into view), shifted per shell; ``overview`` for people.
"""
from __future__ import annotations

import math

import numpy as np

from surgkit.core.geometry import look_rotation
from surgkit.data.camera_model import CameraGeometry
from surgkit.sim.mjcf import CV_TO_MJ, mat_to_quat, setup_gl
from surgkit.systems.drilling.config import DrillConfig, Shell
from surgkit.systems.drilling.shell import ShellModel

MEMBRANE_RGB = (0.86, 0.62, 0.62)
HFIELD_N = 21


def _v(x) -> str:
    return " ".join(f"{float(a):.9g}" for a in np.ravel(x))


def _rot(deg: tuple[float, float, float]) -> np.ndarray:
    """Small rotation from x-y-z angles in degrees (R = Rz Ry Rx)."""
    ax, ay, az = (math.radians(d) for d in deg)
    Rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    Ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    Rz = np.array([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def side_camera_pose(cfg: DrillConfig, shell: Shell | None = None) -> np.ndarray:
    """(4, 4) scene <- side camera in OpenCV axes (+z forward, +y down), with the shell's shift."""
    el = math.radians(cfg.camera_elevation_deg)
    target = np.array([0.0, 0.0, cfg.camera_target_z_m])
    pos = target + cfg.camera_distance_m * np.array([0.0, -math.cos(el), math.sin(el)])
    R = look_rotation(target - pos, np.array([1.0, 0.0, 0.0]))
    if shell is not None:
        R = _rot(shell.camera_rot_deg) @ R
        pos = pos + np.asarray(shell.camera_shift_m)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, pos
    return T


def camera_geometry(cfg: DrillConfig, shell: Shell | None = None) -> CameraGeometry:
    """The side camera's exact K (MuJoCo fovy) and its pose in the scene frame."""
    return CameraGeometry.from_fovy(cfg.camera_fovy_deg, cfg.image_px, cfg.image_px,
                                    T_frame_camera=side_camera_pose(cfg, shell), frame="scene")


def dome_heights(cfg: DrillConfig) -> tuple[np.ndarray, float, float]:
    """The heightfield's normalised data (HFIELD_N^2,), its base height and elevation range (m)."""
    L = cfg.grid_half_m
    g = np.linspace(-L, L, HFIELD_N)
    z = cfg.outer_z(*np.meshgrid(g, g))
    z_min = float(z.min()) - 1e-5
    return ((z - z_min) / -z_min).ravel(), z_min, -z_min


def build_xml(cfg: DrillConfig, shell: Shell) -> str:
    """The scene's MJCF text for one shell."""
    R, L, rb = cfg.egg_radius_m, cfg.grid_half_m, cfg.burr_radius_m
    _, z_min, elev = dome_heights(cfg)
    T = side_camera_pose(cfg, shell)
    cam_q = mat_to_quat(T[:3, :3] @ CV_TO_MJ)
    n_tex = int(round(2 * L / cfg.cell_m))
    w = 2 * math.pi * cfg.servo_hz
    arm = 0.1  # kg of armature per joint: the servo's inertia
    kp, kv = arm * w * w, 2 * arm * w
    rgb = _v(shell.rgb)
    joints = (("x", "1 0 0", -0.006, 0.006), ("y", "0 1 0", -0.006, 0.006), ("z", "0 0 1", -0.002, 0.02))
    chain = "".join(f'<body name="stage_{n}"><inertial pos="0 0 0" mass="1e-4" diaginertia="1e-9 1e-9 1e-9"/>'
                    f'<joint name="stage_{n}" type="slide" axis="{a}" range="{lo} {hi}" armature="{arm}"/>'
                    for n, a, lo, hi in joints)
    burr = (f'<geom name="burr" type="sphere" size="{rb:.9g}" rgba="0.72 0.72 0.76 1"/>'
            f'<geom name="shank" type="capsule" size="{cfg.shank_radius_m:.9g}" '
            f'fromto="0 0 {rb * 0.6:.9g} 0 0 0.010" rgba="0.6 0.6 0.64 1"/>'
            f'<geom name="handpiece" type="cylinder" size="0.003" fromto="0 0 0.010 0 0 0.040" rgba="0.2 0.22 0.26 1"/>')
    acts = "".join(f'<position name="stage_{n}" joint="stage_{n}" kp="{kp:.9g}" kv="{kv:.9g}" '
                   f'ctrlrange="{lo} {hi}" ctrllimited="true"/>' for n, _, lo, hi in joints)
    ov_pos = np.array([0.03, -0.05, 0.025])
    ov_R = look_rotation(-ov_pos + np.array([0, 0, -0.002]), np.array([1.0, 0.6, 0.0]))
    ov_q = mat_to_quat(ov_R @ CV_TO_MJ)
    return f"""<mujoco model="surgkit_drilling">
  <compiler angle="radian"/>
  <option timestep="{cfg.physics_dt_s:.9g}" gravity="0 0 0" integrator="implicitfast">
    <flag contact="disable"/>
  </option>
  <visual>
    <quality shadowsize="0" offsamples="0" numslices="48" numstacks="40"/>
    <global offwidth="640" offheight="480"/>
    <map znear="0.001" zfar="2"/>
    <headlight ambient="{shell.ambient:.6g} {shell.ambient:.6g} {shell.ambient:.6g}" diffuse="0.25 0.25 0.25"/>
  </visual>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset>
    <hfield name="dome" nrow="{HFIELD_N}" ncol="{HFIELD_N}" size="{L:.9g} {L:.9g} {elev:.9g} 0.0002"/>
    <texture name="cut" type="2d" builtin="flat" width="{n_tex}" height="{n_tex}" rgb1="{rgb}" rgb2="{rgb}" colorspace="linear"/>
    <material name="cut" texture="cut" specular="0.1"/>
    <material name="shell" specular="0.1"/>
  </asset>
  <worldbody>
    <light name="key" directional="true" pos="0 0 1" dir="{_v(shell.light_dir)}" diffuse="{shell.light:.6g} {shell.light:.6g} {shell.light:.6g}"/>
    <geom name="table" type="plane" size="0.1 0.1 0.01" pos="0 0 {-2 * R - 0.004:.9g}" rgba="0.3 0.32 0.35 1"/>
    <geom name="stand" type="cylinder" size="{0.7 * R:.9g} 0.006" pos="0 0 {-2 * R + 0.002:.9g}" rgba="0.25 0.3 0.45 1"/>
    <geom name="egg" type="sphere" size="{R - 2e-5:.9g}" pos="0 0 {-R:.9g}" material="shell" rgba="{rgb} 1"/>
    <geom name="dome" type="hfield" hfield="dome" material="cut" rgba="1 1 1 1" pos="0 0 {z_min:.9g}"/>
    <camera name="side" pos="{_v(T[:3, 3])}" quat="{_v(cam_q)}" fovy="{cfg.camera_fovy_deg:.9g}"/>
    <camera name="overview" pos="{_v(ov_pos)}" quat="{_v(ov_q)}" fovy="22"/>
    <body name="stage" pos="0 0 0">{chain}{burr}{"</body>" * len(joints)}</body>
  </worldbody>
  <actuator>{acts}</actuator>
</mujoco>
"""


class _SceneIds:
    """The ids :mod:`surgkit.sim.video` reads (``camera_id``, ``overview_id``)."""

    def __init__(self, model, mujoco):
        self.camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "side")
        self.overview_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "overview")
        self.burr_geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "burr")


class DrillSim:
    """The MuJoCo scene, the removal model of the current shell, and the 64 x 64 side view.

    One model (and one renderer) serves every shell: :meth:`load` sets a shell's colour,
    lighting and camera pose in the compiled model and starts a fresh depth map, so runs on
    many shells do not pay for compiling the model and a GL context each.

    :param cfg: constants; :param shell: the first shell (loaded).
    """

    def __init__(self, cfg: DrillConfig, shell: Shell):
        setup_gl()
        import mujoco

        self._mj = mujoco
        self.cfg = cfg
        self.xml = build_xml(cfg, shell)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.model.hfield_data[:] = dome_heights(cfg)[0]
        self.data = mujoco.MjData(self.model)
        self.scene = _SceneIds(self.model, mujoco)
        self._egg = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "egg")
        self._renderer = None
        self._membrane = np.asarray(MEMBRANE_RGB)
        self.load(shell)

    def load(self, shell: Shell) -> None:
        """Make ``shell`` the current one: its look in the model, an intact depth map, its vibration."""
        m, c = self.model, self.scene.camera_id
        self.shell = shell
        m.geom_rgba[self._egg, :3] = shell.rgb
        m.light_dir[0] = shell.light_dir
        m.light_diffuse[0] = shell.light
        m.vis.headlight.ambient[:] = shell.ambient
        T = side_camera_pose(self.cfg, shell)
        m.cam_pos[c] = T[:3, 3]
        m.cam_quat[c] = mat_to_quat(T[:3, :3] @ CV_TO_MJ)
        self.shell_model = ShellModel(self.cfg, shell)
        self.rng = np.random.default_rng([shell.seed, 77])  # tool vibration
        arm = np.random.default_rng([shell.seed, 991])  # the arm's positioning error, its own stream
        self._arm_period_s, self._arm_phase = arm.uniform(20.0, 60.0, (3, 2)), arm.uniform(0.0, 2 * np.pi, (3, 2))
        self.t_s = 0.0
        self.ctrl = np.zeros(3)
        self._tex_version = -1.0

    def reset(self, pos: np.ndarray) -> None:
        """Burr at rest at ``pos`` (the stage's home)."""
        self._mj.mj_resetData(self.model, self.data)
        self.data.qpos[:3] = pos
        self.data.ctrl[:3] = pos
        self.ctrl = np.asarray(pos, float).copy()
        self.t_s = 0.0
        self._mj.mj_forward(self.model, self.data)

    def burr(self) -> np.ndarray:
        """The burr centre (scene frame, m): where it really is, which the removal model reads."""
        return self.data.geom_xpos[self.scene.burr_geom].copy()

    def arm_error(self, t_s: float | None = None) -> np.ndarray:
        """(3,) m: a low-precision arm's slow positioning error at ``t_s`` (default: now), the paper's
        6-axis arm on which CLC "was greatly affected" (§IV-C). Per axis the sum of two sinusoids of
        amplitude A / sqrt(2), periods U[20, 60] s and random phases (drawn per shell from its own
        stream), so |e| <= sqrt(2) A and its rms is A / 2; zero for an exact stage (A = 0)."""
        A = self.cfg.arm_error_m
        if A == 0.0:
            return np.zeros(3)
        t = self.t_s if t_s is None else t_s
        return A / np.sqrt(2.0) * np.sin(2 * np.pi * t / self._arm_period_s + self._arm_phase).sum(1)

    def encoder_burr(self) -> np.ndarray:
        """Where the stage's encoders put the burr: the true centre less the arm's error, which
        joint encoders cannot see."""
        return self.burr() - self.arm_error()

    def tick(self, target: np.ndarray, path: list | None = None) -> tuple[float, float]:
        """Move the stage toward ``target`` over one control tick while the burr cuts.

        The servo set point ramps linearly from the last target to this one; tool vibration
        (white, the shell's sd per axis) is added to it at every removal substep.
        :param path: if given, the burr centre after each substep is appended to it.
        :returns: (volume removed in m^3, peak force in N) over the tick.
        """
        cfg, sm = self.cfg, self.shell_model
        n_phys = max(1, int(round(cfg.dt_s / cfg.substeps / cfg.physics_dt_s)))
        dt_sub = cfg.dt_s / cfg.substeps
        start, target = self.ctrl, np.asarray(target, float)
        removed, peak = 0.0, 0.0
        for k in range(cfg.substeps):
            self.t_s += dt_sub
            set_point = start + (target - start) * (k + 1) / cfg.substeps + self.arm_error()
            self.data.ctrl[:3] = set_point + self.rng.normal(0.0, self.shell.vibration_m, 3)
            for _ in range(n_phys):
                self._mj.mj_step(self.model, self.data)
            self._mj.mj_kinematics(self.model, self.data)
            b = self.burr()
            if path is not None:
                path.append(b)
            r = sm.step(b, dt_sub)
            removed += r.removed_m3
            peak = max(peak, r.force_n)
            if sm.broken is not None:
                break
        self.ctrl = target
        self._mj.mj_camlight(self.model, self.data)
        return removed, peak

    # -- pictures
    def texture(self) -> np.ndarray:
        """(n, n, 3) uint8 texels: row 0 is the +y edge of the heightfield (MuJoCo's mapping)."""
        sm = self.shell_model
        shade = 1.0 - 0.5 * sm.depth_fraction()
        rgb = np.asarray(self.shell.rgb)[None, None, :] * shade[..., None]
        rgb = np.where(sm.through()[..., None], self._membrane, rgb)
        return np.ascontiguousarray((np.clip(rgb, 0, 1) * 255).astype(np.uint8)[::-1])

    def upload(self, renderer) -> None:
        """Send the current texture to ``renderer``'s GL context.

        MuJoCo's Python ``Renderer`` has no public upload; ``mjr_uploadTexture`` needs its
        ``MjrContext``, which it keeps as ``_mjr_context``.
        """
        tex = self.texture()
        a = int(self.model.tex_adr[0])
        self.model.tex_data[a:a + tex.size] = tex.ravel()
        renderer._gl_context.make_current()
        self._mj.mjr_uploadTexture(self.model, renderer._mjr_context, 0)

    def image(self) -> np.ndarray:
        """The 64 x 64 x 3 side view of the current state (RGB uint8)."""
        if self._renderer is None:
            from surgkit.sim.video import make_renderer

            self._renderer = make_renderer(self, self.cfg.image_px, self.cfg.image_px)
        if self.shell_model.removed_m3 != self._tex_version:
            self.upload(self._renderer)
            self._tex_version = self.shell_model.removed_m3
        self._renderer.update_scene(self.data, camera=self.scene.camera_id)
        return self._renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
