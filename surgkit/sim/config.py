"""Scene parameters of the closed-loop camera check (one dataclass, no magic numbers elsewhere).

All lengths are metres in the ``scene`` frame of :mod:`surgkit.core.geometry` (origin at the centre
of the task board's top surface, +z up, +x the operator's right, +y away from the operator).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from surgkit.core.geometry import DEFAULT_CAMERA, KEYHOLE_M, CameraModel

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class SceneConfig:
    """Everything the MJCF, the loop and the replay need to know about the scene."""

    camera: CameraModel = DEFAULT_CAMERA
    """Endoscope intrinsics; the MuJoCo camera gets the same ``fovy`` so renders and projections agree."""
    keyhole_m: Vec3 = tuple(float(v) for v in KEYHOLE_M)  # type: ignore[assignment]
    """ECM remote centre of motion (trocar point)."""
    ecm_base_yaw_deg: float = 180.0
    """Rotation of the ECM's RCM base frame about scene +z.  With 180 deg the scope points
    straight down at zero joints, outer yaw sweeps it left/right and positive outer pitch
    (the larger side of its [-44, 65] deg range) tilts it away from the operator, towards
    the work area in front of the keyhole."""
    scope_deg: float = 0.0
    """Endoscope angle: 0 (straight, default), +30 (down) or -30 (up)."""
    ecm_json: str | None = None
    """Path of a saw ``ECM.json`` (parsed strictly); None uses the packaged Classic ECM table."""

    # tools: each PSM's shaft passes through its own port
    psm1_port_m: Vec3 = (0.075, -0.055, 0.14)
    """Right tool (PSM1) port."""
    psm2_port_m: Vec3 = (-0.075, -0.055, 0.14)
    """Left tool (PSM2) port."""
    tool_tip_radius_m: float = 0.004
    """Radius of the sphere marking each tool tip (the point scored for in-view)."""
    tool_shaft_radius_m: float = 0.003
    """Instrument shaft radius (8 mm da Vinci instruments are ~4 mm; thinner to occlude less)."""
    tool_shaft_length_m: float = 0.30
    """The rigid shaft runs from the tip back through its port and beyond, like a real instrument."""

    scope_radius_m: float = 0.005
    scope_length_m: float = 0.40

    # task board (a breadboard with a checker texture) with its top surface at z = 0
    board_size_m: Vec3 = (0.20, 0.16, 0.012)
    board_checker_m: float = 0.01
    """Size of one checker square on the board."""
    work_point_m: Vec3 = (0.0, 0.0, 0.02)
    """Where a replayed recording's mean tool midpoint is placed (see surgkit.sim.replay)."""

    # external overview camera
    overview_pos_m: Vec3 = (0.24, -0.30, 0.27)
    overview_target_m: Vec3 = (0.0, -0.01, 0.06)
    overview_fovy_deg: float = 45.0

    # timing and actuation
    control_rate_hz: float = 100.0
    """The controller loop rate (seed 000's data and the ECM commands are at 100 Hz)."""
    physics_timestep_s: float = 0.002
    actuation: str = "position"
    """``position``: joint position servos stepped by the physics; ``qpos``: joints set directly."""
    servo_bandwidth_hz: float = 15.0
    """Natural frequency of the position servos (critically damped)."""
    joint_armature: float = 0.05
    """Reflected inertia per joint (kg m^2, or kg for insertion); dominates the tiny link masses."""

    # episode start and one-arm recordings
    init_distance_m: float = 0.10
    """At the first tick the ECM looks at the tools' midpoint from this distance along the keyhole ray."""
    one_arm: str = "hold"
    """Second tool for one-arm recordings: ``hold`` (still, at the mirror image of the present
    tool's mean) or ``mirror`` (moves as the present tool mirrored left/right)."""
    one_arm_half_gap_m: float = 0.03
    """Half the lateral gap between the two tools' means in a one-arm replay."""

    def with_(self, **kw) -> "SceneConfig":
        return replace(self, **kw)

    @property
    def substeps(self) -> int:
        n = int(round(1.0 / (self.control_rate_hz * self.physics_timestep_s)))
        return max(1, n)

    @property
    def dt_s(self) -> float:
        return 1.0 / self.control_rate_hz

    def keyhole(self) -> np.ndarray:
        return np.asarray(self.keyhole_m, float)


DEFAULT_SCENE = SceneConfig()
