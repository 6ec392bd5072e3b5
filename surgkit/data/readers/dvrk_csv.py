"""Read CSV exports of dVRK topics (one file per topic) into surgkit episodes.

Files are named ``<recording>__<TOPIC>.csv`` where TOPIC is the topic with ``/``
turned into ``_`` (``pitch_exp_traj_01__PSM2_measured_cp.csv`` holds
``/PSM2/measured_cp``).  The files of one recording become one episode, resampled
onto one clock exactly as :mod:`.dvrk_bag` does for the bag, with the same
stream names, so a CSV export and its bag give the same episode.

Columns (a header row is required):

* time: ``stamp_s`` (header stamp; used when non-zero) and/or ``bag_time_s``;
* poses (``*_cp``): ``x,y,z`` (m) and ``qx,qy,qz,qw``;
* twists (``*_cv``): ``vx,vy,vz`` (m/s) and ``wx,wy,wz`` (rad/s);
* joints (``*_js``, ``joint_states``): ``pos0..pos{k-1}``, optional
  ``vel0..`` and ``eff0..`` (the export has no joint names, so the stream
  columns are ``joint0..``).
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data.format import Episode, check_unique_ids
from surgkit.data.readers._tables import numeric_block, read_table, require_columns, where
from surgkit.data.readers.dvrk_bag import build_episode, joint_fields, pose_fields, summary, topic_prefix, twist_fields
from surgkit.data.readers.resample import TopicSeries, check_rate, drop_nan_rows

TIME_COLUMNS = ("stamp_s", "bag_time_s")
POSE_COLUMNS = ["x", "y", "z", "qx", "qy", "qz", "qw"]
TWIST_COLUMNS = ["vx", "vy", "vz", "wx", "wy", "wz"]
_ARM_TOKEN = re.compile(r"^((?:dvrk_)?(?:psm\d+|ecm|mtm[lr]|suj))_(.+)$", re.IGNORECASE)
_PLAIN_DECIMAL = r"\d+(?:\.\d*)?"
MAX_TIME_S = 9_223_372_035  # the last whole second int64 nanoseconds hold (2262-04-11)


def split_name(path: Path) -> tuple[str, str]:
    """(recording, topic) from ``<recording>__<TOPIC>.csv``; a name without ``__`` is its own recording."""
    stem = path.stem
    rec, sep, token = stem.rpartition("__")
    if not sep:
        rec, token = stem, stem
    m = _ARM_TOKEN.match(token)
    topic = f"/{m.group(1)}/{m.group(2)}" if m else f"/{token}"
    return rec, topic


def _time_ns(df, column: str, path: Path, allow_nan: bool) -> tuple[np.ndarray, np.ndarray]:
    """Times of ``column`` as int64 ns and a validity mask (False where NaN and allowed).

    Plain decimals such as ``1644257420.455000401`` are parsed digit by digit so the
    nanoseconds survive (float64 Unix seconds keep only ~0.2 us, float64 ns ~0.3 us).
    """
    s = df[column].astype("string").str.strip()
    if bool(s.str.fullmatch(_PLAIN_DECIMAL).fillna(False).all()):
        parts = s.str.partition(".")
        # int64 ns end in 2262: a longer integer part would overflow (silently, in numpy)
        long = (parts[0].str.len() > 10).to_numpy(dtype=bool)
        sec = np.where(long, 0, pd_int(parts[0].where(~long, "0")))
        if long.any() or (sec > MAX_TIME_S).any():
            r = int(np.argmax(long | (sec > MAX_TIME_S)))
            raise SurgkitError(f"time {str(s.iloc[r])[:40]} s is beyond the year 2262 (int64 nanoseconds)",
                               path=path, field=where(path, r, column))
        frac = pd_int(parts[2].str.slice(0, 9).str.ljust(9, "0"))
        return sec * 1_000_000_000 + frac, np.ones(len(s), dtype=bool)
    # anything else (exponents, signs, junk, blanks): the checked numeric path names bad cells
    v = numeric_block(df.assign(**{column: s}), [column], path, allow_nan=allow_nan)[:, 0]
    ok = np.isfinite(v)
    vv = np.where(ok, v, 0.0)
    far = ok & ((vv < 0) | (vv > MAX_TIME_S))
    if far.any():  # stamps and bag times count from 1970; int64 nanoseconds end in 2262
        r = int(np.argmax(far))
        raise SurgkitError(f"time {v[r]:g} s is outside 0 .. {MAX_TIME_S} s (1970 to 2262)", path=path,
                           field=where(path, r, column))
    return np.where(ok, np.round(np.where(ok, v, 0.0) * 1e9), 0).astype(np.int64), ok


def pd_int(s) -> np.ndarray:
    """A column of digit strings (at most 10 digits) as int64."""
    return s.astype("int64").to_numpy()


def _detect(kind: str, cols: set[str]) -> str:
    if kind.endswith("cp"):
        return "pose"
    if kind.endswith("cv"):
        return "twist"
    if kind.endswith("js") or kind.endswith("joint_states"):
        return "joints"
    if "qw" in cols or "x" in cols:
        return "pose"
    if "vx" in cols or "wx" in cols:
        return "twist"
    if "pos0" in cols:
        return "joints"
    return ""


def _indexed(cols: Sequence[str], stem: str) -> int:
    """Number of columns ``stem0..stem{k-1}`` implied by the highest index present."""
    idx = [int(m.group(1)) for c in cols if (m := re.fullmatch(rf"{stem}(\d+)", c))]
    return max(idx) + 1 if idx else 0


def read_csv_series(path: str | Path, *, allow_nan: bool = False, arm: str | None = None,
                    topic: str | None = None) -> tuple[TopicSeries, int]:
    """Read one topic's CSV export.

    :param arm: arm to assume when the file name has none (e.g. ``psm2``).
    :returns: the series (``t`` still in int64 ns, validity in ``notes["_valid"]``) and its earliest time in ns.
    """
    p = Path(path)
    rec, t_topic = split_name(p)
    topic = topic or t_topic
    prefix, t_arm, kind = topic_prefix(topic)
    if t_arm is None and arm:
        prefix, t_arm, kind = topic_prefix(f"/{arm}{topic}")
    df = read_table(p, sep=",", header=True, dtype={c: str for c in TIME_COLUMNS})
    cols = list(df.columns)
    have = set(cols)
    tcols = [c for c in TIME_COLUMNS if c in have]
    if not tcols:
        raise SurgkitError(f"missing time column (need {' or '.join(TIME_COLUMNS)}); the file has {cols[:12]}",
                           path=p, field="column 'stamp_s'")
    what = _detect(kind, have)
    if what == "pose":
        need = POSE_COLUMNS
    elif what == "twist":
        need = TWIST_COLUMNS
    elif what == "joints":
        k = _indexed(cols, "pos")
        if k == 0:
            raise SurgkitError("missing joint position columns pos0..", path=p, field="column 'pos0'")
        need = [f"pos{j}" for j in range(k)]
        for stem in ("vel", "eff"):
            if _indexed(cols, stem):
                need += [f"{stem}{j}" for j in range(k)]
    else:
        raise SurgkitError("cannot tell what the file holds: expected pose columns x,y,z,qx,qy,qz,qw, "
                           "twist columns vx..wz or joint columns pos0..", path=p, field="header")
    require_columns(df, need, p)
    vals = numeric_block(df, need, p, allow_nan=allow_nan)
    # header stamp when non-zero, else the bag's receive time (as for the bag reader)
    t_ns, ok = _time_ns(df, tcols[0], p, allow_nan)
    use_first = ok & (t_ns > 0)
    if len(tcols) > 1:
        ns2, ok2 = _time_ns(df, tcols[1], p, allow_nan)
        t_ns = np.where(use_first, t_ns, ns2)
        ok = np.where(use_first, ok, ok2)
    n_header = int(use_first.sum()) if tcols[0] == "stamp_s" else 0
    src = "header" if n_header == len(df) else ("bag" if n_header == 0 else "mixed")
    if what == "pose":
        fields = pose_fields(vals[:, :3], vals[:, 3:7])
    elif what == "twist":
        fields = twist_fields(vals[:, :3], vals[:, 3:6])
    else:
        names = [f"joint{j}" for j in range(k)]
        vel = vals[:, k:2 * k] if "vel0" in need else None
        eff = vals[:, -k:] if "eff0" in need else None
        fields = joint_fields(names, vals[:, :k], vel, eff)
    epoch = int(t_ns[ok].min()) if ok.any() else 0
    # t stays int64 ns here; read_recording shifts every topic by one shared epoch
    s = TopicSeries(topic=topic, prefix=prefix, t=t_ns, fields=fields, msgtype=f"csv:{what}", arm=t_arm,
                    kind=kind, time_source=src, source=str(p), notes={"_valid": ok})
    return s, epoch


def group_files(paths: Sequence[str | Path]) -> dict[str, list[Path]]:
    """Group CSV files by recording name (the part before ``__``), keeping the given order."""
    groups: dict[str, list[Path]] = {}
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            found = sorted(p.glob("*.csv"))
            if not found:
                raise SurgkitError("folder has no .csv files", path=p)
            for f in found:
                groups.setdefault(split_name(f)[0], []).append(f)
            continue
        if not p.exists():
            raise SurgkitError("no such file", path=p)
        groups.setdefault(split_name(p)[0], []).append(p)
    return groups


def read_recording(files: Sequence[Path], rate_hz: float = 100.0, *, episode_id: str | None = None,
                   allow_nan: bool = False, arm: str | None = None, max_gap_s: float | None = None) -> Episode:
    """Read the CSV files of one recording as one resampled :class:`Episode`."""
    series: list[TopicSeries] = []
    epochs: list[int] = []
    seen: dict[str, Path] = {}
    for f in files:
        s, ep0 = read_csv_series(f, allow_nan=allow_nan, arm=arm)
        if s.topic in seen:
            raise SurgkitError(f"holds topic {s.topic}, like {seen[s.topic]}", path=f, field="file name")
        seen[s.topic] = f
        series.append(s)
        epochs.append(ep0)
    epoch_ns = min(epochs)
    for s in series:
        valid = s.notes.pop("_valid")
        # subtract in int64 first, then to float: keeps ns resolution
        s.t = np.where(valid, (s.t - epoch_ns).astype(np.float64) / 1e9, np.nan)
        drop_nan_rows(s, allow_nan)
    rec = episode_id or split_name(Path(files[0]))[0]
    src = str(Path(files[0]).parent / f"{rec}__*.csv") if len(files) > 1 else str(files[0])
    extra: dict[str, Any] = {"source_kind": "dvrk-csv", "source_files": [str(f) for f in files]}
    return build_episode(series, rate_hz, episode_id=rec, source_file=src, epoch_s=epoch_ns / 1e9,
                         extra_attrs=extra, max_gap_s=max_gap_s)


def ingest_csvs(paths: Sequence[str | Path], out: str | Path, *, rate_hz: float = 100.0, force: bool = False,
                allow_nan: bool = False, arm: str | None = None, max_gap_s: float | None = None) -> list[dict]:
    """Group CSV exports by recording, read each as one episode and write ``out`` atomically."""
    from surgkit.core.fileio import check_output
    from surgkit.data.format import write_file

    if not paths:
        raise SurgkitError("no CSV files given", field="FILES")
    check_rate(rate_hz)
    check_output(out, force)
    groups = group_files(paths)
    eps = check_unique_ids(read_recording(files, rate_hz, episode_id=rec, allow_nan=allow_nan, arm=arm,
                                          max_gap_s=max_gap_s)
                           for rec, files in groups.items())
    write_file(out, eps, "dvrk-csv", force=force)
    return [summary(ep) for ep in eps]
