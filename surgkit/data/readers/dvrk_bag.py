"""Read dVRK ROS1/ROS2 bags into surgkit episodes (one episode per bag).

The bag is read with ``rosbags`` (no ROS installation needed).  ROS1 bags carry
their message definitions, so they decode without a type store; ROS2 bags that
lack them fall back to the ROS 2 Humble definitions.

Topics understood (``k`` is the arm, e.g. PSM2):

* ``/PSMk/measured_cp``, ``/PSMk/setpoint_cp``: geometry_msgs PoseStamped or
  TransformStamped (also bare Pose/Transform) -> ``<arm>_<kind>_pos_m`` (N, 3)
  and ``<arm>_<kind>_quat_xyzw`` (N, 4);
* ``/PSMk/measured_cv``: TwistStamped/Twist -> ``_linvel_mps``, ``_angvel_radps``;
* ``/PSMk/measured_js``, ``setpoint_js``, ``/PSMk/jaw/measured_js``:
  sensor_msgs JointState -> ``_pos``, ``_vel``, ``_effort`` (N, k) with the joint
  names as ``columns``;
* the dVRK 1.x names (``/dvrk/PSM1/position_cartesian_current``,
  ``state_joint_current`` ..., and ``/dvrk_psm1/joint_states``) map onto the same
  stream names, so old and new recordings look alike downstream.

Message time is the header stamp when it is non-zero, else the time the bag
recorded the message.  Every topic is then resampled onto one clock
(:mod:`.resample`).  Canonical aliases are added for what models and the sim
replay: ``<arm>_tip_m`` (= measured_cp position), ``<arm>_quat_xyzw``,
``<arm>_linvel_mps``, ``<arm>_angvel_radps``, ``<arm>_joint_pos|vel|effort``
and ``<arm>_jaw_rad``.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data.format import Episode, check_unique_ids
from surgkit.data.readers.resample import (LINEAR, RESAMPLE_METHOD, SLERP, Field, TopicSeries, check_rate, drop_nan_rows,
                       resample_topics)

# dVRK 1.x topic leaves -> the dVRK 2 (CRTK) names used for streams
LEGACY_KIND = {
    "position_cartesian_current": "measured_cp",
    "position_cartesian_desired": "setpoint_cp",
    "twist_body_current": "measured_cv",
    "state_joint_current": "measured_js",
    "state_joint_desired": "setpoint_js",
    "state_jaw_current": "jaw_measured_js",
    "state_jaw_desired": "jaw_setpoint_js",
    "joint_states": "measured_js",
}
_ARM_RE = re.compile(r"^(?:dvrk_)?(psm\d+|ecm|mtm[lr]|suj)$", re.IGNORECASE)

POSE_TYPES = {"PoseStamped", "Pose", "TransformStamped", "Transform"}
TWIST_TYPES = {"TwistStamped", "Twist"}
JOINT_TYPES = {"JointState"}
SUPPORTED = sorted(POSE_TYPES | TWIST_TYPES | JOINT_TYPES)

# (kind after the arm, field suffix) -> canonical alias suffix (see surgkit/data/streams.py)
ALIASES = {
    ("measured_cp", "pos_m"): "tip_m",
    ("measured_cp", "quat_xyzw"): "quat_xyzw",
    ("measured_cv", "linvel_mps"): "linvel_mps",
    ("measured_cv", "angvel_radps"): "angvel_radps",
    ("measured_js", "pos"): "joint_pos",
    ("measured_js", "vel"): "joint_vel",
    ("measured_js", "effort"): "joint_effort",
    ("jaw_measured_js", "pos"): "jaw_rad",
    ("jaw_measured_js", "vel"): "jaw_vel_radps",
    ("jaw_measured_js", "effort"): "jaw_effort",
}
ALIAS_ARMS = ("psm", "ecm")  # MTMs are masters: no tool tip to replay


def _sanitize(s: str) -> str:
    return re.sub(r"[^0-9a-zA-Z]+", "_", s).strip("_").lower()


def topic_prefix(topic: str) -> tuple[str, str | None, str]:
    """Stream prefix, arm and kind for a topic.

    ``/PSM2/measured_cp`` -> (``psm2_measured_cp``, ``psm2``, ``measured_cp``);
    ``/dvrk_psm1/joint_states`` -> (``psm1_measured_js``, ``psm1``, ``measured_js``);
    a topic without an arm keeps its whole (sanitised) name and arm ``None``.
    """
    parts = [p for p in topic.split("/") if p]
    arm_i = next((i for i, p in enumerate(parts) if _ARM_RE.match(p)), None)
    if arm_i is None:
        name = _sanitize(topic) or "topic"
        return name, None, name
    arm = _ARM_RE.match(parts[arm_i]).group(1).lower()  # type: ignore[union-attr]
    rest = parts[arm_i + 1:]
    if rest:
        rest[-1] = LEGACY_KIND.get(rest[-1], rest[-1])
    kind = _sanitize("_".join(rest)) or "state"
    return f"{arm}_{kind}", arm, kind


def short_type(msgtype: str) -> str:
    """``geometry_msgs/msg/PoseStamped`` -> ``PoseStamped``."""
    return msgtype.rsplit("/", 1)[-1]


def pose_fields(pos: np.ndarray, quat: np.ndarray) -> list[Field]:
    return [Field("pos_m", pos, LINEAR, "m", ["x", "y", "z"]),
            Field("quat_xyzw", quat, SLERP, "1", ["qx", "qy", "qz", "qw"])]


def twist_fields(lin: np.ndarray, ang: np.ndarray) -> list[Field]:
    return [Field("linvel_mps", lin, LINEAR, "m/s", ["vx", "vy", "vz"]),
            Field("angvel_radps", ang, LINEAR, "rad/s", ["wx", "wy", "wz"])]


def joint_fields(names: list[str], pos: np.ndarray | None, vel: np.ndarray | None,
                 eff: np.ndarray | None) -> list[Field]:
    out = []
    # prismatic joints (dVRK insertion) are in m and m/s, revolute in rad and rad/s
    if pos is not None:
        out.append(Field("pos", pos, LINEAR, "rad|m", list(names)))
    if vel is not None:
        out.append(Field("vel", vel, LINEAR, "rad/s|m/s", list(names)))
    if eff is not None:
        out.append(Field("effort", eff, LINEAR, "N*m|N", list(names)))
    return out


def _stamp_ns(msg: Any) -> int:
    h = getattr(msg, "header", None)
    if h is None:
        return 0
    st = h.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def _frame_id(msg: Any) -> str:
    h = getattr(msg, "header", None)
    return str(getattr(h, "frame_id", "") or "") if h is not None else ""


class _Collector:
    """Accumulates one topic's messages as plain lists, then builds a TopicSeries."""

    def __init__(self, topic: str, msgtype: str, source: str):
        self.topic, self.msgtype, self.source = topic, msgtype, source
        self.kind = short_type(msgtype)
        self.t_ns: list[int] = []
        self.from_header = 0
        self.rows: list[Any] = []
        self.frame_id = ""
        self.names: list[str] | None = None

    def add(self, bag_ns: int, msg: Any) -> None:
        st = _stamp_ns(msg)
        if st > 0:
            self.from_header += 1
            self.t_ns.append(st)
        else:
            self.t_ns.append(bag_ns)
        if not self.frame_id:
            self.frame_id = _frame_id(msg)
        k = self.kind
        if k in ("PoseStamped", "Pose"):
            p = msg.pose if k == "PoseStamped" else msg
            self.rows.append((p.position.x, p.position.y, p.position.z,
                              p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w))
        elif k in ("TransformStamped", "Transform"):
            tr = msg.transform if k == "TransformStamped" else msg
            self.rows.append((tr.translation.x, tr.translation.y, tr.translation.z,
                              tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w))
        elif k in ("TwistStamped", "Twist"):
            tw = msg.twist if k == "TwistStamped" else msg
            self.rows.append((tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y, tw.angular.z))
        else:  # JointState
            i = len(self.rows)
            names = [str(n) for n in msg.name]
            if not self.names:
                self.names = names
            elif names and names != self.names:
                raise SurgkitError(f"joint names change at message {i} ({self.names} then {names})",
                                   path=self.source, field=f"{self.topic} name")
            self.rows.append((np.asarray(msg.position, dtype=np.float64),
                              np.asarray(msg.velocity, dtype=np.float64),
                              np.asarray(msg.effort, dtype=np.float64)))

    def series(self, epoch_ns: int) -> TopicSeries:
        prefix, arm, kind = topic_prefix(self.topic)
        # subtract the epoch in integer ns first: float64 Unix seconds would only resolve ~0.2 us
        t = (np.asarray(self.t_ns, dtype=np.int64) - epoch_ns).astype(np.float64) / 1e9
        n = len(self.t_ns)
        src = "header" if self.from_header == n else ("bag" if self.from_header == 0 else "mixed")
        if self.kind in POSE_TYPES:
            a = np.asarray(self.rows, dtype=np.float64).reshape(n, 7)
            fields = pose_fields(a[:, :3], a[:, 3:])
        elif self.kind in TWIST_TYPES:
            a = np.asarray(self.rows, dtype=np.float64).reshape(n, 6)
            fields = twist_fields(a[:, :3], a[:, 3:])
        else:
            fields = joint_fields(*self._joint_arrays())
        return TopicSeries(topic=self.topic, prefix=prefix, t=t, fields=fields, msgtype=self.msgtype, arm=arm,
                           kind=kind, time_source=src, frame_id=self.frame_id, source=self.source)

    def _joint_arrays(self) -> tuple[list[str], np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        k = len(self.rows[0][0]) if self.rows else 0
        names = self.names if self.names and len(self.names) == k else [f"joint{j}" for j in range(k)]
        out: list[np.ndarray | None] = []
        for part, label in ((0, "position"), (1, "velocity"), (2, "effort")):
            lens = {len(r[part]) for r in self.rows}
            if lens == {0}:
                out.append(None)  # not published (e.g. setpoint_js has no velocity)
                continue
            if len(lens) > 1 or k == 0 or lens != {k}:
                i = next(i for i, r in enumerate(self.rows) if len(r[part]) != (k or len(self.rows[0][part])))
                raise SurgkitError(f"message {i} has {len(self.rows[i][part])} values, "
                                   f"message 0 has {len(self.rows[0][part])} (and {k} positions)",
                                   path=self.source, field=f"{self.topic} {label}")
            out.append(np.stack([r[part] for r in self.rows]))
        if out[0] is None:
            raise SurgkitError("JointState messages without positions", path=self.source,
                               field=f"{self.topic} position")
        return names, out[0], out[1], out[2]


def _bag_paths(path: Path) -> tuple[list[Path], str]:
    """The paths AnyReader wants, and the episode id, for a ROS1 file or ROS2 folder/file."""
    if path.is_dir():
        if not (path / "metadata.yaml").exists():
            raise SurgkitError("folder is not a ROS2 bag (no metadata.yaml)", path=path)
        return [path], path.name
    if path.suffix in (".db3", ".mcap") and (path.parent / "metadata.yaml").exists():
        return [path.parent], path.parent.name
    return [path], path.stem


def _parse_topics(topics: Sequence[str] | None) -> list[str] | None:
    if not topics:
        return None
    out = []
    for t in topics:
        for part in str(t).split(","):
            part = part.strip()
            if part:
                out.append(part if part.startswith("/") else "/" + part)
    return out or None


def read_bag_series(path: str | Path, topics: Sequence[str] | None = None, *,
                    allow_nan: bool = False) -> tuple[list[TopicSeries], dict[str, Any]]:
    """Read the usable topics of one bag.

    :param topics: topics to keep (default: every topic of a supported type).
    :returns: the series (times in s after ``epoch_s``) and
        ``{"episode_id", "skipped_topics", "bag_topics", "epoch_s"}``.
    :raises SurgkitError: missing, empty or corrupt bag; a requested topic that is
        not in the bag or has an unsupported type; no usable topic.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    p = Path(path)
    if not p.exists():
        raise SurgkitError("no such file or folder", path=p)
    if p.is_file() and p.stat().st_size == 0:
        raise SurgkitError("file is empty", path=p)
    paths, eid = _bag_paths(p)
    want = _parse_topics(topics)
    src = str(p)
    collectors: dict[str, _Collector] = {}
    skipped: dict[str, str] = {}
    bag_topics: dict[str, str] = {}
    try:
        # ROS1 bags embed their definitions; the default store is only used when a bag has none
        reader = AnyReader(paths, default_typestore=get_typestore(
            Stores.ROS2_HUMBLE if paths[0].suffix != ".bag" else Stores.ROS1_NOETIC))
        with reader:
            for c in reader.connections:
                bag_topics[c.topic] = c.msgtype
            if want is not None:
                missing = [t for t in want if t not in bag_topics]
                if missing:
                    raise SurgkitError(f"topic not in the bag; it has {sorted(bag_topics)}", path=p,
                                       field=missing[0])
                bad = [t for t in want if short_type(bag_topics[t]) not in SUPPORTED]
                if bad:
                    raise SurgkitError(f"has type {bag_topics[bad[0]]}, which surgkit cannot read "
                                       f"(it reads {', '.join(SUPPORTED)})", path=p, field=bad[0])
            conns = []
            for c in reader.connections:
                if want is not None and c.topic not in want:
                    continue
                if short_type(c.msgtype) not in SUPPORTED:
                    skipped[c.topic] = f"unsupported type {c.msgtype}"
                    continue
                conns.append(c)
                collectors.setdefault(c.topic, _Collector(c.topic, c.msgtype, src))
            if conns:
                for c, bag_ns, raw in reader.messages(connections=conns):
                    collectors[c.topic].add(int(bag_ns), reader.deserialize(raw, c.msgtype))
    except SurgkitError:
        raise
    except Exception as e:  # rosbags raises many kinds on damaged input (ReaderError, struct, zlib, ...)
        msg = " ".join(str(e).split()) or e.__class__.__name__
        raise SurgkitError(f"cannot read bag (corrupt or truncated?): {msg[:200]}", path=p) from None
    series = []
    epoch_ns = min((min(c.t_ns) for c in collectors.values() if c.t_ns), default=0)
    for topic, col in collectors.items():
        if len(col.t_ns) < 2:
            if want is not None:
                raise SurgkitError(f"has {len(col.t_ns)} message(s); at least 2 are needed", path=p, field=topic)
            skipped[topic] = f"{len(col.t_ns)} message(s)"
            continue
        series.append(drop_nan_rows(col.series(epoch_ns), allow_nan))
    if not series:
        have = ", ".join(f"{t} ({ty})" for t, ty in sorted(bag_topics.items())) or "no topics"
        raise SurgkitError(f"no usable topic: the bag has {have}; surgkit reads "
                           f"{', '.join(SUPPORTED)} with at least 2 messages", path=p)
    return series, {"episode_id": eid, "skipped_topics": skipped, "bag_topics": bag_topics,
                    "epoch_s": epoch_ns / 1e9}


def build_episode(series: list[TopicSeries], rate_hz: float, *, episode_id: str, source_file: str,
                  epoch_s: float = 0.0, extra_attrs: dict[str, Any] | None = None,
                  max_gap_s: float | None = None) -> Episode:
    """Resample ``series`` onto one clock and wrap the result as an :class:`Episode`.

    :param max_gap_s: refuse a gap between messages longer than this (s); gaps are listed in
        the ``topics`` attribute and counted in ``gaps`` either way.
    """
    r = resample_topics(series, rate_hz, source=source_file, epoch_s=epoch_s, max_gap_s=max_gap_s)
    streams, sattrs = dict(r.streams), dict(r.stream_attrs)
    # canonical aliases (surgkit/data/streams.py) so models and the sim find the tip by one name
    for s in series:
        if not s.arm or not s.arm.startswith(ALIAS_ARMS):
            continue
        for f in s.fields:
            suffix = ALIASES.get((s.kind, f.name))
            if suffix is None:
                continue
            alias = f"{s.arm}_{suffix}"
            src_name = f"{s.prefix}_{f.name}"
            if alias in streams or src_name not in streams:
                continue
            streams[alias] = streams[src_name]
            sattrs[alias] = {**sattrs[src_name], "alias_of": src_name}
    arms = sorted({s.arm for s in series if s.arm})
    frame = next((s.frame_id for s in series if s.kind.endswith("_cp") and s.frame_id), "") or "cart"
    attrs: dict[str, Any] = {
        "user": "", "trial": "", "source_file": source_file, "rate_hz": float(rate_hz), "frame": frame,
        "arm": ",".join(arms), "resample_method": RESAMPLE_METHOD,
        "start_time_unix_s": r.start_s, "topics": r.topics,
        "message_counts": {t: m["messages"] for t, m in r.topics.items()},
        "median_step_s": {t: m["median_step_s"] for t, m in r.topics.items()},
        "gaps": {t: m["gaps"] for t, m in r.topics.items()},
        "max_gap_s": {t: m["max_gap_s"] for t, m in r.topics.items()},
    }
    attrs.update(extra_attrs or {})
    return Episode(id=episode_id, time_s=r.time_s, streams=streams, stream_attrs=sattrs, attrs=attrs)


def read_bag(path: str | Path, rate_hz: float = 100.0, topics: Sequence[str] | None = None, *,
             allow_nan: bool = False, max_gap_s: float | None = None) -> Episode:
    """Read one ROS1 ``.bag`` or ROS2 bag folder as one resampled :class:`Episode`."""
    series, info = read_bag_series(path, topics, allow_nan=allow_nan)
    extra = {"source_kind": "dvrk-bag"}
    if info["skipped_topics"]:
        extra["skipped_topics"] = info["skipped_topics"]
    return build_episode(series, rate_hz, episode_id=info["episode_id"], source_file=str(path),
                         epoch_s=info["epoch_s"], extra_attrs=extra, max_gap_s=max_gap_s)


def ingest_bags(paths: Sequence[str | Path], out: str | Path, *, rate_hz: float = 100.0,
                topics: Sequence[str] | None = None, force: bool = False, allow_nan: bool = False,
                max_gap_s: float | None = None) -> list[dict]:
    """Read each bag as one episode and write them to ``out`` atomically.

    :returns: one summary dict per episode (id, frames, duration_s, topics).
    """
    from surgkit.core.fileio import check_output
    from surgkit.data.format import write_file

    check_rate(rate_hz)
    check_output(out, force)
    eps = check_unique_ids(read_bag(p, rate_hz, topics, allow_nan=allow_nan, max_gap_s=max_gap_s) for p in paths)
    write_file(out, eps, "dvrk-bag", force=force)
    return [summary(ep) for ep in eps]


def summary(ep: Episode) -> dict:
    n = ep.n
    return {"id": ep.id, "frames": n, "duration_s": float(ep.time_s[-1] - ep.time_s[0]) if n else 0.0,
            "rate_hz": ep.attrs.get("rate_hz"), "message_counts": ep.attrs.get("message_counts", {}),
            "median_step_ms": {t: 1e3 * v for t, v in ep.attrs.get("median_step_s", {}).items()},
            "streams": sorted(ep.streams)}
