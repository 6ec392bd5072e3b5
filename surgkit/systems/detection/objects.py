"""The conveyor's objects: seed 004's three classes and their look-alikes, built from primitives.

Each object is one free body whose frame sits at the centre of its footprint on the surface it
rests on (+z up); its parts are MuJoCo primitives, each with a colour *role* (``body``,
``accent``, ``dark``) that :mod:`surgkit.systems.detection.scene` recolours per image.

Sizes are chosen so that seen whole from the arm's camera (about 0.2 m above the objects'
tops at fovy 59.5 deg, f = 112 px) every object of a class spans more than the paper's 30 x 30 px.

* ``transformer``: a laminated core (box) with two round coils standing on it;
* ``sensor``: an upright cylinder with a cap, a status light and a cable stub;
* ``wheel``: a wide flat tyre with a raised hub and an axle hole.

The distractors share colours and proportions with them but lack what makes the class:
a bare ``block`` (a core without coils), a ``disc`` (a tyre without hub), a ``can`` (a sensor
body without cap or cable), a ``ball`` and a ``bar``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CLASSES = ("transformer", "sensor", "wheel")
DISTRACTORS = ("block", "disc", "can", "ball", "bar")
ROLES = ("body", "accent", "dark")


@dataclass(frozen=True)
class Part:
    """One primitive of an object, in the object's frame.

    :param kind: MuJoCo geom type (``box``, ``cylinder``, ``sphere``, ``capsule``).
    :param size: MuJoCo ``size`` (half extents for a box; radius, half height for a cylinder/capsule).
    :param pos: centre in the object frame (m).
    :param role: colour role.
    :param lying: a cylinder/capsule lying along the object's x axis (else upright).
    """

    kind: str
    size: tuple[float, ...]
    pos: tuple[float, float, float]
    role: str
    lying: bool = False


def _shape(name: str) -> tuple[Part, ...]:
    if name == "transformer":
        return (Part("box", (0.040, 0.032, 0.020), (0, 0, 0.020), "dark"),
                Part("cylinder", (0.017, 0.013), (-0.019, 0, 0.053), "accent"),
                Part("cylinder", (0.017, 0.013), (0.019, 0, 0.053), "accent"),
                Part("box", (0.004, 0.026, 0.003), (0, 0, 0.043), "body"))
    if name == "sensor":
        return (Part("cylinder", (0.031, 0.030), (0, 0, 0.030), "body"),
                Part("cylinder", (0.019, 0.006), (0, 0, 0.066), "dark"),
                Part("sphere", (0.006,), (0.011, 0.011, 0.072), "accent"),
                Part("capsule", (0.006, 0.016), (0.047, 0, 0.012), "dark", lying=True))
    if name == "wheel":
        return (Part("cylinder", (0.046, 0.014), (0, 0, 0.014), "dark"),
                Part("cylinder", (0.024, 0.004), (0, 0, 0.032), "body"),
                Part("cylinder", (0.007, 0.0012), (0, 0, 0.0365), "dark"))
    if name == "block":
        return (Part("box", (0.038, 0.030, 0.022), (0, 0, 0.022), "dark"),)
    if name == "disc":
        return (Part("cylinder", (0.044, 0.012), (0, 0, 0.012), "body"),)
    if name == "can":
        return (Part("cylinder", (0.027, 0.040), (0, 0, 0.040), "body"),)
    if name == "ball":
        return (Part("sphere", (0.030,), (0, 0, 0.030), "accent"),)
    if name == "bar":
        return (Part("capsule", (0.016, 0.040), (0, 0, 0.016), "body", lying=True),)
    raise KeyError(name)


SHAPES: dict[str, tuple[Part, ...]] = {n: _shape(n) for n in CLASSES + DISTRACTORS}

# Palettes per role, RGB in [0, 1]; a drawn colour is jittered around one of these.
PALETTES: dict[str, dict[str, tuple[tuple[float, float, float], ...]]] = {
    "transformer": {"dark": ((0.16, 0.16, 0.18), (0.30, 0.30, 0.34), (0.22, 0.24, 0.30)),
                    "accent": ((0.80, 0.45, 0.18), (0.70, 0.30, 0.12), (0.85, 0.70, 0.25)),
                    "body": ((0.85, 0.85, 0.80), (0.25, 0.25, 0.25))},
    "sensor": {"body": ((0.62, 0.64, 0.68), (0.20, 0.35, 0.70), (0.80, 0.80, 0.78), (0.15, 0.15, 0.15)),
               "dark": ((0.10, 0.10, 0.10), (0.90, 0.90, 0.88), (0.70, 0.10, 0.10)),
               "accent": ((0.1, 0.9, 0.2), (0.95, 0.2, 0.1), (0.95, 0.8, 0.1))},
    "wheel": {"dark": ((0.07, 0.07, 0.08), (0.18, 0.18, 0.20), (0.30, 0.22, 0.15)),
              "body": ((0.75, 0.75, 0.78), (0.85, 0.65, 0.15), (0.75, 0.15, 0.12), (0.20, 0.40, 0.75)),
              "accent": ((0.5, 0.5, 0.5),)},
}
# look-alikes draw from the classes' palettes, so colour alone never tells them apart
_ALL = {r: tuple(c for p in PALETTES.values() for c in p.get(r, ())) for r in ROLES}
for _d in DISTRACTORS:
    PALETTES[_d] = _ALL


def draw_colour(rng: np.random.Generator, name: str, role: str, jitter: float = 0.08) -> np.ndarray:
    """An RGBA colour for part ``role`` of an object of kind ``name``."""
    base = PALETTES[name][role]
    c = np.asarray(base[rng.integers(len(base))]) + rng.uniform(-jitter, jitter, 3)
    return np.append(np.clip(c, 0.0, 1.0), 1.0)


def height(name: str) -> float:
    """Height of the object's top above its resting surface at scale 1 (m)."""
    return max(p.pos[2] + (p.size[0] if p.kind == "sphere" or p.lying else p.size[-1]) for p in SHAPES[name])


def footprint_radius(name: str) -> float:
    """Radius of a vertical cylinder around the object at scale 1 (m), for placing without overlap."""
    r = 0.0
    for p in SHAPES[name]:
        if p.kind == "box":
            ext = float(np.hypot(p.size[0], p.size[1]))
        elif p.lying:
            ext = p.size[0] + p.size[1]
        else:
            ext = p.size[0]
        r = max(r, float(np.hypot(p.pos[0], p.pos[1])) + ext)
    return r


def mjcf_geoms(prefix: str, name: str, density: float = 500.0) -> str:
    """The MJCF ``<geom>`` elements of one object of kind ``name`` (geom names ``<prefix>_g<j>``)."""
    out = []
    for j, p in enumerate(SHAPES[name]):
        size = " ".join(f"{v:.6g}" for v in p.size)
        quat = ' quat="0.7071068 0 0.7071068 0"' if p.lying else ""
        pos = " ".join(f"{v:.6g}" for v in p.pos)
        out.append(f'<geom name="{prefix}_g{j}" type="{p.kind}" size="{size}" pos="{pos}"{quat} '
                   f'density="{density:.6g}" class="object"/>')
    return "".join(out)
