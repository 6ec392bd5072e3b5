"""MJCF of seed 004's scene, built in code: a conveyor belt, the SCARA with its camera and
suction cup, a pool of objects, lights, and a 50 x 50 cm chessboard for calibration.

The world frame is the SCARA's base frame ``scara_base`` (z up, origin on the floor under
the shoulder axis).  The belt runs along +y at ``belt_x_m``; its top is ``belt_top_m`` above
the floor.  The arm's bodies follow eqs. 8-9 exactly (link 1 rotates by theta1 about the base
z axis and carries the elbow at (a, 0, b); link 2 rotates by theta2 and carries the camera at
(c, 0, -e) and the quill at (l, 0, 0)), which a test checks against
:class:`surgkit.systems.detection.scara.Scara`.

Geom groups: 0 the world (floor, belt, frame), 1 the arm, 2 the objects, 3 the chessboard
(hidden in ordinary renders).  Only the objects, the belt, the floor and the suction cup
collide; the rest of the arm is visual, so it never knocks objects about.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from surgkit.systems.detection import objects as obj
from surgkit.systems.detection.scara import Scara

GROUP_WORLD, GROUP_ARM, GROUP_OBJECTS, GROUP_BOARD = 0, 1, 2, 3
# materials an object part can wear (their textures multiply the part's colour)
OBJECT_MATERIALS = ("plain", "speckle", "brushed", "grain")


@dataclass(frozen=True)
class ConveyorConfig:
    """The scene's layout, camera and physics.

    :param belt_x_m: belt centre line (x, base frame).
    :param belt_width_m: belt width across x.
    :param belt_length_m: belt length along y.
    :param belt_top_m: height of the belt's top surface above the floor.
    :param belt_travel_m: how far the belt body can slide along y (a conveyor's run).
    :param fovy_deg: the arm camera's vertical field of view (59.5 deg gives f = 112 px at 128 px,
        the paper's eq. 4: fx = 111.91, fy = 111.99).
    :param width_px, height_px: the camera's image size (the paper: 128 x 128).
    :param per_class: objects of each class in the pool.
    :param per_distractor: objects of each distractor kind in the pool.
    :param timestep_s: physics step.
    :param kp_joint, kv_joint: position servo gain (N m / rad) and damping of theta1 and theta2.
    :param kp_quill, kv_quill: the quill's servo gain (N / m) and damping.
    :param board_m: the chessboard's side; :param board_squares: squares per side.
    """

    belt_x_m: float = 0.45
    belt_width_m: float = 0.32
    belt_length_m: float = 2.0
    belt_top_m: float = 0.10
    belt_travel_m: float = 0.6
    fovy_deg: float = 59.5
    width_px: int = 128
    height_px: int = 128
    per_class: int = 4
    per_distractor: int = 2
    timestep_s: float = 0.002
    kp_joint: float = 2000.0
    kv_joint: float = 120.0
    kp_quill: float = 4000.0
    kv_quill: float = 150.0
    board_m: float = 0.50
    board_squares: int = 8

    def pool(self) -> list[str]:
        """The kind of every object in the pool, in body order (``obj0``, ``obj1``, ...)."""
        return [n for n in obj.CLASSES for _ in range(self.per_class)] + \
               [n for n in obj.DISTRACTORS for _ in range(self.per_distractor)]

    def park_xy(self, k: int) -> tuple[float, float]:
        """Where unused object ``k`` waits on the floor, behind the robot and out of every view."""
        return (-0.9 - 0.15 * (k % 6), -0.6 + 0.15 * (k // 6))


def _f(*v: float) -> str:
    return " ".join(f"{x:.9g}" for x in v)


def _arm_xml(cfg: ConveyorConfig, arm: Scara) -> str:
    t1, t2, dr = arm.theta1_range, arm.theta2_range, arm.d_range
    a, b, c, e, l, h = arm.a, arm.b, arm.c, arm.e, arm.l, arm.h
    rod_top = dr[1] + 0.12
    return f"""
    <body name="scara_link1" pos="0 0 0" gravcomp="1">
      <inertial pos="{_f(a / 2, 0, b + 0.05)}" mass="3" diaginertia="0.01 0.04 0.04"/>
      <joint name="theta1" type="hinge" axis="0 0 1" range="{_f(*t1)}" armature="0.05" damping="1"/>
      <geom name="scara_column" type="cylinder" size="0.055 {(b + 0.07) / 2:.9g}" pos="{_f(0, 0, (b + 0.07) / 2)}" class="arm"/>
      <geom name="scara_arm1" type="box" size="{_f(a / 2 + 0.04, 0.045, 0.018)}" pos="{_f(a / 2, 0, b + 0.055)}" class="arm"/>
      <body name="scara_link2" pos="{_f(a, 0, b)}" gravcomp="1">
        <inertial pos="{_f(l / 2, 0, 0.01)}" mass="2" diaginertia="0.005 0.02 0.02"/>
        <joint name="theta2" type="hinge" axis="0 0 1" range="{_f(*t2)}" armature="0.05" damping="1"/>
        <geom name="scara_elbow" type="cylinder" size="0.045 0.02" pos="0 0 0.02" class="arm"/>
        <geom name="scara_arm2" type="box" size="{_f(l / 2 + 0.03, 0.038, 0.016)}" pos="{_f(l / 2, 0, 0.018)}" class="arm"/>
        <geom name="scara_camera_housing" type="box" size="{_f(0.02, 0.03, e / 2 - 0.001)}" pos="{_f(c, 0, -e / 2 + 0.001)}" class="arm" rgba="0.1 0.1 0.12 1"/>
        <camera name="scara_camera" pos="{_f(c, 0, -e)}" fovy="{cfg.fovy_deg:.9g}"/>
        <site name="camera_centre" pos="{_f(c, 0, -e)}" size="0.004"/>
        <body name="scara_quill" pos="{_f(l, 0, 0)}" gravcomp="1">
          <inertial pos="0 0 {-h:.9g}" mass="0.3" diaginertia="1e-3 1e-3 1e-4"/>
          <joint name="d" type="slide" axis="0 0 -1" range="{_f(*dr)}" armature="0.2" damping="5"/>
          <geom name="scara_rod" type="cylinder" size="0.010 {(rod_top - 0.012) / 2:.9g}" pos="{_f(0, 0, -h + 0.012 + (rod_top - 0.012) / 2)}" class="arm" rgba="0.8 0.8 0.82 1"/>
          <geom name="suction_cup" type="cylinder" size="0.016 0.006" pos="{_f(0, 0, -h + 0.006)}" class="arm" contype="1" conaffinity="1" rgba="0.15 0.15 0.15 1" friction="1.2 0.01 0.001"/>
          <site name="tool_tip" pos="{_f(0, 0, -h)}" size="0.004"/>
        </body>
      </body>
    </body>"""


def _objects_xml(cfg: ConveyorConfig) -> tuple[str, str]:
    bodies, welds = [], []
    for k, name in enumerate(cfg.pool()):
        x, y = cfg.park_xy(k)
        bodies.append(f'<body name="obj{k}" pos="{_f(x, y, 0.002)}"><freejoint name="obj{k}_free"/>'
                      f'{obj.mjcf_geoms(f"obj{k}", name)}</body>')
        welds.append(f'<weld name="suck{k}" body1="scara_quill" body2="obj{k}" active="false" solref="0.004 1"/>')
    return "".join(bodies), "".join(welds)


def build_xml(cfg: ConveyorConfig | None = None, arm: Scara | None = None, extra_world: str = "") -> str:
    """The scene's MJCF text (``extra_world``: more worldbody elements, e.g. the closed loop's bins)."""
    cfg, arm = cfg or ConveyorConfig(), arm or Scara()
    bx, bw, bl, bt = cfg.belt_x_m, cfg.belt_width_m, cfg.belt_length_m, cfg.belt_top_m
    bodies, welds = _objects_xml(cfg)
    n_sq = cfg.board_squares
    off = max(1280, cfg.width_px), max(960, cfg.height_px)  # room for overview stills and videos
    return f"""<mujoco model="surgkit_conveyor">
  <compiler angle="radian"/>
  <option timestep="{cfg.timestep_s:.9g}" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <size memory="64M"/>
  <visual>
    <quality shadowsize="0" offsamples="4"/>
    <global offwidth="{off[0]}" offheight="{off[1]}"/>
    <map znear="0.01" zfar="6"/>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.4 0.4 0.4" specular="0.1 0.1 0.1"/>
  </visual>
  <statistic extent="1" center="0.4 0 0.2"/>
  <default>
    <geom contype="0" conaffinity="0"/>
    <default class="world"><geom group="{GROUP_WORLD}" contype="1" conaffinity="1"/></default>
    <default class="arm"><geom group="{GROUP_ARM}" rgba="0.92 0.55 0.1 1"/></default>
    <default class="object"><geom group="{GROUP_OBJECTS}" contype="1" conaffinity="1" condim="6" friction="1 0.01 0.002" solref="0.008 1"/></default>
  </default>
  <asset>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.42 0.42 0.40" rgb2="0.36 0.36 0.35" width="256" height="256"/>
    <material name="floor" texture="floor" texrepeat="8 8"/>
    <texture name="belt" type="2d" builtin="checker" rgb1="0.20 0.21 0.22" rgb2="0.16 0.17 0.18" mark="random" random="0.08" markrgb="0.30 0.30 0.30" width="256" height="256"/>
    <material name="belt" texture="belt" texrepeat="{_f(2, 2 * bl / bw)}"/>
    <texture name="speckle" type="2d" builtin="flat" mark="random" random="0.15" rgb1="1 1 1" markrgb="0.55 0.55 0.55" width="64" height="64"/>
    <material name="speckle" texture="speckle" texrepeat="3 3"/>
    <texture name="brushed" type="2d" builtin="gradient" rgb1="1 1 1" rgb2="0.6 0.6 0.6" width="64" height="64"/>
    <material name="brushed" texture="brushed" texrepeat="4 1" specular="0.6" shininess="0.6"/>
    <texture name="grain" type="2d" builtin="checker" rgb1="1 1 1" rgb2="0.82 0.82 0.82" width="64" height="64"/>
    <material name="grain" texture="grain" texrepeat="6 6"/>
    <material name="plain" specular="0.3" shininess="0.3"/>
    <texture name="board" type="2d" builtin="checker" rgb1="1 1 1" rgb2="0 0 0" width="1024" height="1024"/>
    <material name="board" texture="board" texrepeat="{_f(n_sq / 2, n_sq / 2)}" specular="0" shininess="0"/>
  </asset>
  <worldbody>
    <light name="key" directional="true" pos="0.45 0 2" dir="0 0 -1" diffuse="0.55 0.55 0.55" specular="0.1 0.1 0.1"/>
    <light name="fill" pos="0.8 0.6 1.2" dir="-0.3 -0.4 -1" diffuse="0.25 0.25 0.25" specular="0 0 0" attenuation="1 0 0"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor" class="world"/>
    <body name="overview_target" pos="0.35 0 0.15"/>
    <camera name="overview" pos="1.25 -0.85 0.85" mode="targetbody" target="overview_target" fovy="50"/>
    <geom name="base_plate" type="cylinder" size="0.11 0.01" pos="0 0 0.01" class="arm"/>
    <geom name="rail_left" type="box" size="{_f(0.015, bl / 2, 0.02)}" pos="{_f(bx - bw / 2 - 0.02, 0, bt + 0.005)}" class="world" rgba="0.55 0.57 0.6 1"/>
    <geom name="rail_right" type="box" size="{_f(0.015, bl / 2, 0.02)}" pos="{_f(bx + bw / 2 + 0.02, 0, bt + 0.005)}" class="world" rgba="0.55 0.57 0.6 1"/>
    <geom name="belt_frame" type="box" size="{_f(bw / 2 + 0.035, bl / 2, (bt - 0.03) / 2)}" pos="{_f(bx, 0, (bt - 0.03) / 2)}" class="world" rgba="0.4 0.42 0.45 1" contype="0" conaffinity="0"/>
    <body name="belt" pos="{_f(bx, 0, bt - 0.01)}">
      <joint name="belt_slide" type="slide" axis="0 1 0" range="{_f(-cfg.belt_travel_m, cfg.belt_travel_m)}" damping="50"/>
      <inertial pos="0 0 0" mass="30" diaginertia="1 1 1"/>
      <geom name="belt" type="box" size="{_f(bw / 2, bl / 2, 0.01)}" material="belt" class="world" friction="1.2 0.01 0.001"/>
    </body>
    {_arm_xml(cfg, arm)}
    {bodies}
    {extra_world}
    <body name="chessboard" mocap="true" pos="0.45 0 -1">
      <geom name="chessboard" type="plane" size="{_f(cfg.board_m / 2, cfg.board_m / 2, 0.01)}" material="board" group="{GROUP_BOARD}"/>
      <geom name="chessboard_margin" type="box" size="{_f(cfg.board_m / 2 + 0.05, cfg.board_m / 2 + 0.05, 0.002)}" pos="0 0 -0.003" rgba="1 1 1 1" group="{GROUP_BOARD}"/>
    </body>
  </worldbody>
  <equality>{welds}</equality>
  <actuator>
    <position name="theta1" joint="theta1" kp="{cfg.kp_joint:.9g}" kv="{cfg.kv_joint:.9g}" ctrlrange="{_f(*arm.theta1_range)}" forcerange="-150 150"/>
    <position name="theta2" joint="theta2" kp="{cfg.kp_joint:.9g}" kv="{cfg.kv_joint:.9g}" ctrlrange="{_f(*arm.theta2_range)}" forcerange="-100 100"/>
    <position name="d" joint="d" kp="{cfg.kp_quill:.9g}" kv="{cfg.kv_quill:.9g}" ctrlrange="{_f(*arm.d_range)}" forcerange="-60 60"/>
    <velocity name="belt" joint="belt_slide" kv="3000" ctrlrange="-0.5 0.5" forcerange="-3000 3000"/>
  </actuator>
</mujoco>
"""


def board_square_m(cfg: ConveyorConfig) -> float:
    """Side of one chessboard square (m)."""
    return cfg.board_m / cfg.board_squares


def fovy_focal_px(cfg: ConveyorConfig) -> float:
    """The camera's focal length in pixels, from its fovy: (H / 2) / tan(fovy / 2)."""
    return (cfg.height_px / 2.0) / math.tan(math.radians(cfg.fovy_deg) / 2.0)
