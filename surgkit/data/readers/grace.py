"""GRACE dVRK suturing CSVs (36 columns, per-arm gesture labels) -> surgkit episodes.

Arm mapping (see ``surgkit/data/streams.py``): ``PSM1`` columns are the right arm
(``DX Gesture``) and become ``psm1_*``; ``PSM2`` columns the left arm (``SX Gesture``),
``psm2_*``.  ``jaw1_*`` belongs to PSM1 and ``jaw2_*`` to PSM2: in every labelled
file jaw1 closes (about -0.68 rad) exactly while DX holds the needle (NP, TB) and
jaw2 closes while SX does the suture throw (ST), and ``Distance`` equals
``|PSM1xyz - PSM2xyz|`` to 1e-14 m.

Time: ``Timestamps`` is the video frame counter (+1 per frame at 30 Hz), so
``time_s = (ts - ts[0]) / 30``.  The older export ``raw_unlabelled_*.csv`` has no
gesture or Distance columns and ROS timestamps in nanoseconds; it is read as an
unlabelled episode with ``time_s = (ts - ts[0]) * 1e-9``.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data import streams as S
from surgkit.data.format import Episode, FileWriter, check_unique_ids
from surgkit.data.readers._tables import check_input_file, episode_summary, check_time, label_codes, numeric_block, read_table, require_columns

RATE_HZ = 30.0
SX, DX, TS = "SX Gesture", "DX Gesture", "Timestamps"
# The paper's name for "not holding" (seed 001 calls NH "RN", reaching for the needle).
ALIASES = {"RN": "NH"}


def _arm_columns(k: int) -> dict[str, list[str]]:
    """GRACE columns of PSM``k`` keyed by the surgkit stream suffix."""
    return {
        "tip_m": [f"PSM{k}x", f"PSM{k}y", f"PSM{k}z"],
        "quat_xyzw": [f"PSM{k}_quat_{a}" for a in "xyzw"],
        "linvel_mps": [f"PSM{k}_linearv_{a}" for a in "xyz"],
        "angvel_radps": [f"PSM{k}_angularv_{a}" for a in "xyz"],
        "jaw_rad": [f"jaw{k}_position"],
        "jaw_vel_radps": [f"jaw{k}_velocity"],
        "jaw_effort": [f"jaw{k}_effort"],
    }


KINEMATIC_COLUMNS = [c for k in (1, 2) for cols in _arm_columns(k).values() for c in cols]
LABELLED_COLUMNS = [SX, DX, TS] + KINEMATIC_COLUMNS + ["Distance"]  # the 36 columns
RAW_COLUMNS = [TS] + KINEMATIC_COLUMNS  # the older unlabelled export (33 columns)


def parse_name(path: Path) -> tuple[str, str, str]:
    """(episode id, user, trial) from ``userU_T.csv``; other names keep their stem."""
    stem = path.stem
    m = re.fullmatch(r"user(\w+?)_(\w+)", stem)
    if m:
        return stem, m.group(1), m.group(2)
    m = re.fullmatch(r"raw_unlabelled_([A-Za-z]+)_\w+?_(\d+)", stem)
    if m:  # raw_unlabelled_nic_suture_1: operator "nic", trial 1
        return stem, m.group(1), m.group(2)
    return stem, "unknown", stem


def read_grace(path: str | Path, *, allow_nan: bool = False) -> Episode:
    """Read one GRACE CSV into an :class:`Episode` (one episode per file).

    :param allow_nan: keep NaN cells (and treat empty label cells as unlabelled)
        instead of refusing the file.
    """
    p = check_input_file(path)
    df = read_table(p, sep=",")
    labelled = SX in df.columns or DX in df.columns or "Distance" in df.columns
    require_columns(df, LABELLED_COLUMNS if labelled else RAW_COLUMNS, p)
    eid, user, trial = parse_name(p)

    ts = numeric_block(df, [TS], p)[:, 0]
    check_time(ts, p, TS)
    kin = numeric_block(df, KINEMATIC_COLUMNS, p, allow_nan=allow_nan)
    col = {c: i for i, c in enumerate(KINEMATIC_COLUMNS)}

    streams: dict[str, np.ndarray] = {}
    stream_attrs: dict[str, dict] = {}
    for k, arm in ((1, "psm1"), (2, "psm2")):
        for suffix, cols in _arm_columns(k).items():
            name = S.arm_stream(arm, suffix)
            a = kin[:, [col[c] for c in cols]]
            streams[name] = np.ascontiguousarray(a[:, 0] if a.shape[1] == 1 else a)
            stream_attrs[name] = {**S.stream_attrs(name), "source_columns": cols}

    attrs = {"user": user, "trial": trial, "source_file": p.name, "rate_hz": RATE_HZ,
             "frame": "cart", "task": "suturing", "operator": user}
    labels: dict[str, np.ndarray] = {}
    label_names: dict[str, list[str]] = {}
    if labelled:
        time_s = (ts - ts[0]) / RATE_HZ
        dist = numeric_block(df, ["Distance"], p, allow_nan=allow_nan)[:, 0]
        streams[S.TOOL_DISTANCE] = dist
        stream_attrs[S.TOOL_DISTANCE] = {**S.stream_attrs(S.TOOL_DISTANCE), "source_columns": ["Distance"]}
        for name, column, names in ((S.GESTURE_LEFT, SX, S.GRACE_LEFT_NAMES),
                                    (S.GESTURE_RIGHT, DX, S.GRACE_RIGHT_NAMES)):
            labels[name] = label_codes(df[column], names, p, column, aliases=ALIASES, allow_missing=allow_nan)
            label_names[name] = list(names)
        attrs["time_source"] = "Timestamps frame counter / 30 Hz"
    else:
        # ROS nanosecond stamps; subtract in integer space before scaling to keep precision.
        raw = df[TS].to_numpy()
        time_s = ((raw - raw[0]).astype(np.float64) * 1e-9) if raw.dtype.kind in "iu" else (ts - ts[0]) * 1e-9
        attrs["rate_hz"] = float(round(1.0 / float(np.median(np.diff(time_s))), 3)) if len(time_s) > 1 else RATE_HZ
        # The positions sit within about 0.1 m of the origin, unlike the cart-frame files
        # (y near 1.18 m), so they look like per-arm base frames; the tool distance across two
        # different frames would be meaningless, so none is written.
        attrs["frame"] = "psm_base"
        attrs["time_source"] = "Timestamps ROS ns"
        attrs["labelled"] = 0
    return Episode(id=eid, time_s=time_s, streams=streams, stream_attrs=stream_attrs,
                   labels=labels, label_names=label_names, attrs=attrs)


def expand_inputs(paths: Sequence[str | Path], pattern: str = "*.csv") -> list[Path]:
    """Files as given; a folder stands for its ``pattern`` files in name order."""
    out: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            found = sorted(p.glob(pattern))
            if not found:
                raise SurgkitError(f"folder has no {pattern} files", path=p)
            out.extend(found)
        else:
            out.append(p)
    if not out:
        raise SurgkitError("no input files given")
    return out


def ingest_grace(paths: Sequence[str | Path], out: str | Path, *, force: bool = False,
                 allow_nan: bool = False, compression_level: int = 0) -> dict:
    """Ingest GRACE CSVs (files or folders of them) into one surgkit file.

    Every input is parsed and checked before the output is created, so a bad file
    never leaves a partial ``out``.  ``compression_level`` 0 (default) stores the
    streams uncompressed: gzip saves only ~16 % on these float64 columns (8.3 -> 7.0 MB
    for the six real files) and more than doubles the ingest time.

    :returns: a summary ``{"out", "episodes": [{"id", "frames", "label_counts"}]}``.
    """
    from surgkit.core.progress import track

    files = expand_inputs(paths)
    episodes = [read_grace(f, allow_nan=allow_nan) for f in track(files, description="GRACE")]
    check_unique_ids(episodes, files, hint="rename one file")
    with FileWriter(out, "grace", force=force, compression_level=compression_level) as w:
        for ep in episodes:
            w.add_episode(ep)
    return {"out": str(out), "episodes": [episode_summary(ep) for ep in episodes]}

