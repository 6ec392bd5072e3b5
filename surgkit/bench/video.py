"""Video benchmark: ingest and decode throughput, random frame access, size and fidelity of the stored video.

Everything is measured in one process on the same file, one after the other, so the
ratios are meaningful on a shared machine:

* ingest frames/s against a bare OpenCV decode loop (the floor any ingest pays);
* sequential decode frames/s from the stored video (``VideoReader`` iteration) next to
  a plain PyAV decode of the source file, and random frame access (``VideoReader.frame``
  on frames in random order) median and p95 ms;
* the stored bytes against the source's, every stored frame against a direct PyAV
  decode of the source (bit-equal), random reads against the sequential decode, and
  the mean absolute difference between OpenCV's and PyAV's decodes of the source.

Peak memory is measured on separate ``surgkit ingest video`` processes under
``/usr/bin/time -v`` (or ``getrusage`` of the child when that tool is absent): the full
video, and a clip of its first ``clip_frac`` made here with OpenCV.
"""
from __future__ import annotations

import hashlib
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
from surgkit.data import video_codec as vc
from surgkit.data import video_store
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


def pyav_decode_fps(path: Path) -> tuple[int, float]:
    """Frames and frames/s of a plain PyAV decode of ``path`` to RGB (what the stored video is held to)."""
    t0 = time.perf_counter()
    n = 0
    for f in vc.iter_frames(path):
        video_store.to_array(f)
        n += 1
    dt = time.perf_counter() - t0
    return n, n / dt if dt > 0 else float("inf")


def _digest(rgb: np.ndarray) -> bytes:
    return hashlib.blake2b(np.ascontiguousarray(rgb).tobytes(), digest_size=16).digest()


def decode_checks(video: Path, h5: Path, episode: str, camera: str, *, samples: int, seed: int = 0) -> dict[str, Any]:
    """Throughput, random access and fidelity of ``images/<camera>`` of ``h5`` against its source ``video``.

    :param samples: random frames to time (0: every frame once, in random order).
    """
    import h5py

    cv2 = import_cv2()
    out: dict[str, Any] = {}
    with h5py.File(h5) as f:
        ig = f["episodes"][episode]["images"][camera]
        video_store.clear_cache()
        r = video_store.VideoReader(ig)
        n = r.n
        t0 = time.perf_counter()
        for _ in r:
            pass
        dt = time.perf_counter() - t0
        out["sequential_decode_fps"] = round(n / dt, 1)
        # one untimed pass over the three decodes side by side
        cap = cv2.VideoCapture(str(video), cv2.CAP_FFMPEG)
        seq_digest, unequal, mad = [], 0, []
        for stored, direct in zip(r, (video_store.to_array(x) for x in vc.iter_frames(video))):
            seq_digest.append(_digest(stored))
            unequal += int(not np.array_equal(stored, direct))
            ok, bgr = cap.read()
            if ok:
                mad.append(float(np.abs(bgr[..., ::-1].astype(np.int16) - direct).mean()))
        cap.release()
        out.update({"frames_compared": len(seq_digest), "frames_bit_equal": len(seq_digest) - unequal,
                    "all_frames_bit_equal": unequal == 0 and len(seq_digest) == n,
                    "opencv_vs_pyav_mad_mean": round(float(np.mean(mad)), 4) if mad else None,
                    "opencv_vs_pyav_mad_max": round(float(np.max(mad)), 4) if mad else None,
                    "opencv_frames_compared": len(mad)})
        order = np.random.default_rng(seed).permutation(n)
        order = order if samples <= 0 else order[:samples]
        video_store.clear_cache()
        r = video_store.VideoReader(ig)
        r.frame(0)  # opening the container is not a frame access
        ms, wrong = [], 0
        for i in order:
            t0 = time.perf_counter()
            img = r.frame(int(i))
            ms.append((time.perf_counter() - t0) * 1e3)
            wrong += int(_digest(img) != seq_digest[int(i)])
        video_store.clear_cache()
        out.update({"random_access_ms": {"median": round(float(np.median(ms)), 2),
                                         "p95": round(float(np.percentile(ms, 95)), 2), "n": len(ms)},
                    "random_frames_equal_sequential": len(ms) - wrong, "random_frames_checked": len(ms),
                    "keyframes": int(ig["video_key"][()].sum())})
    return out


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
                workdir: str | Path | None = None, samples: int = 200, reencode: str | None = None,
                crf: int | None = None, gop: int | None = None, rss: bool = True) -> dict[str, Any]:
    """Measure ingest and decode speed, random access, stored size and fidelity, and peak RSS full vs clip.

    :param samples: random frame reads to time (0: every frame once).
    :param reencode: store re-encoded with this codec (with ``crf``, ``gop``) instead of the source's bytes;
        then frames are compared with the source within the codec's loss, not bit for bit.
    :param rss: also measure peak RSS of ingest subprocesses (full video vs clip).
    """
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

        n_pyav, fps_pyav = pyav_decode_fps(video)
        t0 = time.perf_counter()
        s = add_video(h5, "ep", [video], size_wh=parse_size(size), reencode=reencode, crf=crf, gop=gop, warn=None)
        dt_ingest = time.perf_counter() - t0
        checks = decode_checks(video, h5, "ep", "left", samples=samples)
        rss_d: dict[str, Any] = {}
        how = None
        if rss:
            n_clip = make_clip(video, tmp / "clip.avi", max(1, int(round(clip_frac * n_bare))))
            cli = [sys.executable, "-c", "from surgkit.cli import main; main()", "ingest", "video"]
            extra = (["--size", size] if size else []) + (["--reencode", reencode] if reencode else []) + \
                    (["--crf", str(crf)] if crf is not None else []) + (["--gop", str(gop)] if gop else [])
            for name, src in (("clip", tmp / "clip.avi"), ("full", video)):
                dst = tmp / f"{name}.h5"
                shutil.copy2(base, dst)
                mb, wall, how = peak_rss_mb([*cli, str(src), "--into", str(dst), "--episode", "ep", *extra])
                rss_d[name] = {"frames": n_clip if name == "clip" else n_bare, "peak_rss_mb": round(mb, 1),
                               "wall_s": round(wall, 2)}
        size_mb = h5.stat().st_size / 2**20
        base_bytes = base.stat().st_size
        return {
            "video": str(video), "frames": n_bare, "size_wh": [info.width, info.height], "fps_video": info.fps,
            "stored_size_hw": s["stored_size_hw"],
            "bare_decode_fps": round(fps_bare, 1),
            "ingest_fps": round(n_bare / dt_ingest, 1), "ingest_s": round(dt_ingest, 2),
            "ingest_vs_bare": round((n_bare / dt_ingest) / fps_bare, 3),
            "h5_mb": round(size_mb, 1), "h5_bytes_per_frame": int(h5.stat().st_size / max(1, n_bare)),
            "rss": rss_d,
            "rss_ratio_full_vs_clip": (round(rss_d["full"]["peak_rss_mb"] / rss_d["clip"]["peak_rss_mb"], 3)
                                       if rss_d else None),
            "rss_measured_with": how, "clip_frac": clip_frac,
            "source_bytes": video.stat().st_size, "video_bytes": int(s["video_bytes"]),
            "h5_bytes": h5.stat().st_size, "h5_bytes_without_kinematics": h5.stat().st_size - base_bytes,
            "h5_vs_source_bytes": round((h5.stat().st_size - base_bytes) / video.stat().st_size, 4),
            "stored_as": s["stored_as"], "codec": s["codec"], "container": s["container"],
            "pyav_decode_fps": round(fps_pyav, 1), "pyav_frames": n_pyav, **checks,
            "note": "ingest_fps includes the file copy of add_video and a full decode pass that indexes the "
                    "stream; decode fps include the conversion to RGB; h5_vs_source_bytes is the growth of the "
                    "file by the video over the source's bytes; peak RSS includes the interpreter, h5py and PyAV",
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
