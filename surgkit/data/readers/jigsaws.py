"""JIGSAWS kinematics (76 whitespace-separated columns), transcriptions and meta file.

Column map (``Suturing/readme.txt``, 1-based): 1-19 master left, 20-38 master right,
39-57 slave left, 58-76 slave right; each block of 19 is tooltip xyz (3), rotation
matrix (9), linear velocity (3), rotational velocity (3), gripper angle (1).

Streams (``surgkit/data/streams.py``): master left/right -> ``mtml_*``/``mtmr_*``,
slave left -> ``psm2_*``, slave right -> ``psm1_*``, each with ``_tip_m``,
``_rotmat`` (N, 9, row-major as recorded), ``_quat_xyzw`` (from the orthonormalised
matrix), ``_linvel_mps``, ``_angvel_radps`` and ``_jaw_rad`` (gripper angle).

The nine R values are read row-major: with that reading the finite-difference
spatial angular velocity ``dR/dt R^T`` correlates positively with the recorded
rotational velocity on every arm (reading them column-major flips its sign).

Transcriptions ``start end Gk`` use 1-based inclusive frame numbers; they become the
``gesture`` label (code k-1, names G1..G15) and frames outside every segment are -1.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data import streams as S
from surgkit.data.format import Episode, FileWriter
from surgkit.data.readers._tables import WHITESPACE, check_input_file, episode_summary, numeric_block, read_table, where

RATE_HZ = 30.0
N_COLUMNS = 76
TASKS = ("Suturing", "Knot_Tying", "Needle_Passing")
# (stream prefix, first 0-based column) in file order
ARMS = (("mtml", 0), ("mtmr", 19), ("psm2", 38), ("psm1", 57))
# offsets inside one 19-column block
BLOCK = {"tip_m": (0, 3), "rotmat": (3, 12), "linvel_mps": (12, 15), "angvel_radps": (15, 18), "jaw_rad": (18, 19)}
GRS_ITEMS = ("respect_for_tissue", "suture_needle_handling", "time_and_motion", "flow_of_operation",
             "overall_performance", "quality_of_final_product")


# --------------------------------------------------------------------------- layout

def find_layout(root: str | Path, task: str = "Suturing") -> dict:
    """Locate the kinematics files, transcriptions folder and meta file of ``task``.

    Accepts the JIGSAWS root (``<root>/<task>/kinematics/AllGestures``), a task
    folder (``<root>/kinematics/AllGestures``) or a flat folder of ``<task>_*.txt``
    files such as ``other_tasks/`` (also looked for as ``<root>/other_tasks``).
    """
    root = Path(root)
    if not root.exists():
        raise SurgkitError("no such folder", path=root)
    if not root.is_dir():
        raise SurgkitError("expected the JIGSAWS folder, got a file", path=root)
    pat = re.compile(rf"{re.escape(task)}_([A-Za-z])(\d+)\.txt")
    for kin_dir, task_root in ((root / task / "kinematics" / "AllGestures", root / task),
                               (root / "kinematics" / "AllGestures", root),
                               (root / "other_tasks", root / "other_tasks"),
                               (root, root)):
        if not kin_dir.is_dir():
            continue
        files = sorted(f for f in kin_dir.iterdir() if pat.fullmatch(f.name))
        if files:
            tr = task_root / "transcriptions"
            meta = task_root / f"meta_file_{task}.txt"
            return {"kinematics": files, "transcriptions": tr if tr.is_dir() else None,
                    "meta": meta if meta.is_file() else None, "pattern": pat}
    raise SurgkitError(f"no {task}_<surgeon><trial>.txt kinematics found (looked in {task}/kinematics/AllGestures, "
                       "kinematics/AllGestures, other_tasks/ and the folder itself)", path=root, field="--task")


def read_meta(path: Path) -> dict[str, dict]:
    """``meta_file_<task>.txt`` -> {trial name: {skill_level, grs, grs_<item>...}}."""
    out: dict[str, dict] = {}
    text = path.read_text(encoding="utf-8", errors="replace")
    for lineno, line in enumerate(text.splitlines(), 1):
        if "\x00" in line:  # HDF5 strings cannot hold it, and no meta file has one
            raise SurgkitError("holds a NUL character", path=path, field=f"line {lineno}")
        parts = line.split()
        if not parts:
            continue
        if len(parts) < 3:
            raise SurgkitError(f"expected 'name skill GRS [6 scores]', got {len(parts)} fields",
                               path=path, field=f"line {lineno}")
        try:
            scores = [int(v) for v in parts[2:]]
            if any(abs(v) >= 2 ** 31 for v in scores):  # an HDF5 attribute holds a 32/64-bit integer
                raise ValueError
        except ValueError:
            raise SurgkitError(f"GRS scores must be integers, got {parts[2:]}", path=path,
                               field=f"line {lineno}") from None
        rec: dict = {"skill_level": parts[1], "grs": scores[0]}
        for item, v in zip(GRS_ITEMS, scores[1:]):
            rec[f"grs_{item}"] = v
        out[parts[0]] = rec
    return out


def read_transcription(path: Path, n_frames: int) -> np.ndarray:
    """Per-frame gesture codes (-1 outside segments) from ``start end Gk`` lines."""
    codes = np.full(n_frames, -1, dtype=np.int16)
    text = check_input_file(path).read_text(encoding="utf-8", errors="replace")
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        where = f"line {lineno}"
        if len(parts) != 3:
            raise SurgkitError(f"expected 'start end G<k>', got {line.strip()!r}", path=path, field=where)
        try:
            start, end = int(parts[0]), int(parts[1])
        except ValueError:
            raise SurgkitError(f"frame numbers must be integers, got {line.strip()!r}", path=path,
                               field=where) from None
        name = parts[2]
        if name not in S.JIGSAWS_NAMES:
            raise SurgkitError(f"unknown gesture {name!r}; expected G1..G15", path=path, field=where)
        if start < 1 or end < start:
            raise SurgkitError(f"bad segment {start}-{end} (frames start at 1 and end >= start)",
                               path=path, field=where)
        if end > n_frames:
            raise SurgkitError(f"segment {start}-{end} is outside the kinematics frame range 1-{n_frames}",
                               path=path, field=where)
        seg = codes[start - 1:end]
        if (seg >= 0).any():
            raise SurgkitError(f"segment {start}-{end} overlaps an earlier segment", path=path, field=where)
        seg[:] = S.JIGSAWS_NAMES.index(name)
    return codes


# --------------------------------------------------------------------------- rotations

def orthonormalise(rot9: np.ndarray, tol: float = 1e-7, max_iter: int = 12) -> np.ndarray:
    """Nearest rotation matrices of (N, 9) row-major, nearly orthonormal matrices.

    Newton's iteration for the polar factor, ``X <- (X + X^-T) / 2``, converges
    quadratically to the same matrix as the SVD (Procrustes) solution; recorded
    JIGSAWS matrices are off by up to about 1e-3, so two steps reach 1e-12.  The
    error after a step is about the square of that step, hence the stop at a step
    below ``tol`` = 1e-7 (remaining error ~1e-14).
    ``X^-T`` is the cofactor matrix over the determinant, written out on flat
    columns so the whole file is a handful of vector operations.
    """
    # (9, N): each matrix entry contiguous in memory, so the arithmetic streams.
    x = np.array(np.asarray(rot9, dtype=np.float64).T, order="C", copy=True)
    cof = np.empty_like(x)
    # huge entries overflow to inf/NaN on the way: the determinant check catches them, quietly
    with np.errstate(all="ignore"):
        for _ in range(max_iter):
            a, b, c, d, e, f, g, h, i = x
            cof[0] = e * i - f * h
            cof[1] = f * g - d * i
            cof[2] = d * h - e * g
            cof[3] = c * h - b * i
            cof[4] = a * i - c * g
            cof[5] = b * g - a * h
            cof[6] = b * f - c * e
            cof[7] = c * d - a * f
            cof[8] = a * e - b * d
            det = a * cof[0] + b * cof[1] + c * cof[2]
            bad = ~(det > 1e-6)  # singular, a reflection, or NaN: no nearby rotation
            if bad.any():
                r = int(np.argmax(bad))
                raise RotationError(r, f"rotation matrix has determinant {det[r]:.3g}, expected about 1")
            cof /= det
            cof -= x
            cof *= 0.5  # now the Newton step (X^-T - X) / 2
            x += cof
            if x.shape[1] == 0 or float(np.max(np.abs(cof))) < tol:
                return np.ascontiguousarray(x.T)
    r = int(np.argmax(np.max(np.abs(cof), axis=0)))
    raise RotationError(r, "rotation matrix is too far from orthonormal to correct")


class RotationError(ValueError):
    """A recorded matrix that is not close to a rotation (``row`` is 0-based)."""

    def __init__(self, row: int, message: str):
        super().__init__(message)
        self.row = row


def rotmat_to_quat(rot9: np.ndarray, segment: int | None = None) -> np.ndarray:
    """(N, 9) row-major matrices -> (N, 4) xyzw unit quaternions, sign-continuous in time.

    :param segment: the rows are several time series of this length stacked (one
        call for all arms of a file); continuity is made within each.

    The matrices are orthonormalised first, then converted with Markley's method
    (pick the largest of the trace and the diagonal to divide by, for accuracy).
    scipy's ``Rotation.from_matrix`` does the same (the tests compare against it),
    but importing ``scipy.spatial`` alone costs about as long as parsing every
    JIGSAWS file, so this small vectorised version keeps ingest fast.

    q and -q are the same rotation; flipping signs so consecutive quaternions have a
    positive dot product keeps the stream smooth for models that read it.
    """
    n = len(rot9)
    if n == 0:
        return np.zeros((0, 4))
    ok = np.isfinite(rot9).all(axis=1)
    if not ok.all():  # only reachable with allow_nan: NaN matrices give NaN quaternions
        q = np.full((n, 4), np.nan)
        try:
            q[ok] = rotmat_to_quat(rot9[ok])  # continuity across NaN gaps only; fine for NaN rows
        except RotationError as e:
            raise RotationError(int(np.flatnonzero(ok)[e.row]), str(e)) from None
        return q
    r = orthonormalise(rot9).T  # (9, N)
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
    tr = r00 + r11 + r22
    pick = np.argmax(np.stack([tr, r00, r11, r22]), axis=0)
    q = np.empty((4, n))
    for case in range(4):
        rows = np.flatnonzero(pick == case)
        if rows.size == 0:
            continue
        a00, a01, a02, a10, a11, a12, a20, a21, a22 = r[:, rows]
        # 4*q_k times q (xyzw), built around the component k that is largest for these rows
        if case == 0:    # w
            c = (a21 - a12, a02 - a20, a10 - a01, 1.0 + a00 + a11 + a22)
        elif case == 1:  # x
            c = (1.0 + a00 - a11 - a22, a01 + a10, a02 + a20, a21 - a12)
        elif case == 2:  # y
            c = (a01 + a10, 1.0 - a00 + a11 - a22, a12 + a21, a02 - a20)
        else:            # z
            c = (a02 + a20, a12 + a21, 1.0 - a00 - a11 + a22, a10 - a01)
        for j in range(4):
            q[j, rows] = c[j]
    q /= np.sqrt(np.einsum("ij,ij->j", q, q))
    q = np.ascontiguousarray(q.T)
    for lo in range(0, n, segment or n):
        make_continuous(q[lo:lo + (segment or n)])
    return q


def make_continuous(q: np.ndarray) -> np.ndarray:
    """Flip quaternion signs in place so consecutive rows have a positive dot product."""
    if len(q) > 1:
        flips = np.einsum("ij,ij->i", q[1:], q[:-1]) < 0
        if flips.any():
            q[1:][np.cumsum(flips) % 2 == 1] *= -1.0
    return q


# --------------------------------------------------------------------------- reading

def _parse_fast(path: Path) -> np.ndarray | None:
    """The whole file as (N, 76) float64 if it is clean, else None.

    pandas' C parser splits on a single space with ``skipinitialspace`` about 15 %
    faster than with its regex-whitespace mode.  That mode is not a general
    whitespace splitter (tabs, a trailing blank on some lines only), so its result is
    accepted only when it is a complete, finite numeric (N, 76) table; anything else
    goes to :func:`read_table`, which parses the general way and names the bad cell.
    """
    import pandas as pd

    try:
        df = pd.read_csv(path, sep=" ", header=None, skipinitialspace=True, engine="c", index_col=False,
                         low_memory=False)  # one pass, no chunk concatenation
    except Exception:  # any parse problem: the careful path reports it properly
        return None
    if df.shape[1] == N_COLUMNS + 1 and df[df.columns[-1]].isna().all():
        df = df.iloc[:, :N_COLUMNS]  # a blank at the end of every line
    if df.shape[1] != N_COLUMNS or len(df) == 0 or any(t.kind not in "fi" for t in df.dtypes):
        return None
    a = df.to_numpy(dtype=np.float64)
    return a if np.isfinite(a).all() else None


def read_kinematics(path: Path, *, allow_nan: bool = False) -> np.ndarray:
    """(N, 76) float64 from one kinematics file, every cell checked."""
    a = _parse_fast(check_input_file(path))
    if a is not None:
        return a
    df = read_table(path, sep=WHITESPACE, header=False, n_columns=N_COLUMNS)
    return numeric_block(df, list(range(N_COLUMNS)), path, allow_nan=allow_nan, header=False, sep=WHITESPACE)


def kinematics_streams(kin: np.ndarray, path: Path | None = None) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
    """Split (N, 76) JIGSAWS kinematics into named surgkit streams (plus quaternions)."""
    streams: dict[str, np.ndarray] = {}
    attrs: dict[str, dict] = {}
    for arm, base in ARMS:
        for suffix, (a, b) in BLOCK.items():
            name = S.arm_stream(arm, suffix)
            x = kin[:, base + a: base + b]
            streams[name] = np.ascontiguousarray(x[:, 0] if b - a == 1 else x)
            attrs[name] = S.stream_attrs(name)
    # One conversion for all four arms (stacked), continuity kept per arm.
    n = len(kin)
    stacked = np.concatenate([streams[S.arm_stream(arm, "rotmat")] for arm, _ in ARMS])
    try:
        quats = rotmat_to_quat(stacked, segment=n)
    except RotationError as e:
        arm_i, row = divmod(e.row, n)
        base = ARMS[arm_i][1]
        if path is None:
            raise
        loc = where(path, row, header=False)
        raise SurgkitError(str(e), path=path, field=f"{loc}, columns {base + 4}-{base + 12}") from None
    for i, (arm, _) in enumerate(ARMS):
        qn = S.arm_stream(arm, "quat_xyzw")
        streams[qn] = quats[i * n:(i + 1) * n]
        attrs[qn] = S.stream_attrs(qn)
    return streams, attrs


def read_trial(kin_file: Path, *, task: str, transcription: Path | None, meta: dict | None,
               labelled_task: bool, allow_nan: bool = False) -> Episode:
    """One JIGSAWS trial as an :class:`Episode`."""
    m = re.fullmatch(rf"{re.escape(task)}_([A-Za-z])(\d+)\.txt", kin_file.name)
    if m is None:
        raise SurgkitError(f"file name is not {task}_<surgeon><trial>.txt", path=kin_file)
    user, trial = m.group(1), m.group(2)
    eid = f"{task}_{user}{trial}"
    kin = read_kinematics(kin_file, allow_nan=allow_nan)
    n = len(kin)
    streams, stream_attrs = kinematics_streams(kin, kin_file)
    attrs: dict = {"user": user, "trial": trial, "task": task, "source_file": kin_file.name,
                   "rate_hz": RATE_HZ, "frame": "jigsaws"}
    if meta and eid in meta:
        attrs.update(meta[eid])
    labels, label_names = {}, {}
    if transcription is not None:
        labels[S.GESTURE] = read_transcription(transcription, n)
    elif labelled_task:
        # Keep every episode of a labelled task with the same label stream.
        labels[S.GESTURE] = np.full(n, -1, dtype=np.int16)
    if labels:
        label_names[S.GESTURE] = list(S.JIGSAWS_NAMES)
    attrs["transcribed"] = int(transcription is not None)
    return Episode(id=eid, time_s=np.arange(n, dtype=np.float64) / RATE_HZ, streams=streams,
                   stream_attrs=stream_attrs, labels=labels, label_names=label_names, attrs=attrs)


def ingest_jigsaws(root: str | Path, out: str | Path, *, task: str = "Suturing", force: bool = False,
                   allow_nan: bool = False, trials: Sequence[str] | None = None, labelled_only: bool = False,
                   video_dir: str | Path | None = None, compression_level: int = 0,
                   video_reencode: str | None = None, video_crf: int | None = None,
                   video_gop: int | None = None) -> dict:
    """Ingest every JIGSAWS trial of ``task`` under ``root`` into one surgkit file.

    :param root: JIGSAWS root, a task folder, or a flat folder like ``other_tasks/``.
    :param task: ``Suturing``, ``Knot_Tying`` or ``Needle_Passing``.
    :param trials: only these ids (``Suturing_B002`` or ``B002``); default all.
    :param labelled_only: skip trials that have no transcription.
    :param video_dir: folder of ``<trial>_capture1.avi`` (left) / ``_capture2.avi`` (right) videos to
        store into each episode's ``images/left|right`` as encoded video (see docs/VIDEO.md).
    :param video_reencode: re-encode the videos with this codec (``h264``, ``hevc``, ``av1``, ``ffv1``)
        instead of keeping the AVI's bytes.
    :param video_crf: the encoder's constant rate factor (default per codec).
    :param video_gop: keyframe interval in frames of the re-encode (default 30).
    :param compression_level: gzip level of the HDF5 datasets; the default 0 stores the
        kinematics uncompressed (gzip shrinks noisy float64 only ~20 % but takes longer than
        parsing the text, which would break the ingest benchmark's 1.5x-of-parse goal).
    :returns: ``{"out", "task", "episodes": [...], "warnings": [...]}``.
    """
    from surgkit.core.progress import track

    if video_dir is not None and not Path(video_dir).is_dir():
        raise SurgkitError("video folder does not exist", path=video_dir, field="--video")
    lay = find_layout(root, task)
    warnings: list[str] = []
    meta = None
    if lay["meta"] is not None:
        meta = read_meta(lay["meta"])
    else:
        warnings.append(f"no meta_file_{task}.txt found; skill_level and grs are not set")
    files: list[Path] = lay["kinematics"]
    if trials:
        want = {t if t.startswith(task + "_") else f"{task}_{t}" for t in trials}
        files = [f for f in files if f.stem in want]
        missing = sorted(want - {f.stem for f in files})
        if missing:
            raise SurgkitError(f"no kinematics for {missing}", path=root, field="--trial")
    tr_dir: Path | None = lay["transcriptions"]
    selected: list[tuple[Path, Path | None]] = []
    for f in files:
        tr = tr_dir / f.name if tr_dir is not None and (tr_dir / f.name).is_file() else None
        if tr is None and labelled_only:
            continue
        if tr is None and tr_dir is not None:
            warnings.append(f"{f.stem}: no transcription; its gesture labels are all unlabelled")
        selected.append((f, tr))
    if not selected:
        raise SurgkitError(f"no {task} trials to ingest", path=root)
    summaries = []
    with FileWriter(out, "jigsaws", force=force, compression_level=compression_level,
                    attrs={"task": task}) as w:
        for f, tr in track(selected, description=f"JIGSAWS {task}"):
            if meta is not None and f.stem not in meta:
                warnings.append(f"{f.stem}: not in the meta file")
            ep = read_trial(f, task=task, transcription=tr, meta=meta, labelled_task=tr_dir is not None,
                            allow_nan=allow_nan)
            w.add_episode(ep)
            summaries.append(episode_summary(ep))
            if video_dir is not None:
                from surgkit.data.readers.video import attach_jigsaws_video

                # The AVIs' encoded streams are stored (about their own size), never decoded frames.
                summaries[-1]["video"] = attach_jigsaws_video(w.h5["episodes"][ep.id], video_dir, ep.id, warnings,
                                                              reencode=video_reencode, crf=video_crf,
                                                              gop=video_gop)
    if video_dir is not None:
        from surgkit.data.readers.video import video_coverage_warnings

        warnings.extend(video_coverage_warnings(summaries, video_dir))
    return {"out": str(out), "task": task, "episodes": summaries, "warnings": warnings}
