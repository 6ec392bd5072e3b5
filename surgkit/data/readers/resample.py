"""Put several irregularly sampled topics onto one uniform clock.

ROS topics arrive at their own times (the dVRK publishes every ~10 ms, but with
jitter, drops and topic-to-topic offsets).  Models want one time axis, so every
reader of timestamped messages (bags, their CSV exports) builds a list of
:class:`TopicSeries` and calls :func:`resample_topics`:

* the clock runs at ``rate_hz`` over the span that *every* topic covers
  (latest first message to earliest last message), so nothing is extrapolated;
* positions, joint values and velocities are interpolated linearly per column;
* orientations (unit quaternions, x-y-z-w) use spherical linear interpolation
  (scipy's :class:`~scipy.spatial.transform.Slerp`), which keeps them unit
  length and follows the shortest arc between two samples;
* a clock of more than :data:`MAX_CLOCK_FACTOR` times the largest topic's message count is
  refused (a bad timestamp, not a recording);
* gaps (steps over :data:`GAP_FACTOR` times a topic's median step) inside the common span are
  listed in the topic's metadata (``gaps``, ``max_gap_s``, ``gaps_s``: the first
  :data:`GAPS_LISTED` as [start s, length s] on the episode's clock); with ``max_gap_s`` a
  gap longer than that many seconds is refused instead of being interpolated across.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError

# A clock longer than this many times the largest topic's message count is refused: one wrong
# timestamp (a year-2038 stamp, a zero) would otherwise ask for billions of interpolated rows.
MAX_CLOCK_FACTOR = 10.0
# A step between two messages longer than this many times the topic's median step is a gap: the
# values across it are interpolated, so each one is listed in the episode's ``topics`` attribute.
GAP_FACTOR = 5.0
GAPS_LISTED = 20

LINEAR = "linear"
SLERP = "slerp"
RESAMPLE_METHOD = "linear interpolation (positions, joints, velocities); quaternion SLERP (orientations)"


@dataclass
class Field:
    """One quantity of a topic, e.g. the position part of a pose.

    :param name: stream suffix (``pos_m``, ``quat_xyzw``, ``pos``, ``vel`` ...).
    :param values: (n,) or (n, d) samples, one row per message, SI units.
    :param method: :data:`LINEAR` or :data:`SLERP` (values must then be (n, 4) x-y-z-w).
    """

    name: str
    values: np.ndarray
    method: str = LINEAR
    unit: str = ""
    columns: list[str] = field(default_factory=list)


@dataclass
class TopicSeries:
    """The messages of one topic, unpacked into arrays.

    :param topic: the topic (or, for CSV exports, the topic the file holds).
    :param prefix: stream-name prefix, e.g. ``psm2_measured_cp``.
    :param t: (n,) message times in seconds after the reader's epoch (see
        :func:`resample_topics`); readers subtract an integer-nanosecond epoch
        first so that float64 keeps nanosecond resolution.
    :param source: file the series came from (for error messages).
    """

    topic: str
    prefix: str
    t: np.ndarray
    fields: list[Field]
    msgtype: str = ""
    arm: str | None = None
    kind: str = ""  # the prefix after the arm, e.g. "measured_cp", "jaw_measured_js"
    time_source: str = "header"  # "header", "bag" or "mixed"
    frame_id: str = ""
    source: str = ""
    notes: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(len(self.t))


def median_step(t: np.ndarray) -> float:
    """Median time between consecutive samples (s); NaN for fewer than two samples."""
    return float(np.median(np.diff(t))) if len(t) > 1 else float("nan")


def drop_nan_rows(s: TopicSeries, allow_nan: bool) -> TopicSeries:
    """Refuse (or, with ``allow_nan``, drop) messages with a NaN in any field.

    Infinite values are always refused: they are never a plausible measurement.
    """
    bad = ~np.isfinite(s.t)
    for f in s.fields:
        v = np.asarray(f.values, dtype=np.float64).reshape(len(s.t), -1)
        if np.isinf(v).any():
            i = int(np.argmax(np.isinf(v).any(axis=1)))
            raise SurgkitError(f"infinite value in message {i}", path=s.source, field=f"{s.topic} {f.name}")
        nan_rows = np.isnan(v).any(axis=1)
        if nan_rows.any() and not allow_nan:
            i = int(np.argmax(nan_rows))
            raise SurgkitError(f"NaN in message {i} ({int(nan_rows.sum())} messages have NaNs); "
                               "pass --allow-nan to drop those messages", path=s.source,
                               field=f"{s.topic} {f.name}")
        bad |= nan_rows
    if bad.any():
        keep = ~bad
        s.notes["nan_messages_dropped"] = int(bad.sum())
        s.t = s.t[keep]
        for f in s.fields:
            f.values = np.asarray(f.values)[keep]
    return s


def _clean_time(s: TopicSeries) -> TopicSeries:
    """Sort by time and drop repeated stamps (keeping the later message)."""
    t = np.asarray(s.t, dtype=np.float64)
    order = np.argsort(t, kind="stable")
    if np.any(order != np.arange(len(t))):
        s.notes["reordered"] = True
    t = t[order]
    # keep the last of each run of equal times: it is the freshest measurement
    keep = np.ones(len(t), dtype=bool)
    if len(t) > 1:
        keep[:-1] = t[1:] != t[:-1]
    if not keep.all():
        s.notes["duplicate_stamps_dropped"] = int((~keep).sum())
    idx = order[keep]
    s.t = t[keep]
    for f in s.fields:
        f.values = np.asarray(f.values)[idx]
    return s


def check_rate(rate_hz: float) -> float:
    """Refuse a clock rate that is not a positive, finite number of Hz."""
    if not (isinstance(rate_hz, (int, float)) and rate_hz > 0 and math.isfinite(rate_hz)):
        raise SurgkitError(f"rate must be a positive number of Hz, got {rate_hz!r}", field="--rate")
    return float(rate_hz)


def uniform_clock(start: float, end: float, rate_hz: float) -> np.ndarray:
    """Times ``start + k / rate_hz`` for every k that stays within ``[start, end]``."""
    check_rate(rate_hz)
    # a hair of tolerance so an end that falls exactly on a tick is kept despite rounding
    n = int(math.floor((end - start) * rate_hz + 1e-6)) + 1
    return start + np.arange(n, dtype=np.float64) / rate_hz


def interp_linear(t_src: np.ndarray, values: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Linear interpolation of each column of ``values`` (n, ...) at ``t_dst``."""
    v = np.asarray(values, dtype=np.float64)
    flat = v.reshape(len(t_src), -1)
    out = np.empty((len(t_dst), flat.shape[1]), dtype=np.float64)
    for j in range(flat.shape[1]):
        out[:, j] = np.interp(t_dst, t_src, flat[:, j])
    return out.reshape((len(t_dst),) + v.shape[1:])


def slerp_quat(t_src: np.ndarray, quat_xyzw: np.ndarray, t_dst: np.ndarray, *, where: str = "",
               source: str = "") -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (x, y, z, w) at ``t_dst``.

    The sign of each output follows the source sample just before it, so a
    recording that keeps w > 0 (or any other sign convention) keeps it.
    """
    from scipy.spatial.transform import Rotation, Slerp

    q = np.asarray(quat_xyzw, dtype=np.float64)
    with np.errstate(over="ignore"):
        norms = np.linalg.norm(q, axis=1)
    bad = ~(norms >= 1e-9) | ~np.isfinite(norms)  # components near 1e155 and up overflow the length to inf
    if np.any(bad):
        i = int(np.argmax(bad))
        raise SurgkitError(f"quaternion of length {norms[i]:g} in message {i}", path=source or None,
                           field=where or None)
    q = q / norms[:, None]
    out = Slerp(t_src, Rotation.from_quat(q))(t_dst).as_quat()  # scipy uses scalar-last (x, y, z, w)
    ref = q[np.clip(np.searchsorted(t_src, t_dst, side="right") - 1, 0, len(t_src) - 1)]
    flip = np.sum(out * ref, axis=1) < 0
    out[flip] *= -1.0
    return out


@dataclass
class Resampled:
    """Result of :func:`resample_topics`: one clock and every topic's fields on it."""

    time_s: np.ndarray  # (N,) seconds from start_s
    start_s: float  # absolute time of the first tick (epoch_s + the span's start)
    streams: dict[str, np.ndarray]
    stream_attrs: dict[str, dict[str, Any]]
    topics: dict[str, dict[str, Any]]  # per-topic metadata for the episode's attributes


def find_gaps(t: np.ndarray, start: float, end: float) -> tuple[float, list[list[float]]]:
    """Steps of ``t`` over :data:`GAP_FACTOR` x its median step that overlap ``[start, end]``.

    :returns: ``(median step, [[gap start - start, gap length], ...])`` in seconds.
    """
    d = np.diff(t)
    med = float(np.median(d)) if len(d) else float("nan")
    if not len(d) or not med > 0:
        return med, []
    idx = np.flatnonzero((d > GAP_FACTOR * med) & (t[1:] > start) & (t[:-1] < end))
    return med, [[float(t[i] - start), float(d[i])] for i in idx]


def resample_topics(series: Sequence[TopicSeries], rate_hz: float, *, source: str = "",
                    epoch_s: float = 0.0, max_gap_s: float | None = None,
                    max_clock_factor: float = MAX_CLOCK_FACTOR) -> Resampled:
    """Resample every series onto one uniform clock at ``rate_hz`` over their common span.

    :param epoch_s: absolute time (e.g. Unix s) that the series' ``t`` count from;
        only used for the start/end times reported in the metadata.
    :param max_gap_s: refuse a gap between two messages of a topic longer than this (s)
        inside the common span; None: gaps are listed in the metadata only.
    :param max_clock_factor: refuse a clock longer than this many times the largest topic's
        message count.

    :raises SurgkitError: when a topic has fewer than two messages or the topics
        do not overlap in time.
    """
    if not series:
        raise SurgkitError("nothing to resample: no usable topic", path=source or None)
    cleaned = []
    for s in series:
        s = _clean_time(s)
        if s.n < 2:
            raise SurgkitError(f"has {s.n} usable message(s); at least 2 are needed to resample",
                               path=s.source or source or None, field=s.topic)
        cleaned.append(s)
    start = max(float(s.t[0]) for s in cleaned)
    end = min(float(s.t[-1]) for s in cleaned)
    if not end > start:
        spans = ", ".join(f"{s.topic} [{s.t[0]:.3f}, {s.t[-1]:.3f}]" for s in cleaned)
        raise SurgkitError(f"the topics do not overlap in time: {spans}", path=source or None, field="time")
    check_rate(rate_hz)
    n_clock = math.floor((end - start) * rate_hz + 1e-6) + 1
    most = max(s.n for s in cleaned)
    if n_clock > max_clock_factor * most:
        spans = ", ".join(f"{s.topic} [{s.t[0]:.3f}, {s.t[-1]:.3f}] s" for s in cleaned)
        raise SurgkitError(f"the clock would have {n_clock:,} rows at {rate_hz:g} Hz, more than {max_clock_factor:g} "
                           f"x the {most:,} messages of the largest topic: a bad timestamp? (spans {spans})",
                           path=source or None, field="time")
    if max_gap_s is not None and not (max_gap_s > 0):
        raise SurgkitError(f"must be a positive number of seconds, got {max_gap_s!r}", field="--max-gap")
    clock = uniform_clock(start, end, rate_hz)
    time_s = np.arange(len(clock), dtype=np.float64) / rate_hz  # exact k / rate, not clock - start
    streams: dict[str, np.ndarray] = {}
    attrs: dict[str, dict[str, Any]] = {}
    topics: dict[str, dict[str, Any]] = {}
    for s in cleaned:
        med, gaps = find_gaps(s.t, start, end)
        if max_gap_s is not None:
            d = np.diff(s.t)
            over = np.flatnonzero((d > max_gap_s) & (s.t[1:] > start) & (s.t[:-1] < end))
            if len(over):
                k = int(over[0])
                raise SurgkitError(f"a gap of {d[k]:.3f} s without messages at {s.t[k] - start:.3f} s into the "
                                   f"recording, longer than --max-gap {max_gap_s:g} s", path=s.source or source or None,
                                   field=s.topic)
        meta = {"stream_prefix": s.prefix, "msgtype": s.msgtype, "messages": s.n,
                "median_step_s": med, "max_step_s": float(np.max(np.diff(s.t))),
                "start_s": epoch_s + float(s.t[0]), "end_s": epoch_s + float(s.t[-1]), "time_source": s.time_source,
                "gaps": len(gaps), "max_gap_s": max((g[1] for g in gaps), default=0.0), "gaps_s": gaps[:GAPS_LISTED]}
        if s.frame_id:
            meta["frame_id"] = s.frame_id
        meta.update(s.notes)
        topics[s.topic] = meta
        for f in s.fields:
            name = f"{s.prefix}_{f.name}"
            if name in streams:
                raise SurgkitError(f"two topics give the stream {name!r}; pick one with --topics",
                                   path=source or None, field=s.topic)
            if f.method == SLERP:
                v = slerp_quat(s.t, f.values, clock, where=f"{s.topic} {f.name}", source=s.source or source)
            else:
                v = interp_linear(s.t, f.values, clock)
            streams[name] = v
            a: dict[str, Any] = {"unit": f.unit, "columns": list(f.columns), "topic": s.topic,
                                 "resample": f.method, "messages": s.n, "median_step_s": med}
            if s.frame_id:
                a["frame"] = s.frame_id
            attrs[name] = a
    return Resampled(time_s=time_s, start_s=epoch_s + start, streams=streams, stream_attrs=attrs, topics=topics)
