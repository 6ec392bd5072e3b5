"""Stream and label naming conventions shared by every reader, simulator and model.

Arms: ``psm1`` is the right-hand tool (GRACE "DX"), ``psm2`` the left (GRACE "SX");
JIGSAWS "slave right" -> psm1, "slave left" -> psm2, masters are ``mtmr``/``mtml``.
``<arm>_tip_m`` is the canonical tool-tip position that models and the sim replay.
"""
from __future__ import annotations

ARMS = ("psm1", "psm2")

# per arm: suffix -> (unit, columns)
ARM_STREAMS: dict[str, tuple[str, list[str]]] = {
    "tip_m": ("m", ["x", "y", "z"]),
    "quat_xyzw": ("1", ["qx", "qy", "qz", "qw"]),
    "rotmat": ("1", [f"r{i}{j}" for i in range(1, 4) for j in range(1, 4)]),  # row-major 3x3
    "linvel_mps": ("m/s", ["vx", "vy", "vz"]),
    "angvel_radps": ("rad/s", ["wx", "wy", "wz"]),
    "jaw_rad": ("rad", ["jaw"]),
    "jaw_vel_radps": ("rad/s", ["jaw_vel"]),
    "jaw_effort": ("N*m", ["jaw_effort"]),
    "joint_pos": ("rad|m", []),  # columns named per arm; prismatic joints in m
    "joint_vel": ("rad/s|m/s", []),
    "joint_effort": ("N*m|N", []),
}

ECM_TIP = "ecm_tip_m"  # (N, 3) endoscope tip position, m
TOOL_DISTANCE = "tool_distance_m"  # (N,) distance between the two tool tips, m

# label streams
GESTURE_LEFT = "gesture_left"  # GRACE SX / PSM2: NH, ST
GESTURE_RIGHT = "gesture_right"  # GRACE DX / PSM1: NH, NP, TB
GESTURE = "gesture"  # JIGSAWS G1..G15 (both arms)

GRACE_LEFT_NAMES = ["NH", "ST"]
GRACE_RIGHT_NAMES = ["NH", "NP", "TB"]
JIGSAWS_NAMES = [f"G{i}" for i in range(1, 16)]


def arm_stream(arm: str, suffix: str) -> str:
    return f"{arm}_{suffix}"


def stream_attrs(name: str) -> dict:
    """Default attrs (unit, columns) for a conventional stream name."""
    for suffix, (unit, cols) in ARM_STREAMS.items():
        if name.endswith("_" + suffix):
            return {"unit": unit, "columns": cols}
    if name == ECM_TIP:
        return {"unit": "m", "columns": ["x", "y", "z"]}
    if name == TOOL_DISTANCE:
        return {"unit": "m", "columns": ["distance"]}
    return {}
