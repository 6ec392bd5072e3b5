"""Video ingest benchmark: throughput against bare OpenCV decoding, and peak RSS full vs clip.

Both throughputs are measured in the same process on the same file, one right after
the other, so the ratio is meaningful on a shared machine.  Peak memory is measured
on separate ``surgkit ingest video`` processes under ``/usr/bin/time -v`` (or
``getrusage`` of the child when that tool is absent): the full video, and a clip
of its first ``clip_frac`` made here with OpenCV.
"""
from __future__ import annotations

import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from surgkit.data.format import Episode, write_file
from surgkit.data.readers.video import add_video, import_cv2, probe_video
from surgkit.core.errors import SurgkitError

TIME_V = "/usr/bin/time"


def bare_decode_fps(path: Path) -> tuple[int, float]:
    """Frames and frames/s of a plain ``cap.read()`` loop (the floor any ingest pays)."""
    cv2 = import_cv2()
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    t0 = time.perf_counter()
    n = 0
    while True:
        ok, _ = cap.read()
        if not ok:
            break
        n += 1
    dt = time.perf_counter() - t0
    cap.release()
    return n, n / dt if dt > 0 else float("inf")


def make_clip(src: Path, dst: Path, frames: int) -> int:
    """Re-encode the first ``frames`` frames of ``src`` (same size and rate, MPEG-4 part 2)."""
    cv2 = import_cv2()
    info = probe_video(src)
    cap = cv2.VideoCapture(str(src), cv2.CAP_FFMPEG)
    wr = cv2.VideoWriter(str(dst), cv2.VideoWriter_fourcc(*"FMP4"), info.fps, (info.width, info.height))
    if not wr.isOpened():
        raise SurgkitError("OpenCV cannot write an FMP4 clip here", path=dst)
    n = 0
    while n < frames:
        ok, f = cap.read()
        if not ok:
            break
        wr.write(f)
        n += 1
    wr.release()
    cap.release()
    return n


def kinematics_file(path: Path, rows: int, rate_hz: float) -> Path:
    """A stand-in episode ``ep`` with ``rows`` rows of tip positions on a ``rate_hz`` clock."""
    t = np.arange(rows) / rate_hz
    tip = np.stack([np.sin(t), np.cos(t), t], 1) * 0.01
    ep = Episode(id="ep", time_s=t, streams={"psm1_tip_m": tip}, stream_attrs={"psm1_tip_m": {"unit": "m"}},
                 attrs={"user": "bench", "trial": "1", "source_file": "bench", "rate_hz": rate_hz, "frame": "scene"})
    return write_file(path, [ep], "bench", force=True)


def peak_rss_mb(argv: list[str]) -> tuple[float, float, str]:
    """Run ``argv``; return (peak RSS MB, wall s, how it was measured)."""
    if Path(TIME_V).exists():
        t0 = time.perf_counter()
        p = subprocess.run([TIME_V, "-v", *argv], capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            raise SurgkitError(f"benchmark child failed: {p.stderr.strip().splitlines()[-1:]}", field="bench")
        m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", p.stderr)
        if m:
            return int(m.group(1)) / 1024.0, wall, "/usr/bin/time -v"
    # getrusage(RUSAGE_CHILDREN) is a max over all children so far: use a fresh wrapper process
    code = ("import resource,subprocess,sys; r=subprocess.run(sys.argv[1:]).returncode; "
            "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); sys.exit(r)")
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SurgkitError("benchmark child failed", field="bench")
    return int(p.stdout.strip().splitlines()[-1]) / 1024.0, wall, "getrusage(RUSAGE_CHILDREN)"


def bench_video(video: str | Path, *, clip_frac: float = 0.1, size: str | None = None,
                workdir: str | Path | None = None) -> dict[str, Any]:
    """Measure ingest frames/s vs bare decode, and peak RSS of the full video vs a clip."""
    video = Path(video)
    info = probe_video(video)
    if not 0 < clip_frac < 1:
        raise SurgkitError(f"clip fraction must be in (0, 1), got {clip_frac}", field="--clip-frac")
    tmp = Path(tempfile.mkdtemp(prefix="surgkit-bench-video-", dir=workdir))
    try:
        n_bare, fps_bare = bare_decode_fps(video)
        base = kinematics_file(tmp / "base.h5", n_bare, info.fps)
        h5 = tmp / "inproc.h5"
        shutil.copy2(base, h5)
        from surgkit.core.parsing import parse_size

        t0 = time.perf_counter()
        s = add_video(h5, "ep", [video], size_wh=parse_size(size), warn=None)
        dt_ingest = time.perf_counter() - t0
        n_clip = make_clip(video, tmp / "clip.avi", max(1, int(round(clip_frac * n_bare))))
        cli = [sys.executable, "-c", "from surgkit.cli import main; main()", "ingest", "video"]
        extra = ["--size", size] if size else []
        rss = {}
        for name, src in (("clip", tmp / "clip.avi"), ("full", video)):
            dst = tmp / f"{name}.h5"
            shutil.copy2(base, dst)
            mb, wall, how = peak_rss_mb([*cli, str(src), "--into", str(dst), "--episode", "ep", *extra])
            rss[name] = {"frames": n_clip if name == "clip" else n_bare, "peak_rss_mb": round(mb, 1),
                         "wall_s": round(wall, 2)}
        size_mb = h5.stat().st_size / 2**20
        return {
            "video": str(video), "frames": n_bare, "size_wh": [info.width, info.height], "fps_video": info.fps,
            "stored_size_hw": s["stored_size_hw"],
            "bare_decode_fps": round(fps_bare, 1),
            "ingest_fps": round(n_bare / dt_ingest, 1), "ingest_s": round(dt_ingest, 2),
            "ingest_vs_bare": round((n_bare / dt_ingest) / fps_bare, 3),
            "h5_mb": round(size_mb, 1), "h5_bytes_per_frame": int(h5.stat().st_size / max(1, n_bare)),
            "rss": rss, "rss_ratio_full_vs_clip": round(rss["full"]["peak_rss_mb"] / rss["clip"]["peak_rss_mb"], 3),
            "rss_measured_with": how, "clip_frac": clip_frac,
            "note": "ingest_fps includes the file copy of add_video, resize, RGB conversion and gzip; "
                    "peak RSS includes the interpreter, h5py and OpenCV",
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
