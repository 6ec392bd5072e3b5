"""dVRK Classic ECM kinematics: outer yaw, outer pitch, insertion and roll about the RCM.

The link parameters are the modified Denavit-Hartenberg table of the sawIntuitiveResearchKit
``share/kinematic/ECM.json``.  surgkit ships that table as package data
(``surgkit/sim/data/ecm_classic.json``, read through :mod:`importlib.resources`, so it works
from an installed wheel); :func:`load_ecm` uses it unless given the path of another file in
the saw format, such as ``../shared/realdata/dvrk/kinematics/saw/kinematic/ECM.json``.  Both
are parsed strictly: a damaged file is a one-line error naming the file and the field.

Frames.  The base frame of the chain (frame 0) has its origin at the remote centre of
motion (RCM, the keyhole).  Modified DH (Craig): link i contributes
``RotX(alpha) TransX(A) RotZ(theta) TransZ(D)`` with ``theta = q + offset`` for a revolute
joint and ``D = q + offset`` for a prismatic one.  The tip frame's +z runs along the scope
shaft, out of the lens; the tip sits ``q_insertion + offset_3 + D_4`` (0.7 mm at zero
insertion) beyond the RCM, so the tip always lies on a ray from the keyhole: the RCM
invariant the closed loop relies on.

Scopes: 0 deg (straight, default) and +/-30 deg.  The scope angle tilts the optical axis
away from the shaft axis (see :func:`tip_to_camera`); the arm kinematics are unchanged.
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field, replace
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from surgkit.core.errors import SurgkitError

# The packaged Classic ECM table (package data of surgkit.sim).
PACKAGED_ECM = "data/ecm_classic.json"
PACKAGED_SOURCE = f"surgkit.sim:{PACKAGED_ECM}"


@dataclass(frozen=True)
class DHLink:
    """One modified-DH link; lengths in m, angles in rad."""

    name: str
    alpha: float
    A: float
    theta: float
    D: float
    kind: str  # "revolute" | "prismatic"
    offset: float
    qmin: float
    qmax: float


SCOPES_DEG = (0.0, 30.0, -30.0)


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def homogeneous(R: np.ndarray | None = None, p: np.ndarray | None = None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if p is not None:
        T[:3, 3] = p
    return T


def _tx(a: float) -> np.ndarray:
    return homogeneous(p=np.array([a, 0.0, 0.0]))


def _tz(d: float) -> np.ndarray:
    return homogeneous(p=np.array([0.0, 0.0, d]))


def pre_joint(link: DHLink) -> np.ndarray:
    """The constant transform of a link applied before its joint moves (used to build the MJCF)."""
    T = homogeneous(rot_x(link.alpha)) @ _tx(link.A)
    if link.kind == "prismatic":
        T = T @ homogeneous(rot_z(link.theta)) @ _tz(link.offset)
    return T


def post_joint(link: DHLink) -> np.ndarray:
    """The constant transform of a link applied after its joint (revolute: offset and D)."""
    if link.kind == "revolute":
        return homogeneous(rot_z(link.offset)) @ _tz(link.D)
    return np.eye(4)


def joint_motion(link: DHLink, q: float) -> np.ndarray:
    """The joint's own motion: rotation about or translation along the local z axis."""
    return homogeneous(rot_z(q)) if link.kind == "revolute" else _tz(q)


def snap_angle(a: float, tol: float = 1e-4) -> float:
    """A multiple of pi/2 when ``a`` is within ``tol`` of one, else ``a``.

    The saw files print pi/2 as 1.5708 (4e-6 rad short).  Reading it as the right angle
    the mechanism has keeps the closed-form IK exact; nothing measurable changes.
    """
    k = round(a / (np.pi / 2))
    return float(k * np.pi / 2) if abs(a - k * np.pi / 2) < tol else float(a)


def _snapped(ln: DHLink) -> DHLink:
    off = snap_angle(ln.offset) if ln.kind == "revolute" else ln.offset
    return replace(ln, alpha=snap_angle(ln.alpha), theta=snap_angle(ln.theta), offset=off)


def _strip_json_comments(text: str) -> str:
    """saw kinematic files are JSON with // and /* */ comments."""
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    out = []
    for line in text.splitlines():
        # drop // comments that are not inside a string (the files have no // in strings)
        i = line.find("//")
        out.append(line if i < 0 else line[:i])
    return "\n".join(out)


_LINK_KINDS = ("revolute", "revolute", "prismatic", "revolute")
_NUMBERS = ("alpha", "A", "theta", "D", "offset", "qmin", "qmax")


def parse_ecm_table(text: str, where: str | Path) -> tuple[DHLink, ...]:
    """Parse ECM kinematics (saw JSON, modified DH, // and /* */ comments allowed) into links.

    :param text: the file's text.
    :param where: the file's name, for error messages.
    :raises SurgkitError: one line naming ``where`` and the field for anything malformed.
    """
    try:
        doc = json.loads(_strip_json_comments(text))
    except json.JSONDecodeError as e:
        raise SurgkitError(f"not valid JSON (line {e.lineno}: {e.msg})", path=where) from None
    dh = doc.get("DH") if isinstance(doc, dict) else None
    if not isinstance(dh, dict):
        raise SurgkitError("expected an object with a DH table", path=where, field="DH")
    if dh.get("convention") != "modified":
        raise SurgkitError(f"expected modified DH convention, got {dh.get('convention')!r}", path=where,
                           field="DH.convention")
    raw = dh.get("links")
    if not isinstance(raw, list) or len(raw) != len(_LINK_KINDS):
        raise SurgkitError("expected 4 links (yaw, pitch, insertion, roll)", path=where, field="DH.links")
    links = []
    for i, ln in enumerate(raw):
        at = f"DH.links[{i}]"
        if not isinstance(ln, dict):
            raise SurgkitError("expected an object", path=where, field=at)
        ln = {"offset": 0.0, **ln}
        vals = {}
        for key in ("name", "type", *_NUMBERS):
            if key not in ln:
                raise SurgkitError("missing", path=where, field=f"{at}.{key}")
        for key in _NUMBERS:
            v = ln[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise SurgkitError(f"expected a finite number, got {v!r}", path=where, field=f"{at}.{key}")
            vals[key] = float(v)
        if ln["type"] != _LINK_KINDS[i]:
            raise SurgkitError(f"expected a {_LINK_KINDS[i]} joint, got {ln['type']!r}", path=where,
                               field=f"{at}.type")
        if not vals["qmin"] < vals["qmax"]:
            raise SurgkitError(f"qmin {vals['qmin']} is not below qmax {vals['qmax']}", path=where,
                               field=f"{at}.qmax")
        links.append(DHLink(str(ln["name"]), vals["alpha"], vals["A"], vals["theta"], vals["D"], ln["type"],
                            vals["offset"], vals["qmin"], vals["qmax"]))
    return tuple(links)


def read_saw_json(path: str | Path) -> tuple[DHLink, ...]:
    """Parse an ECM kinematic JSON file (saw format, modified DH) into links.

    :param path: the file.
    :raises SurgkitError: one line naming the file and the field for an unreadable or malformed file.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise SurgkitError(f"cannot read ECM kinematics ({e.__class__.__name__})", path=path) from None
    return parse_ecm_table(text, path)


@lru_cache(maxsize=1)
def classic_links() -> tuple[DHLink, ...]:
    """The packaged Classic ECM table (``surgkit/sim/data/ecm_classic.json``)."""
    text = resources.files("surgkit.sim").joinpath(PACKAGED_ECM).read_text(encoding="utf-8")
    return parse_ecm_table(text, PACKAGED_SOURCE)


@dataclass
class IKResult:
    q: np.ndarray  # (4,) joint command within limits
    clamped: bool  # a joint hit its limit (the pose is only approximated)
    q_unclamped: np.ndarray = field(default_factory=lambda: np.zeros(4))


class EcmKinematics:
    """FK and IK of the 4-DOF ECM in its RCM base frame.

    :param links: the four modified-DH links (yaw, pitch, insertion, roll); default the packaged table.
    :param source: where the numbers came from (a file path, or the packaged table's name).
    """

    def __init__(self, links: tuple[DHLink, ...] | None = None, source: str | None = None):
        if links is None:
            links, source = classic_links(), source or PACKAGED_SOURCE
        self.links = tuple(_snapped(ln) for ln in links)
        self.source = source or "given links"
        self.qmin = np.array([ln.qmin for ln in self.links])
        self.qmax = np.array([ln.qmax for ln in self.links])
        self._pre = [pre_joint(ln) for ln in self.links]
        self._post = [post_joint(ln) for ln in self.links]
        # constants between consecutive joints, so FK is 4 joint motions and 5 fixed products
        self._fixed = [self._pre[0]] + [self._post[i] @ self._pre[i + 1] for i in range(3)] + [self._post[3]]
        # shaft direction d(q1, q2) = A Rz(q1) B Rz(q2) C e_z (insertion and roll do not change it)
        self._dA = self._fixed[0][:3, :3]
        self._dB = self._fixed[1][:3, :3]
        self._dC = (self._fixed[2] @ self._fixed[3])[:3, :3] @ np.array([0.0, 0.0, 1.0])
        # rotation at zero roll: A Rz(q1) B Rz(q2) D with D the fixed rotation down to the tip
        self._rD = (self._fixed[2] @ self._fixed[3] @ self._fixed[4])[:3, :3]
        self._refine = False
        # tip distance from the RCM beyond the insertion joint value (offset_3 + D_4 for the Classic ECM)
        self.insertion_offset_m = float(np.linalg.norm(self.fk(np.array([0.0, 0.0, 0.0, 0.0]))[:3, 3]))
        self._check_structure()

    @property
    def names(self) -> list[str]:
        return [ln.name for ln in self.links]

    def fk(self, q: np.ndarray) -> np.ndarray:
        """4x4 pose of the tip frame in the RCM base frame."""
        q = np.asarray(q, float)
        T = self._fixed[0]
        for i, ln in enumerate(self.links):
            T = T @ joint_motion(ln, q[i]) @ self._fixed[i + 1]
        return T

    def direction(self, q12: np.ndarray) -> np.ndarray:
        """Unit shaft direction (tip z axis) for yaw, pitch (rad)."""
        return self._dA @ rot_z(q12[0]) @ self._dB @ rot_z(q12[1]) @ self._dC

    def _direction_jacobian(self, q12: np.ndarray) -> np.ndarray:
        # d Rz(q)/dq = Rz(q) S with S the skew matrix of e_z
        S = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
        R1, R2 = rot_z(q12[0]), rot_z(q12[1])
        j1 = self._dA @ R1 @ S @ self._dB @ R2 @ self._dC
        j2 = self._dA @ R1 @ self._dB @ R2 @ S @ self._dC
        return np.stack([j1, j2], axis=1)

    def _check_structure(self) -> None:
        # The IK below assumes the Classic ECM layout (dir ~ [s1 c2, -s2, -c1 c2]).
        tests = ([0.3, -0.2], [-0.5, 0.6], [1.0, 0.1])
        if not all(np.allclose(self._angles_from_direction(self.direction(np.array(q))), q, atol=1e-12)
                   for q in tests):
            self._refine = True  # not exact right angles: refine the closed form numerically
        for q12 in tests:
            d = self.direction(np.array(q12))
            if not np.allclose(self._solve_direction(d), q12, atol=1e-8):
                raise SurgkitError("ECM kinematics do not have the Classic yaw/pitch layout", path=self.source)

    def _solve_direction(self, d: np.ndarray) -> tuple[float, float]:
        """Yaw and pitch whose shaft direction is ``d``.

        Closed form for exact right angles, then Gauss-Newton steps because the saw file
        rounds pi/2 to 1.5708 (a 4e-6 rad difference we do not want in a round-trip test).
        """
        q = np.array(self._angles_from_direction(d))
        for _ in range(4 if self._refine else 0):
            r = self.direction(q) - d
            if r @ r < 1e-26:
                break
            J = self._direction_jacobian(q)
            q = q - np.linalg.solve(J.T @ J, J.T @ r)
        return float(q[0]), float(q[1])

    @staticmethod
    def _angles_from_direction(d: np.ndarray) -> tuple[float, float]:
        q2 = math.asin(min(1.0, max(-1.0, -float(d[1]))))
        q1 = math.atan2(float(d[0]), -float(d[2]))
        return q1, q2

    def ik(self, T: np.ndarray) -> IKResult:
        """Joints that put the tip at ``T`` (base frame), clamped into the joint limits.

        Position fixes yaw and pitch (the direction through the RCM) and insertion (the
        distance); the orientation about the shaft fixes roll.  Out-of-range joints are
        clamped one by one, so an unreachable pose gives the nearest pose along each joint.
        """
        p = T[:3, 3]
        dist = math.sqrt(float(p @ p))
        d = p / dist if dist > 1e-9 else T[:3, 2]
        q1, q2 = self._solve_direction(d)
        q3 = dist - self.insertion_offset_m
        R0 = self._dA @ rot_z(q1) @ self._dB @ rot_z(q2) @ self._rD
        M = R0.T @ T[:3, :3]  # the remaining rotation about the shaft
        q4 = math.atan2(M[1, 0], M[0, 0])
        q = np.array([q1, q2, q3, q4])
        qc = np.clip(q, self.qmin, self.qmax)
        return IKResult(q=qc, clamped=bool(np.any(np.abs(qc - q) > 1e-12)), q_unclamped=q)

    def within_limits(self, q: np.ndarray, tol: float = 1e-9) -> bool:
        q = np.asarray(q, float)
        return bool(np.all(q >= self.qmin - tol) and np.all(q <= self.qmax + tol))


def load_ecm(path: str | Path | None = None) -> EcmKinematics:
    """The ECM from a saw ``ECM.json`` at ``path``, else the packaged Classic ECM table.

    :param path: a kinematic file the user chose; parsed strictly (a damaged file is an error,
        never replaced by the packaged table).
    :raises SurgkitError: for a missing or malformed file.
    """
    if path is not None:
        return EcmKinematics(read_saw_json(path), source=str(path))
    return EcmKinematics()


def tip_to_camera(scope_deg: float) -> np.ndarray:
    """Rotation from the ECM tip frame to the OpenCV camera frame (+z optical axis, +y image down).

    The camera is mounted so that at zero roll the image's +x is the tip frame's +y (with
    the scene's ECM base placement this makes image-right the operator's right, see
    ``SceneConfig.ecm_base_yaw_deg``).  A scope angle tilts the optical axis towards the
    image bottom for positive angles ("30 deg down") and towards the top for negative ones
    ("30 deg up"), a rotation about the camera's x axis.
    """
    return rot_z(np.pi / 2) @ rot_x(-np.deg2rad(scope_deg))
