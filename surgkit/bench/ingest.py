"""Ingest benchmark: JIGSAWS Suturing ingest against a bare ``pandas.read_csv`` of the same
files, and random 50-frame window reads from the HDF5 file against an in-memory numpy array.

Everything is timed in one process, interleaved (baseline, subject, baseline, ...), after
one warm-up pass so every run reads the text files from the page cache; each figure is
the median of ``repeats`` runs because the machine is shared and noisy.  The goal
(issue 2) is a whole ingest within 1.5x of the bare parse; when it is missed, a
cProfile of one ingest says where the time goes.
"""
from __future__ import annotations

import os
import platform
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError

GOAL_RATIO = 1.5
# A typical model input: per arm tip, orientation, velocities and jaw (2 x 14 = 28 columns).
WINDOW_STREAMS = tuple(f"{arm}_{s}" for arm in ("psm1", "psm2")
                       for s in ("tip_m", "quat_xyzw", "linvel_mps", "angvel_radps", "jaw_rad"))


def _time(fn: Callable[[], Any]) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _stats(times: Sequence[float], mb: float | None = None, n: int | None = None) -> dict[str, Any]:
    med = statistics.median(times)
    out: dict[str, Any] = {"median_s": med, "times_s": [round(t, 5) for t in times]}
    if mb is not None:
        out["mb_per_s"] = mb / med if med > 0 else None
    if n is not None:
        out["windows_per_s"] = n / med if med > 0 else None
    return out


def bare_parse(files: Sequence[Path]) -> int:
    """The baseline: ``pandas.read_csv`` of every kinematics file, nothing else."""
    import pandas as pd

    rows = 0
    for f in files:
        rows += len(pd.read_csv(f, sep=r"\s+", header=None, engine="c"))
    return rows


_ENTRY_POINTS = {("read_csv", "readers.py"), ("create_dataset", "group.py"), ("create_group", "group.py"),
                 ("__setitem__", "attrs.py"), ("replace", "posixpath.py")}


def profile_ingest(ingest: Callable[[], Any], top: int = 12) -> dict[str, Any]:
    """cProfile one ingest; return total time and the surgkit/h5py/pandas calls that dominate it.

    Note: h5py compresses and writes chunks when a dataset is closed, which cProfile charges
    to the *calling* function's own time (``tottime``), so a large ``self_s`` on
    ``write_episode`` is gzip compression of the streams.
    """
    import cProfile
    import pstats

    pr = cProfile.Profile()
    pr.enable()
    ingest()
    pr.disable()
    st = pstats.Stats(pr)
    total = sum(v[2] for v in st.stats.values())  # type: ignore[attr-defined]
    rows = []
    for (fname, line, func), (cc, nc, tt, ct, _callers) in st.stats.items():  # type: ignore[attr-defined]
        # surgkit's own functions plus the library entry points they spend time in
        keep = ("surgkit" in fname and "bench" not in fname) or (func, fname.rsplit("/", 2)[-1]) in _ENTRY_POINTS
        if not keep:
            continue
        short = fname.split("site-packages/")[-1].split("/work/main/")[-1]
        rows.append({"function": f"{short}:{line}({func})", "calls": nc, "cumulative_s": round(ct, 4),
                     "self_s": round(tt, 4)})
    rows.sort(key=lambda r: -r["cumulative_s"])
    return {"profiled_total_s": round(total, 4), "top": rows[:top]}


def window_reads(path: Path, episodes: Sequence[str], streams: Sequence[str], n_windows: int, window: int,
                 repeats: int, seed: int) -> dict[str, Any]:
    """Time the same random windows read three ways: numpy in memory, SurgFile/h5py slices,
    and :class:`WindowDataset` (fresh each repeat, so its per-episode cache fill is included)."""
    from surgkit.data.dataset import WindowDataset, concat_streams
    from surgkit.data.format import SurgFile

    probe = WindowDataset(path, episodes, streams, window=window)
    if len(probe) == 0:
        raise SurgkitError(f"no episode is {window} frames long", path=path, field="window")
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(probe), n_windows)
    wins = [(int(probe.index[j][0]), int(probe.index[j][1]) - window + 1) for j in picks]
    f = SurgFile(path)
    memory = {i: concat_streams(f, eid, streams) for i, eid in enumerate(episodes)}
    f.close()
    cols = next(iter(memory.values())).shape[1]
    mb = n_windows * window * cols * 4 / 1e6  # float32 windows delivered

    def from_numpy() -> float:
        s = 0.0
        for i, a in wins:
            s += float(np.array(memory[i][a:a + window], copy=True)[0, 0])
        return s

    def from_h5py() -> float:
        sf = SurgFile(path)
        s = 0.0
        for i, a in wins:
            eid = episodes[i]
            w = np.concatenate([sf.stream(eid, name, slice(a, a + window)).reshape(window, -1).astype(np.float32)
                                for name in streams], axis=1)
            s += float(w[0, 0])
        sf.close()
        return s

    def from_dataset(ds: WindowDataset | None = None) -> float:
        fresh = ds is None
        ds = ds if ds is not None else WindowDataset(path, episodes, streams, window=window)
        s = 0.0
        for j in picks:
            s += float(ds[int(j)][0, 0])
        if fresh:
            ds.file.close()
        return s

    warm = WindowDataset(path, episodes, streams, window=window)
    from_dataset(warm)  # fill its per-episode cache: the steady state of a long training run

    # Same windows, same values: a benchmark that reads the wrong rows would be meaningless.
    ref = from_numpy()
    for fn in (from_h5py, from_dataset):
        got = fn()
        if not np.isclose(got, ref, rtol=1e-5, atol=1e-6):
            raise RuntimeError(f"{fn.__name__} read different values ({got} != {ref})")
    times: dict[str, list[float]] = {"numpy": [], "h5py": [], "window_dataset": [], "window_dataset_warm": []}
    for _ in range(repeats):
        times["numpy"].append(_time(from_numpy))
        times["h5py"].append(_time(from_h5py))
        times["window_dataset"].append(_time(from_dataset))
        times["window_dataset_warm"].append(_time(lambda: from_dataset(warm)))
    warm.file.close()
    out: dict[str, Any] = {"n": n_windows, "window": window, "columns": cols, "streams": list(streams),
                           "mb_read": mb}
    base = statistics.median(times["numpy"])
    for k, v in times.items():
        out[k] = _stats(v, mb=mb, n=n_windows)
        if k != "numpy":
            out[k]["slowdown_vs_numpy"] = statistics.median(v) / base if base > 0 else None
    return out


def run(data_dir: str | Path, *, repeats: int = 5, windows: int = 2000, window: int = 50, seed: int = 0,
        compression_level: int | None = None, profile: bool | None = None,
        ingest_fn: Callable[..., Any] | None = None) -> dict[str, Any]:
    """Run the whole benchmark on the JIGSAWS Suturing trials under ``data_dir``.

    :param compression_level: passed to the reader (None: the reader's default).
    :param profile: profile one ingest (None: only when the ingest misses the 1.5x goal).
    :param ingest_fn: the ingest function ``fn(root, out, force=True, ...)`` (default: the JIGSAWS reader).
    """
    from surgkit.data.readers import jigsaws

    if repeats < 1 or windows < 1 or window < 1:
        raise SurgkitError("--repeats, --windows and --window must be >= 1", field="--repeats")
    root = Path(data_dir)
    lay = jigsaws.find_layout(root, "Suturing")
    files: list[Path] = list(lay["kinematics"])
    in_mb = sum(f.stat().st_size for f in files) / 1e6
    ingest_fn = ingest_fn or jigsaws.ingest_jigsaws
    kw: dict[str, Any] = {"task": "Suturing", "force": True}
    if compression_level is not None:
        kw["compression_level"] = compression_level

    with tempfile.TemporaryDirectory(prefix="surgkit-bench-") as tmp:
        out = Path(tmp) / "jigsaws.h5"

        def ingest() -> Any:
            # A fresh output each time: replacing an old 50 MB file would add its unlink.
            out.unlink(missing_ok=True)
            return ingest_fn(root, out, **kw)

        rows = bare_parse(files)  # warm-up: page cache and pandas' first-call costs
        summary = ingest()
        bare_t, ingest_t = [], []
        for _ in range(repeats):
            bare_t.append(_time(lambda: bare_parse(files)))
            out.unlink(missing_ok=True)
            ingest_t.append(_time(lambda: ingest_fn(root, out, **kw)))
        ratio = statistics.median(ingest_t) / statistics.median(bare_t)
        from surgkit.data.format import SurgFile

        with SurgFile(out) as f:
            eids = f.episode_ids()
            frames = sum(f.n_frames(e) for e in eids)
            have = set(f.stream_names(eids[0]))
        streams = [s for s in WINDOW_STREAMS if s in have] or sorted(have)[:4]
        res: dict[str, Any] = {
            "data_dir": str(root),
            "files": len(files),
            "input_mb": in_mb,
            "rows": rows,
            "episodes": len(eids),
            "frames": frames,
            "output_mb": out.stat().st_size / 1e6,
            "compression_level": compression_level if compression_level is not None else "reader default",
            "repeats": repeats,
            "bare_read_csv": _stats(bare_t, mb=in_mb),
            "ingest": _stats(ingest_t, mb=in_mb),
            "ingest_over_bare": ratio,
            "goal_ratio": GOAL_RATIO,
            "within_goal": bool(ratio <= GOAL_RATIO),
            "windows": window_reads(out, eids, streams, windows, window, repeats, seed),
        }
        if isinstance(summary, dict) and "warnings" in summary:
            res["reader_warnings"] = list(summary["warnings"])[:10]
        if profile or (profile is None and ratio > GOAL_RATIO):
            out.unlink(missing_ok=True)
            res["profile"] = profile_ingest(lambda: ingest_fn(root, out, **kw))
            res["profile"]["bare_read_csv_s"] = round(_time(lambda: bare_parse(files)), 4)
    res["machine"] = _machine()
    return res


def _machine() -> dict[str, Any]:
    import h5py
    import pandas as pd

    try:
        load = os.getloadavg()[0]
    except OSError:
        load = None
    return {"cpus": os.cpu_count(), "load_1min": load, "python": platform.python_version(),
            "numpy": np.__version__, "pandas": pd.__version__, "h5py": h5py.__version__,
            "hdf5": h5py.version.hdf5_version}


def table(res: dict[str, Any]) -> list[tuple[str, str, str]]:
    """Rows (what, throughput, ratio) for printing."""
    w = res["windows"]
    rows = [
        ("bare pandas.read_csv", f"{res['bare_read_csv']['mb_per_s']:.1f} MB/s", "1.00x (baseline)"),
        ("ingest jigsaws -> HDF5", f"{res['ingest']['mb_per_s']:.1f} MB/s",
         f"{res['ingest_over_bare']:.2f}x the parse time (goal <= {res['goal_ratio']}x: "
         f"{'met' if res['within_goal'] else 'missed'})"),
        (f"{w['window']}-frame windows, numpy", f"{w['numpy']['windows_per_s']:.0f} win/s", "1.00x (baseline)"),
        ("windows, SurgFile/h5py slices", f"{w['h5py']['windows_per_s']:.0f} win/s",
         f"{w['h5py']['slowdown_vs_numpy']:.1f}x the numpy time"),
        ("windows, WindowDataset (fresh)", f"{w['window_dataset']['windows_per_s']:.0f} win/s",
         f"{w['window_dataset']['slowdown_vs_numpy']:.1f}x the numpy time"),
        ("windows, WindowDataset (cached)", f"{w['window_dataset_warm']['windows_per_s']:.0f} win/s",
         f"{w['window_dataset_warm']['slowdown_vs_numpy']:.1f}x the numpy time"),
    ]
    return rows
