"""Seed 002's subject in MuJoCo: a supine head, neck and torso built from primitives, and its camera.

The world frame ``scene`` has z up; the table top is z = 0. The subject lies on its back along x
(feet toward -x, head toward +x), as a patient lies for a cricothyrotomy. The neck is a capsule
along its body's +x axis, anterior side +z; on it sit the thyroid prominence (an ellipsoid, larger
for a "male" subject) and, below it, the cricoid prominence. The cricothyroid membrane (CTM) is the
site ``ctm`` on the skin between the two (seed 002 §2.1: the incision site).

Neck motion follows §3.1.1: extension (about the neck's lateral y axis, chin up), lateral bend
(about its anterior z axis, ear to shoulder) at the neck's base, and rotation about the neck's
axis, split 40/60 between the neck's base and the head.

The camera is a MuJoCo pinhole, so K follows from fovy exactly
(:meth:`surgkit.data.camera_model.CameraGeometry.from_fovy`). Its pose is set per image from a
viewpoint (distance, elevation and azimuth about the CTM, and a roll); its OpenCV pose in the world
is ``R_world_cv = cam_xmat @ CV_TO_MJ``.

A subject (:class:`Subject`) is one compiled model; an image's pose, view, lighting and background
(:class:`View`) are set on it without recompiling.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from surgkit.sim.mjcf import CV_TO_MJ, mat_to_quat, setup_gl

# skin tones (linear RGB of the skin material), light to dark; a subject draws between two neighbours
SKIN_TONES = np.array([[0.96, 0.80, 0.69], [0.90, 0.72, 0.58], [0.80, 0.60, 0.46], [0.66, 0.47, 0.34],
                       [0.50, 0.34, 0.24], [0.36, 0.24, 0.17]])
MAX_DEPTH_M = 4.5  # a Kinect v2's far limit
NECK_GEOMS = ("neck", "thyroid", "cricoid")  # what the CTM's pixel may show when it is in view


@dataclass(frozen=True)
class NeckConfig:
    """Camera and the ranges every draw comes from.

    :param width_px, height_px: image size (W x H = 216 x 144: the 2:3 aspect of the paper's
        1024 x 1536 crops, three times the region stage's 48 x 72 input).
    :param fovy_deg: vertical field of view; 24 deg gives fy = 338.7 px, about 0.9 px/mm at 0.37 m.
    :param distance_m: camera distance from the aim point, (min, max).
    :param elevation_deg: camera elevation above the table plane, (min, max).
    :param roll_deg: camera roll about its axis, +-.
    :param aim_jitter_m: the aim point is the CTM plus a uniform offset of up to this per axis, so
        the CTM lands anywhere in the central part of the image.
    :param extension_deg, flexion_deg: the neck's extension range (chin up), and its flexion (chin down,
        where the chin can hide the CTM from cameras on the head's side).
    :param lateral_deg, rotation_deg: lateral bend and rotation ranges, +-.
    :param robot_base_m: origin of the robot frame ``robot_base`` in the world: the JACO's base
        stands on the floor plane beside the subject's neck, 40 cm to its right.
    :param robot_yaw_deg: the robot frame's rotation about the world's z: at 90 deg its +x points
        across the table at the neck, so the CTM is at about x = 0.4 m, y = 0 in ``robot_base``,
        inside the reaching environment's goal box (docs/CRICOTHYROTOMY.md).
    """

    width_px: int = 216
    height_px: int = 144
    fovy_deg: float = 24.0
    distance_m: tuple[float, float] = (0.30, 0.45)
    elevation_deg: tuple[float, float] = (20.0, 89.0)
    roll_deg: float = 15.0
    aim_jitter_m: float = 0.04
    extension_deg: float = 35.0
    flexion_deg: float = 25.0
    lateral_deg: float = 25.0
    rotation_deg: float = 45.0
    robot_base_m: tuple[float, float, float] = (0.03, -0.40, 0.0)
    robot_yaw_deg: float = 90.0


@dataclass
class Subject:
    """One subject's body (metres) and colours."""

    neck_length_m: float
    neck_radius_m: float
    torso_half_width_m: float
    torso_half_depth_m: float
    head_scale: float
    thyroid_scale: float
    skin_rgb: list[float]
    shirt_rgb: list[float]
    hair_rgb: list[float]

    @classmethod
    def draw(cls, rng: np.random.Generator) -> "Subject":
        i = int(rng.integers(0, len(SKIN_TONES) - 1))
        t = float(rng.uniform())
        skin = (1 - t) * SKIN_TONES[i] + t * SKIN_TONES[i + 1]
        male = rng.uniform() < 0.5
        return cls(neck_length_m=float(rng.uniform(0.08, 0.13)), neck_radius_m=float(rng.uniform(0.048, 0.064)),
                   torso_half_width_m=float(rng.uniform(0.16, 0.23)), torso_half_depth_m=float(rng.uniform(0.09, 0.14)),
                   head_scale=float(rng.uniform(0.9, 1.1)),
                   thyroid_scale=float(rng.uniform(1.0, 1.5) if male else rng.uniform(0.5, 0.9)),
                   skin_rgb=[float(v) for v in skin], shirt_rgb=[float(v) for v in rng.uniform(0.05, 0.95, 3)],
                   hair_rgb=[float(v) for v in rng.uniform(0.02, 0.35) * np.array([1.0, 0.8, 0.6])])


@dataclass
class View:
    """One image's neck pose (rad), camera viewpoint and scene appearance."""

    extension_rad: float
    lateral_rad: float
    rotation_rad: float
    distance_m: float
    elevation_rad: float
    azimuth_rad: float
    roll_rad: float
    aim_offset_m: list[float]
    light_dir: list[float]
    light_diffuse: float
    ambient: float
    background_rgb: list[float]
    background_material: int
    sheet_rgb: list[float] = field(default_factory=lambda: [0.8, 0.8, 0.85])

    @classmethod
    def draw(cls, rng: np.random.Generator, cfg: NeckConfig) -> "View":
        d = np.array([rng.normal(0, 0.4), rng.normal(0, 0.4), -1.0])
        rad = math.radians
        return cls(extension_rad=rad(rng.uniform(-cfg.flexion_deg, cfg.extension_deg)),
                   lateral_rad=rad(rng.uniform(-cfg.lateral_deg, cfg.lateral_deg)),
                   rotation_rad=rad(rng.uniform(-cfg.rotation_deg, cfg.rotation_deg)),
                   distance_m=float(rng.uniform(*cfg.distance_m)),
                   elevation_rad=rad(rng.uniform(*cfg.elevation_deg)), azimuth_rad=float(rng.uniform(-math.pi, math.pi)),
                   roll_rad=rad(rng.uniform(-cfg.roll_deg, cfg.roll_deg)),
                   aim_offset_m=[float(v) for v in rng.uniform(-cfg.aim_jitter_m, cfg.aim_jitter_m, 3) * [1, 1, 0.25]],
                   light_dir=[float(v) for v in d / np.linalg.norm(d)], light_diffuse=float(rng.uniform(0.3, 0.8)),
                   ambient=float(rng.uniform(0.15, 0.45)), background_rgb=[float(v) for v in rng.uniform(0.1, 0.95, 3)],
                   background_material=int(rng.integers(0, 3)),
                   sheet_rgb=[float(v) for v in rng.uniform(0.5, 1.0, 3)])


def _f(*v: float) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def build_xml(s: Subject, cfg: NeckConfig) -> str:
    """MJCF of one subject on the table, with the camera ``cam`` and the site ``ctm``."""
    L, r = s.neck_length_m, s.neck_radius_m
    hs = s.head_scale
    tw, td = s.torso_half_width_m, s.torso_half_depth_m
    zn = 1.45 * td  # a roll under the shoulders lifts the neck to about the chest's height
    thy = s.thyroid_scale
    thy_x, cri_x = 0.62 * L, 0.30 * L
    ctm_x = 0.5 * (thy_x + cri_x) - 0.1 * (thy_x - cri_x)  # nearer the cricoid, as the membrane is
    return f"""<mujoco model="neck">
  <compiler angle="radian"/>
  <visual><quality shadowsize="0"/><global offwidth="{cfg.width_px}" offheight="{cfg.height_px}"/></visual>
  <asset>
    <texture name="skin" type="2d" builtin="flat" rgb1="1 1 1" rgb2="0.85 0.85 0.85" mark="random" random="0.08" width="128" height="128"/>
    <texture name="cloth" type="2d" builtin="checker" rgb1="1 1 1" rgb2="0.8 0.8 0.8" width="64" height="64"/>
    <texture name="bg0" type="2d" builtin="flat" rgb1="1 1 1" rgb2="0.7 0.7 0.7" mark="random" random="0.2" width="128" height="128"/>
    <texture name="bg1" type="2d" builtin="checker" rgb1="1 1 1" rgb2="0.55 0.55 0.55" width="128" height="128"/>
    <texture name="bg2" type="2d" builtin="gradient" rgb1="1 1 1" rgb2="0.4 0.4 0.4" width="128" height="128"/>
    <material name="skin" texture="skin" texrepeat="6 6" rgba="{_f(*s.skin_rgb)} 1" specular="0.15" shininess="0.3"/>
    <material name="shirt" texture="cloth" texrepeat="8 8" rgba="{_f(*s.shirt_rgb)} 1" specular="0.05"/>
    <material name="hair" rgba="{_f(*s.hair_rgb)} 1" specular="0.1"/>
    <material name="sheet" rgba="0.8 0.8 0.85 1" specular="0.05"/>
    <material name="bg0" texture="bg0" texrepeat="4 4" rgba="0.6 0.6 0.6 1"/>
    <material name="bg1" texture="bg1" texrepeat="6 6" rgba="0.6 0.6 0.6 1"/>
    <material name="bg2" texture="bg2" texrepeat="1 1" rgba="0.6 0.6 0.6 1"/>
  </asset>
  <worldbody>
    <light name="key" directional="true" pos="0 0 2" dir="0 0 -1" diffuse="0.6 0.6 0.6"/>
    <light name="fill" pos="0.5 0.5 1.2" dir="-0.3 -0.3 -1" diffuse="0.2 0.2 0.2"/>
    <geom name="table" type="plane" size="2 2 0.1" material="bg0"/>
    <geom name="sheet" type="box" pos="-0.35 0 0.005" size="0.75 0.38 0.005" material="sheet"/>
    <geom name="pillow" type="ellipsoid" pos="{_f(L + 0.10 * hs, 0, 0.03)}" size="0.16 0.25 {max(0.03, 1.45 * td - 0.09):.6g}" material="sheet"/>
    <geom name="torso" type="ellipsoid" pos="{_f(-0.30, 0, td)}" size="{_f(0.32, tw, td)}" material="shirt"/>
    <geom name="shoulders" type="capsule" fromto="{_f(-0.07, -tw + 0.03, td)} {_f(-0.07, tw - 0.03, td)}" size="{0.6 * td:.6g}" material="shirt"/>
    <geom name="collar" type="ellipsoid" pos="{_f(-0.03, 0, 1.2 * td)}" size="{_f(0.035, 0.7 * tw, 0.6 * td)}" material="skin"/>
    <body name="neck" pos="{_f(-0.02, 0, zn)}">
      <joint name="neck_ext" type="hinge" axis="0 -1 0" range="-0.5 0.8"/>
      <joint name="neck_lat" type="hinge" axis="0 0 1" range="-0.6 0.6"/>
      <joint name="neck_rot" type="hinge" axis="1 0 0" range="-0.5 0.5"/>
      <geom name="neck" type="capsule" fromto="0 0 0 {L:.6g} 0 0" size="{r:.6g}" material="skin"/>
      <geom name="thyroid" type="ellipsoid" pos="{_f(thy_x, 0, r - 0.006)}" size="{_f(0.013, 0.012, 0.004 + 0.005 * thy)}" material="skin"/>
      <geom name="cricoid" type="ellipsoid" pos="{_f(cri_x, 0, r - 0.004)}" size="{_f(0.006, 0.010, 0.0065)}" material="skin"/>
      <site name="ctm" pos="{_f(ctm_x, 0, r)}" size="0.002" group="5"/>
      <body name="head" pos="{L:.6g} 0 0">
        <joint name="head_rot" type="hinge" axis="1 0 0" range="-0.9 0.9"/>
        <geom name="skull" type="ellipsoid" pos="{_f(0.085 * hs, 0, 0.005)}" size="{_f(0.10 * hs, 0.075 * hs, 0.088 * hs)}" material="skin"/>
        <geom name="hair" type="ellipsoid" pos="{_f(0.10 * hs, 0, -0.02 * hs)}" size="{_f(0.10 * hs, 0.078 * hs, 0.075 * hs)}" material="hair"/>
        <geom name="jaw" type="ellipsoid" pos="{_f(0.02 * hs, 0, 0.05 * hs)}" size="{_f(0.045 * hs, 0.055 * hs, 0.035 * hs)}" material="skin"/>
        <geom name="chin" type="ellipsoid" pos="{_f(0.005, 0, 0.072 * hs)}" size="{_f(0.022 * hs, 0.025 * hs, 0.018 * hs)}" material="skin"/>
        <geom name="nose" type="ellipsoid" pos="{_f(0.10 * hs, 0, 0.095 * hs)}" size="{_f(0.022 * hs, 0.012 * hs, 0.014 * hs)}" material="skin"/>
        <geom name="ear_l" type="ellipsoid" pos="{_f(0.085 * hs, 0.077 * hs, 0)}" size="{_f(0.025 * hs, 0.008, 0.015 * hs)}" material="skin"/>
        <geom name="ear_r" type="ellipsoid" pos="{_f(0.085 * hs, -0.077 * hs, 0)}" size="{_f(0.025 * hs, 0.008, 0.015 * hs)}" material="skin"/>
      </body>
    </body>
    <camera name="cam" pos="0 0 0.5" fovy="{cfg.fovy_deg:.6g}"/>
  </worldbody>
</mujoco>"""


class NeckScene:
    """One subject's compiled model, its camera renders, and the CTM's geometry.

    :param subject: the body and colours.
    :param cfg: camera and draw ranges.
    """

    def __init__(self, subject: Subject, cfg: NeckConfig | None = None):
        setup_gl()
        import mujoco

        self._mj = mujoco
        self.cfg = cfg or NeckConfig()
        self.subject = subject
        self.model = mujoco.MjModel.from_xml_string(build_xml(subject, self.cfg))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.ctm_site = m.site("ctm").id
        self.cam_id = m.camera("cam").id
        self.neck_geoms = {m.geom(n).id for n in NECK_GEOMS}
        self.table, self.sheet = m.geom("table").id, m.geom("sheet").id
        self.bg_materials = [m.material(f"bg{k}").id for k in range(3)]
        self.sheet_material = m.material("sheet").id
        self.neck_body = m.body("neck").id
        self._joints = {n: m.joint(n).qposadr[0] for n in ("neck_ext", "neck_lat", "neck_rot", "head_rot")}
        self.renderer = None

    def _ensure_renderer(self):
        if self.renderer is None:
            self.renderer = self._mj.Renderer(self.model, height=self.cfg.height_px, width=self.cfg.width_px)
        return self.renderer

    def set_view(self, v: View) -> None:
        """Pose the neck, aim the camera and set the lights and background for one image."""
        m, d = self.model, self.data
        q = d.qpos
        q[self._joints["neck_ext"]] = v.extension_rad
        q[self._joints["neck_lat"]] = v.lateral_rad
        q[self._joints["neck_rot"]] = 0.4 * v.rotation_rad
        q[self._joints["head_rot"]] = 0.6 * v.rotation_rad
        self._mj.mj_forward(m, d)
        aim = d.site_xpos[self.ctm_site] + np.asarray(v.aim_offset_m)
        ce, se = math.cos(v.elevation_rad), math.sin(v.elevation_rad)
        pos = aim + v.distance_m * np.array([ce * math.cos(v.azimuth_rad), ce * math.sin(v.azimuth_rad), se])
        fwd = (aim - pos) / np.linalg.norm(aim - pos)
        up_hint = np.array([1.0, 0.0, 0.0]) if abs(fwd[0]) < 0.95 else np.array([0.0, 1.0, 0.0])
        right = np.cross(fwd, up_hint)
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        cr, sr = math.cos(v.roll_rad), math.sin(v.roll_rad)
        right, up = cr * right + sr * up, -sr * right + cr * up
        R = np.stack([right, up, -fwd], axis=1)  # MuJoCo camera: x right, y up, looking along -z
        m.cam_pos[self.cam_id] = pos
        m.cam_quat[self.cam_id] = mat_to_quat(R)
        m.light_dir[0] = v.light_dir
        m.light_diffuse[0] = [v.light_diffuse] * 3
        m.vis.headlight.ambient[:] = v.ambient
        m.vis.headlight.diffuse[:] = 0.25
        m.geom_matid[self.table] = self.bg_materials[v.background_material]
        m.mat_rgba[self.bg_materials[v.background_material], :3] = v.background_rgb
        m.mat_rgba[self.sheet_material, :3] = v.sheet_rgb
        self._mj.mj_forward(m, d)

    # -- geometry
    def ctm_world(self) -> np.ndarray:
        """The CTM site in the world (scene) frame, metres."""
        return self.data.site_xpos[self.ctm_site].copy()

    def ctm_normal_world(self) -> np.ndarray:
        """The skin's outward normal at the CTM: the neck body's anterior +z axis."""
        return self.data.xmat[self.neck_body].reshape(3, 3)[:, 2].copy()

    def camera_pose_world(self) -> np.ndarray:
        """4x4 pose of the camera in the world, OpenCV axes (+z forward, +y down)."""
        T = np.eye(4)
        T[:3, :3] = self.data.cam_xmat[self.cam_id].reshape(3, 3) @ CV_TO_MJ
        T[:3, 3] = self.data.cam_xpos[self.cam_id]
        return T

    def robot_from_world(self) -> np.ndarray:
        """4x4 ``T_robot_world``: world points -> ``robot_base`` (the inverse of the base's pose)."""
        a = math.radians(self.cfg.robot_yaw_deg)
        R = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = R.T
        T[:3, 3] = -R.T @ np.asarray(self.cfg.robot_base_m, float)
        return T

    # -- renders
    def _render(self, mode: str | None) -> np.ndarray:
        r = self._ensure_renderer()
        if mode == "depth":
            r.enable_depth_rendering()
        elif mode == "seg":
            r.enable_segmentation_rendering()
        try:
            r.update_scene(self.data, camera=self.cam_id)
            return r.render().copy()
        finally:
            if mode == "depth":
                r.disable_depth_rendering()
            elif mode == "seg":
                r.disable_segmentation_rendering()

    def rgb(self) -> np.ndarray:
        """(H, W, 3) uint8 colour render."""
        return self._render(None)

    def depth(self) -> np.ndarray:
        """(H, W) float32 depth along the optical axis, metres; 0 ("no depth") beyond ``MAX_DEPTH_M``."""
        d = self._render("depth").astype(np.float32)
        d[d > MAX_DEPTH_M] = 0.0  # the sky past the table: out of a Kinect v2's range, as a real sensor reports it
        return d

    def segmentation(self) -> np.ndarray:
        """(H, W) int64 geom id seen at each pixel, -1 where no geom."""
        seg = self._render("seg")
        ids, types = seg[..., 0].astype(np.int64), seg[..., 1]
        return np.where((types == int(self._mj.mjtObj.mjOBJ_GEOM)) & (ids >= 0), ids, -1)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    def __enter__(self) -> "NeckScene":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def visibility(uv: np.ndarray, z_m: float, seg: np.ndarray, depth: np.ndarray, neck_geoms: set[int],
               cos_view: float, depth_tol_m: float = 0.006, grazing_cos: float = 0.5) -> int:
    """Seed 002's visibility code of the CTM from its projection and the segmentation render.

    0 (not in the image): behind the camera, outside the image, or hidden (the pixel it projects to
    shows another geom than the neck's, or a surface more than ``depth_tol_m`` in front of it: the
    chin or the jaw); 1 (visible, no distinct feature): in view but seen at a grazing angle (the
    cosine between the skin's normal and the direction to the camera below ``grazing_cos``, 60 deg),
    where the prominences show no relief; 2 (visible with distinct features): facing the camera.
    """
    if not (np.all(np.isfinite(uv)) and z_m > 0):
        return 0
    h, w = seg.shape
    c, r = int(round(float(uv[0]))), int(round(float(uv[1])))
    if not (0 <= c < w and 0 <= r < h):
        return 0
    if int(seg[r, c]) not in neck_geoms or float(depth[r, c]) < z_m - depth_tol_m:
        return 0
    return 2 if cos_view >= grazing_cos else 1


def subject_dict(s: Subject) -> dict:
    return asdict(s)
