"""Per-tick prediction latency of the seed 000 camera networks (its Table 2: 2 ms dense, 33 ms GRU).

One CPU thread (torch and BLAS), one 100 Hz tick at a time, through the same
Policy objects the offline eval and the closed loop use:

* ``dense``: one sample through :class:`DensePolicy` (numpy float32);
* ``gru_windowed``: the last 50 rows re-run through torch each tick (the paper's way);
* ``gru_streaming``: the hidden states carried, one step per tick (numpy cell);
* for reference, the same dense and streaming steps through torch
  (``dense_torch_ms``, ``gru_streaming_torch_ms``), which is why the policies use numpy.

All variants see the same observations, interleaved in blocks of ``block``
(50) ticks: each variant runs the block's ticks in order, then the next variant
runs the same ticks. Load changes on a shared machine hit them alike and the
speed-up is measured in one run, while each variant runs with its weights in
cache, as a dedicated control loop would. The first tick of each block runs
right after the other variants evicted that cache; those ticks are reported
apart as ``cold_ms`` (per variant), not mixed into the medians. (Interleaving
every single tick instead measures a cold cache every time: dense 0.07 ms
instead of 0.03 ms on this machine.) The streaming and windowed GRU outputs on that stream are compared
(teacher-forced ECM history) to measure, not assume, their agreement.
"""
from __future__ import annotations

import os
import platform
import time
from pathlib import Path

import numpy as np


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _stats(ns: list[int]) -> dict:
    a = np.asarray(ns, float) / 1e6
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "mean_ms": float(np.mean(a)),
            "n": int(a.size)}


def _obs_stream(data: str | Path | None, ticks: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    if data is not None:
        from surgkit.data.format import open_file
        from surgkit.systems.camera.data import load_episodes

        f = open_file(data)
        ids = f.split("test") if "test" in f.splits() else f.episode_ids()
        f.close()
        p1, p2, e = [], [], []
        for ep in load_episodes(data, ids[:max(1, ticks // 1000 + 1)]):
            p1.append(ep.psm1)
            p2.append(ep.psm2)
            e.append(ep.ecm)
        p1, p2, e = (np.concatenate(v)[:ticks] for v in (p1, p2, e))
        return p1, p2, e, f"{data} (test episodes)"
    rng = np.random.default_rng(seed)
    walk = np.cumsum(rng.normal(0, 2e-4, (ticks, 6)), 0)
    p1 = np.array([0.02, 0.0, 0.0]) + walk[:, :3]
    p2 = np.array([-0.02, 0.0, 0.0]) + walk[:, 3:]
    e = 0.5 * (p1 + p2) + np.array([0.0, -0.02, 0.1])
    return p1, p2, e, "synthetic random walk"


def run(checkpoint_dense: str | Path | None = None, checkpoint_gru: str | Path | None = None, *,
        data: str | Path | None = None, ticks: int = 3000, warmup: int = 200, seed: int = 0, block: int = 50) -> dict:
    import torch
    from threadpoolctl import threadpool_limits

    from surgkit.systems.camera.policies.learned import DensePolicy, GRUPolicy
    from surgkit.models import registry
    from surgkit.models import checkpoint as ckpt

    torch.set_num_threads(1)

    def model_for(name: str, path):
        if path is None:
            torch.manual_seed(seed)
            return registry.build(name, {})[1].eval(), "untrained (latency does not depend on the weights)"
        payload = ckpt.load(path, expect_model=name)
        return ckpt.build_model(payload)[1], str(payload["path"])

    dense, dense_src = model_for("dense", checkpoint_dense)
    gru, gru_src = model_for("gru", checkpoint_gru)
    p1, p2, ecm, src = _obs_stream(data, ticks + warmup, seed)
    n = len(p1)
    pol_d = DensePolicy(dense)
    pol_w = GRUPolicy(gru, mode="windowed")
    pol_s = GRUPolicy(gru, mode="streaming")

    # torch reference paths with preallocated inputs
    xd = torch.zeros(1, 6)
    xs = torch.zeros(1, 1, 9)
    state = [None]

    def dense_torch(o):
        xd[0, :3] = torch.from_numpy(o["psm1_tip_m"])
        xd[0, 3:] = torch.from_numpy(o["psm2_tip_m"])
        with torch.inference_mode():
            return dense(xd)

    def stream_torch(o):
        xs[0, 0, :3] = torch.from_numpy(o["psm1_tip_m"])
        xs[0, 0, 3:6] = torch.from_numpy(o["psm2_tip_m"])
        xs[0, 0, 6:] = torch.from_numpy(o["ecm_tip_m"])
        with torch.inference_mode():
            y, state[0] = gru.forward_seq(xs, state[0])
        return y

    variants = {"dense": pol_d.step, "gru_windowed": pol_w.step, "gru_streaming": pol_s.step,
                "dense_torch": dense_torch, "gru_streaming_torch": stream_torch}
    times: dict[str, list[int]] = {k: [] for k in variants}
    outs_w, outs_s = np.empty((n, 3)), np.empty((n, 3))
    clock = time.perf_counter_ns
    cold: dict[str, list[int]] = {k: [] for k in variants}
    obs_all = [{"psm1_tip_m": p1[t], "psm2_tip_m": p2[t], "ecm_tip_m": ecm[t - 1] if t else ecm[0]} for t in range(n)]
    with threadpool_limits(limits=1):
        for b0 in range(0, n, block):
            for k, fn in variants.items():
                for t in range(b0, min(n, b0 + block)):
                    t0 = clock()
                    y = fn(obs_all[t])
                    dt = clock() - t0
                    if t >= warmup:
                        (cold if t == b0 else times)[k].append(dt)
                    if k == "gru_windowed":
                        outs_w[t] = y
                    elif k == "gru_streaming":
                        outs_s[t] = y
    st = {k: _stats(v) for k, v in times.items()}
    for k, v in cold.items():
        if v:
            st[k]["cold_ms"] = _stats(v)["median_ms"]
    diff = 1000 * np.linalg.norm(outs_w - outs_s, axis=1)
    res = {
        "dense_ms": st["dense"]["median_ms"], "gru_windowed_ms": st["gru_windowed"]["median_ms"],
        "gru_streaming_ms": st["gru_streaming"]["median_ms"],
        "dense_p99_ms": st["dense"]["p99_ms"], "gru_windowed_p99_ms": st["gru_windowed"]["p99_ms"],
        "gru_streaming_p99_ms": st["gru_streaming"]["p99_ms"],
        "streaming_speedup": st["gru_windowed"]["median_ms"] / st["gru_streaming"]["median_ms"],
        "dense_torch_ms": st["dense_torch"]["median_ms"], "gru_streaming_torch_ms": st["gru_streaming_torch"]["median_ms"],
        "detail": st,
        "streaming_vs_windowed_mm": {"median": float(np.median(diff)), "p99": float(np.percentile(diff, 99)),
                                     "max": float(np.max(diff)), "n": int(n)},
        "targets_ms": {"dense": 0.05, "gru_streaming": 0.2},
        "paper_ms": {"dense": 2.0, "gru": 33.0, "hardware": "GTX 1060 via Keras (seed 000 Table 2)"},
        "dense_cold_ms": st["dense"].get("cold_ms"), "gru_streaming_cold_ms": st["gru_streaming"].get("cold_ms"),
        "ticks": n - warmup, "warmup_ticks": warmup, "block_ticks": block, "threads": 1, "observations": src,
        "checkpoint_dense": dense_src, "checkpoint_gru": gru_src,
        "cpu": _cpu_name(), "load_average": list(os.getloadavg()),
    }
    return res
