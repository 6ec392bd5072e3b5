"""Constants of the drilling simulator and the seeded draw of one test shell (docs/DRILLING.md).

Everything is SI (metres, seconds, newtons).  :class:`DrillConfig` holds what is fixed for a
run of many shells (geometry, the removal model's constants, success criteria, clocks);
:class:`ShellKind` the material of a kind of shell (pre-training eggshell, the fine-tuning
shell); :func:`sample_shell` draws one shell's disturbances from a seed.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class ShellKind:
    """A kind of shell: its thickness spread, material and colour.

    :param name: ``eggshell`` (pre-training) or ``finetune``.
    :param thickness_mean_m: mean shell thickness (seed 003 §IV-A: eggshell 393 µm).
    :param thickness_sd_m: its standard deviation (§IV-A: ± 6 µm); draws are clipped to ± 3 sd.
    :param cut_rate_mps: the fastest the burr lowers the shell surface under it, m/s.
    :param strength_n_m2: C in the crack limit F_crit = C t_eff^2 (N/m^2).
    :param rgb: base colour of the shell (0..1), jittered per shell.
    """

    name: str
    thickness_mean_m: float
    thickness_sd_m: float
    cut_rate_mps: float
    strength_n_m2: float
    rgb: tuple[float, float, float]


# Pre-training: white hen eggshell, 393 ± 6 µm (§IV-A).
EGGSHELL = ShellKind("eggshell", 393e-6, 6e-6, 1.0e-4, 1.3e8, (0.93, 0.88, 0.78))
# Fine-tuning (§IV-C: another colour, material and thickness): a brown shell, harder to cut and
# more brittle, as thin as a mouse skull and as variable (§IV-A: 347 ± 25 µm).
FINETUNE = ShellKind("finetune", 347e-6, 25e-6, 0.75e-4, 1.1e8, (0.66, 0.45, 0.30))
SHELL_KINDS = {k.name: k for k in (EGGSHELL, FINETUNE)}


@dataclass(frozen=True)
class DrillConfig:
    """Geometry, removal constants, disturbances, success criteria and clocks.

    :param egg_radius_m: radius of the dome (the blunt end of an egg).
    :param burr_radius_m: ball burr, 1 mm diameter (Table I).
    :param window_diameter_m: diameter of the circle the burr's centre follows.
    :param grid_half_m: the depth map covers [-grid_half, grid_half]^2 around the apex.
    :param cell_m: depth-map cell size.
    :param force_n_m3: k_f, force per m^3 of interference the burr has not yet cut (N/m^3).
    :param membrane_limit_m: the burr may reach at most this far below the shell's inner surface.
    :param control_hz: policy rate (one image and one action per tick).
    :param substeps: removal steps per tick (burr position read from MuJoCo each).
    :param physics_dt_s: MuJoCo time step.
    :param servo_hz: bandwidth of the stage's position servos.
    :param time_limit_s: a run not finished by then is a time-out.
    :param idle_s: at the time limit, a burr that removed nothing in the last ``idle_s`` stopped
        cutting (incomplete window) rather than ran out of time (time-out).
    :param stall_s: a burr that has removed nothing for this long (since its last cut, or since the
        start) has stopped cutting: the run ends there as an incomplete window, without waiting
        for the time limit (0: never).
    :param image_px: side-camera image size (64 x 64 x 3, §III-C).
    :param camera_fovy_deg, camera_distance_m, camera_elevation_deg: the side camera.
    :param camera_shift_m, camera_tilt_deg: sd of the per-shell camera-pose shift.
    :param vibration_m: range of the per-shell sd of tool vibration (per axis, per substep).
    :param arm_error_m: amplitude A of a low-precision arm's slow positioning error, which its
        encoders do not see (0: an exact stage; see :meth:`DrillSim.arm_error`).
    """

    egg_radius_m: float = 0.020
    burr_radius_m: float = 0.0005
    shank_radius_m: float = 0.0003
    window_diameter_m: float = 0.003
    grid_half_m: float = 0.0025
    cell_m: float = 0.05e-3
    force_n_m3: float = 1.0e11
    membrane_limit_m: float = 0.08e-3
    through_eps_m: float = 1e-6
    sectors: int = 72
    control_hz: float = 2.0
    substeps: int = 10
    physics_dt_s: float = 0.005
    servo_hz: float = 15.0
    time_limit_s: float = 240.0
    idle_s: float = 10.0
    stall_s: float = 30.0
    image_px: int = 64
    camera_fovy_deg: float = 9.0
    camera_distance_m: float = 0.045
    camera_elevation_deg: float = 25.0
    camera_target_z_m: float = 0.0005
    camera_shift_m: float = 0.3e-3
    camera_tilt_deg: float = 0.5
    vibration_m: tuple[float, float] = (2e-6, 6e-6)
    arm_error_m: float = 0.0

    @property
    def dt_s(self) -> float:
        return 1.0 / self.control_hz

    @property
    def control_rate_hz(self) -> float:
        """The tick rate under the name :mod:`surgkit.sim.video` reads."""
        return self.control_hz

    @property
    def window_radius_m(self) -> float:
        return self.window_diameter_m / 2.0

    def outer_z(self, x: Any, y: Any) -> Any:
        """Height of the intact outer surface at (x, y): a sphere with its apex at z = 0."""
        R = self.egg_radius_m
        return np.sqrt(np.maximum(R * R - np.asarray(x) ** 2 - np.asarray(y) ** 2, 0.0)) - R


@dataclass
class Shell:
    """One drawn test shell: what differs from shell to shell (all seeded).

    :param seed: the draw's seed.
    :param kind: the shell's :class:`ShellKind` name.
    :param thickness_m: this shell's thickness (vertical, uniform over the shell).
    :param rgb: its colour; ``light``: directional light intensity; ``ambient``: headlight.
    :param light_dir: direction of the directional light.
    :param camera_shift_m: (3,) camera position offset; ``camera_rot_deg``: (3,) small rotation.
    :param vibration_m: sd of tool vibration per axis.
    """

    seed: int
    kind: str
    thickness_m: float
    cut_rate_mps: float
    strength_n_m2: float
    rgb: tuple[float, float, float]
    light: float
    ambient: float
    light_dir: tuple[float, float, float]
    camera_shift_m: tuple[float, float, float]
    camera_rot_deg: tuple[float, float, float]
    vibration_m: float
    extra: dict[str, Any] = field(default_factory=dict)

    def attrs(self) -> dict[str, Any]:
        """Flat attributes for an episode (JSON lists for vectors)."""
        d = asdict(self)
        d.pop("extra")
        return {f"shell_{k}": (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def sample_shell(seed: int, kind: ShellKind | str = EGGSHELL, cfg: DrillConfig | None = None) -> Shell:
    """Draw one shell's thickness, colour, lighting, camera shift and vibration from ``seed``."""
    cfg = cfg or DrillConfig()
    kind = SHELL_KINDS[kind] if isinstance(kind, str) else kind
    rng = np.random.default_rng([int(seed), 3003])
    t = kind.thickness_mean_m + kind.thickness_sd_m * float(np.clip(rng.normal(), -3.0, 3.0))
    rgb = np.clip(np.asarray(kind.rgb) * rng.uniform(0.9, 1.08) + rng.normal(0.0, 0.02, 3), 0.0, 1.0)
    az, el = rng.uniform(-0.6, 0.6), rng.uniform(math.radians(50), math.radians(80))
    light_dir = (-math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), -math.sin(el))
    return Shell(
        seed=int(seed), kind=kind.name, thickness_m=float(t), cut_rate_mps=kind.cut_rate_mps,
        strength_n_m2=kind.strength_n_m2, rgb=tuple(float(c) for c in rgb),
        light=float(rng.uniform(0.45, 0.8)), ambient=float(rng.uniform(0.2, 0.4)),
        light_dir=tuple(float(c) for c in light_dir),
        camera_shift_m=tuple(float(c) for c in rng.normal(0.0, cfg.camera_shift_m, 3)),
        camera_rot_deg=tuple(float(c) for c in rng.normal(0.0, cfg.camera_tilt_deg, 3)),
        vibration_m=float(rng.uniform(*cfg.vibration_m)),
    )
