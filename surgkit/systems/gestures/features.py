"""Per-arm gesture features and windows (seed 001 §II-A.2).

GRACE feeds each arm's LSTM a 5 x 17 window sampled at 30 Hz. Per arm the 17
columns are::

    tip xyz (3) | quaternion xyzw (4) | linear velocity (3) | angular velocity (3) |
    jaw position, jaw velocity, jaw effort (3) | distance between the tool tips (1)

JIGSAWS has no jaw effort and stores the rotation as a 3x3 matrix, so its per-arm
feature is 16 columns: xyz, the rotation converted to a quaternion, linear and
angular velocity, gripper angle and gripper rate, plus the tip-to-tip distance.
The JIGSAWS model uses both slave arms at once (psm1 = slave right, psm2 = slave
left) with the shared distance column appended once: 2 x 15 + 1 = 31 columns.

Positions inside every window are made relative to the window's first sample
(the paper removes "the tool's initial position" so a gesture does not depend on
where in the workspace it happens). Standardisation statistics (per column, over
all training windows after that subtraction) travel in the checkpoint.

Everything here is causal: a stream that has to be derived (a quaternion from a
rotation matrix, a jaw rate, the tool distance) only uses the current and the
previous sample, so the offline arrays and the online per-frame rows agree
exactly.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from surgkit.data import streams as S
from surgkit.core.errors import SurgkitError

ARM_OF_SIDE = {"right": "psm1", "left": "psm2"}
SIDE_OF_ARM = {v: k for k, v in ARM_OF_SIDE.items()}

# per-arm groups: (stream suffix, width)
GRACE_GROUPS: list[tuple[str, int]] = [
    ("tip_m", 3), ("quat_xyzw", 4), ("linvel_mps", 3), ("angvel_radps", 3),
    ("jaw_rad", 1), ("jaw_vel_radps", 1), ("jaw_effort", 1),
]
JIGSAWS_GROUPS: list[tuple[str, int]] = [g for g in GRACE_GROUPS if g[0] != "jaw_effort"]
GROUPS = {"grace": GRACE_GROUPS, "jigsaws": JIGSAWS_GROUPS}

# every stream the features read or derive from
_SOURCE_SUFFIXES = ("tip_m", "quat_xyzw", "rotmat", "linvel_mps", "angvel_radps", "jaw_rad", "jaw_vel_radps",
                    "jaw_effort")

# the label stream each side trains on by default
DEFAULT_LABEL = {"right": S.GESTURE_RIGHT, "left": S.GESTURE_LEFT, "both": S.GESTURE}


@dataclass
class FeatureSpec:
    """Which columns go into a window and how they are normalised.

    :param arms: arm prefixes in column order, e.g. ``("psm1",)`` or ``("psm1", "psm2")``.
    :param groups: ``"grace"`` (17 per arm incl. jaw effort) or ``"jigsaws"`` (16, no effort).
    :param window: window length k in samples (30 Hz in GRACE and JIGSAWS).
    :param relative: subtract the window's first tip position from its tip positions.
    :param standardise: z-score every column with training statistics.
    :param rate_hz: sample rate the features are computed at (used for derived rates).
    """

    arms: tuple[str, ...] = ("psm1",)
    groups: str = "grace"
    window: int = 5
    relative: bool = True
    standardise: bool = True
    rate_hz: float = 30.0
    mean: list[float] | None = field(default=None)
    std: list[float] | None = field(default=None)

    def __post_init__(self) -> None:
        self.arms = tuple(self.arms)
        if self.groups not in GROUPS:
            raise SurgkitError(f"unknown feature groups {self.groups!r}; choose grace or jigsaws", field="groups")
        if self.window < 1:
            raise SurgkitError(f"window must be >= 1, got {self.window}", field="--window")

    @property
    def columns(self) -> list[str]:
        cols = []
        for arm in self.arms:
            for suffix, width in GROUPS[self.groups]:
                attrs = S.stream_attrs(f"{arm}_{suffix}")
                names = attrs.get("columns") or [str(i) for i in range(width)]
                cols += [f"{arm}_{suffix}.{c}" for c in names[:width]]
        cols.append(f"{S.TOOL_DISTANCE}.distance")
        return cols

    @property
    def n_features(self) -> int:
        return len(self.columns)

    @property
    def tip_columns(self) -> np.ndarray:
        """Indices of the tip xyz columns (the ones made window-relative)."""
        return np.array([i for i, c in enumerate(self.columns) if c.split(".")[0].endswith("_tip_m")], dtype=int)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "FeatureSpec":
        return cls(**dict(d))


def detect_groups(names: Sequence[str], arms: Sequence[str]) -> str:
    """GRACE features when jaw effort is there for every arm, JIGSAWS features otherwise."""
    return "grace" if all(f"{a}_jaw_effort" in names for a in arms) else "jigsaws"


def _quat_from_rotmat(r: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    m = np.asarray(r, dtype=np.float64).reshape(-1, 3, 3)
    # nearest rotation first: recorded matrices are not exactly orthonormal
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    u[:, :, -1] *= d[:, None]
    q = Rotation.from_matrix(u @ vt).as_quat()
    # one sign per rotation (w >= 0) so the same pose always gives the same feature
    q[q[:, 3] < 0] *= -1
    return q


def _backward_rate(x: np.ndarray, rate_hz: float) -> np.ndarray:
    """Causal finite difference (x[t] - x[t-1]) * rate; zero at t = 0."""
    v = np.zeros_like(x, dtype=np.float64)
    if len(x) > 1:
        v[1:] = np.diff(x, axis=0) * rate_hz
    return v


def raw_features(streams: Mapping[str, np.ndarray], spec: FeatureSpec, *, where: str = "episode") -> np.ndarray:
    """(N, D) raw feature rows of one episode (before windowing), float32.

    ``streams`` maps stream names to (N, ...) arrays. Missing derivable streams are
    derived causally; a stream that can be neither read nor derived is an error
    naming the stream.
    """
    cols = []
    n = None
    for arm in spec.arms:
        for suffix, width in GROUPS[spec.groups]:
            name = f"{arm}_{suffix}"
            a = streams.get(name)
            if a is None and suffix == "quat_xyzw" and f"{arm}_rotmat" in streams:
                a = _quat_from_rotmat(streams[f"{arm}_rotmat"])
            if a is None and suffix == "jaw_vel_radps" and f"{arm}_jaw_rad" in streams:
                a = _backward_rate(np.asarray(streams[f"{arm}_jaw_rad"], dtype=np.float64), spec.rate_hz)
            if a is None and suffix == "linvel_mps" and f"{arm}_tip_m" in streams:
                a = _backward_rate(np.asarray(streams[f"{arm}_tip_m"], dtype=np.float64), spec.rate_hz)
            if a is None:
                raise SurgkitError(f"missing stream {name!r} needed by the gesture features", path=where, field=name)
            a = np.asarray(a, dtype=np.float64).reshape(len(a), -1)
            if a.shape[1] != width:
                raise SurgkitError(f"stream has {a.shape[1]} columns, expected {width}", path=where, field=name)
            if suffix == "quat_xyzw" and spec.groups == "jigsaws":
                # q and -q are one rotation; JIGSAWS trials of one surgeon come with either sign
                # (e.g. F001 vs F004), so use one sign per rotation (w >= 0), frame by frame
                a = np.where(a[:, 3:4] < 0, -a, a)
            n = len(a) if n is None else n
            cols.append(a)
    d = streams.get(S.TOOL_DISTANCE)
    if d is None:
        tips = [streams.get(f"{a}_tip_m") for a in S.ARMS]
        if any(t is None for t in tips):
            raise SurgkitError("missing stream 'tool_distance_m' (and cannot derive it from both tips)",
                               path=where, field=S.TOOL_DISTANCE)
        d = np.linalg.norm(np.asarray(tips[0], float) - np.asarray(tips[1], float), axis=1)
    cols.append(np.asarray(d, dtype=np.float64).reshape(-1, 1))
    lens = {len(c) for c in cols}
    if len(lens) != 1:
        raise SurgkitError(f"feature streams have different lengths {sorted(lens)}", path=where)
    x = np.concatenate(cols, axis=1)
    if not np.all(np.isfinite(x)):
        bad = int(np.argwhere(~np.isfinite(x))[0][0])
        raise SurgkitError(f"non-finite feature value at row {bad}", path=where, field="features")
    return x.astype(np.float32)


def episode_streams(f, eid: str, spec: FeatureSpec) -> dict[str, np.ndarray]:
    """Read the streams the spec may need from an open :class:`SurgFile`."""
    have = set(f.stream_names(eid))
    want = {S.TOOL_DISTANCE} | {f"{a}_{s}" for a in S.ARMS for s in _SOURCE_SUFFIXES}
    return {name: f.stream(eid, name) for name in sorted(want & have)}


def windows(x: np.ndarray, spec: FeatureSpec, ends: np.ndarray | None = None) -> np.ndarray:
    """(M, k, D) causal windows ending at ``ends`` (default every frame), not yet standardised.

    Frames before the first full window are padded by repeating the first row, so an
    online system has an output from its very first frame (zero velocity in the pad).
    """
    k = spec.window
    if ends is None:
        ends = np.arange(len(x))
    pad = np.concatenate([np.repeat(x[:1], k - 1, axis=0), x], axis=0) if k > 1 else x
    idx = ends[:, None] + np.arange(k)[None, :]  # pad shifts indices by k-1
    w = pad[idx].astype(np.float32)
    if spec.relative:
        tc = spec.tip_columns
        w[:, :, tc] -= w[:, :1, tc]
    return w


def fit_norm(w: np.ndarray, spec: FeatureSpec) -> None:
    """Store per-column mean/std of training windows in ``spec`` (std floored to avoid /0)."""
    flat = w.reshape(-1, w.shape[-1]).astype(np.float64)
    mean = flat.mean(0)
    std = flat.std(0)
    std[std < 1e-8] = 1.0
    spec.mean, spec.std = mean.tolist(), std.tolist()


def normalise(w: np.ndarray, spec: FeatureSpec) -> np.ndarray:
    if not spec.standardise or spec.mean is None:
        return w
    mean = np.asarray(spec.mean, np.float32)
    std = np.asarray(spec.std, np.float32)
    return ((w - mean) / std).astype(np.float32)


class OnlineWindow:
    """Per-frame (causal) feature rows and windows for a live system.

    ``push(obs)`` takes one observation dict of stream values for the current
    frame and returns the current standardised (k, D) window. Derived streams use
    the previous pushed frame only, exactly as :func:`raw_features` does offline.
    """

    def __init__(self, spec: FeatureSpec):
        self.spec = spec
        self._tc = spec.tip_columns
        self._keys = {S.TOOL_DISTANCE} | {f"{a}_{s}" for a in S.ARMS for s in _SOURCE_SUFFIXES}
        self.reset()

    def reset(self) -> None:
        self._rows: list[np.ndarray] = []
        self._prev: dict[str, np.ndarray] = {}

    def _row(self, obs: Mapping[str, Any]) -> np.ndarray:
        cur: dict[str, np.ndarray] = {}
        for k in self._keys:
            v = obs.get(k)
            if v is not None:
                cur[k] = np.asarray(v, dtype=np.float64).reshape(1, -1)
        # derived rates need the previous frame: feed a two-row history and keep the last row
        if self._prev:
            two = {k: np.concatenate([self._prev[k], cur[k]]) for k in cur if k in self._prev}
            x = raw_features(two, self.spec, where="obs")[-1]
        else:
            x = raw_features(cur, self.spec, where="obs")[-1]
        self._prev = cur
        return x

    def push(self, obs: Mapping[str, Any]) -> np.ndarray:
        row = self._row(obs)
        k = self.spec.window
        if not self._rows:
            self._rows = [row] * k  # same padding as offline windows()
        else:
            self._rows = self._rows[1:] + [row]
        w = np.stack(self._rows)[None].astype(np.float32)
        if self.spec.relative:
            w[:, :, self._tc] -= w[:, :1, self._tc]
        return normalise(w, self.spec)[0]
