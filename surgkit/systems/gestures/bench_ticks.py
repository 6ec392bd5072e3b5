"""``make bench-gesture-ticks``: online time per 30 Hz tick, the MS-TCN against GRACE's LSTM.

Both models are trained briefly on the same JIGSAWS file (one thread; their scores do not matter
here, only their sizes, which are the recipes'), then stepped over the same frames in this
process, one after the other and then again, so that the ratio is measured under the same load.
Each tick includes turning the frame's stream values into the feature row.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def _lstm_ticks(run: Path, f, eid: str, ticks: int) -> np.ndarray:
    from surgkit.systems.gestures.online import GestureRecognizer, find_model_sets

    sets = find_model_sets(run)
    rec = GestureRecognizer.from_paths(next(iter(sets.values()))["models"])
    arrays = {k: f.stream(eid, k) for k in f.stream_names(eid)}
    out = np.zeros(ticks)
    rec.reset()
    for t in range(ticks):
        obs = {k: a[t] for k, a in arrays.items()}
        t0 = time.perf_counter()
        rec.step(obs)
        out[t] = time.perf_counter() - t0
    return out


def main(argv: list[str] | None = None) -> int:
    import torch

    from surgkit.core.jsonio import write_json
    from surgkit.data.format import open_file
    from surgkit.data.readers.jigsaws import ingest_jigsaws
    from surgkit.systems.gestures import seqonline as SO
    from surgkit.systems.gestures import seqtrain as Q
    from surgkit.systems.gestures.online import load_model
    from surgkit.systems.gestures.train import TrainConfig, train

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--jigsaws", type=Path, default=Path("../shared/realdata/jigsaws/Suturing"))
    ap.add_argument("--work", type=Path, default=Path("data/bench_gesture_ticks"))
    ap.add_argument("--out", type=Path, default=Path("data/bench_gesture_ticks.json"))
    ap.add_argument("--ticks", type=int, default=1500, help="30 Hz ticks timed per model and round")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    a.work.mkdir(parents=True, exist_ok=True)
    data = a.work / "jigsaws.h5"
    ingest_jigsaws(a.jigsaws, data, force=True, labelled_only=True)
    train(data, a.work / "lstm", fold="louo:B", tc=TrainConfig(epochs=1, stride=8), force=True)
    train(data, a.work / "mstcn", fold="louo:B", force=True, model="mstcn",
          seq_recipe=Q.SeqModelRecipe(), seq_tc=Q.SeqTrainConfig(epochs=1))
    f = open_file(data)
    eid = [e for e in f.episode_ids() if str(f.episode_attrs(e).get("user")) == "B"][0]  # held out by both
    ticks = min(a.ticks, f.n_frames(eid))
    m = load_model(a.work / "mstcn" / "louo_B" / "gesture" / "model.pt")
    rounds = []
    for _ in range(2):  # interleaved, so both see the same load
        lstm = _lstm_ticks(a.work / "lstm", f, eid, ticks)
        tcn = SO.tick_times(m, f, eid, ticks)
        rounds.append({"lstm_ms_mean": float(lstm.mean() * 1e3), "lstm_ms_p95": float(np.percentile(lstm, 95) * 1e3),
                       "mstcn_ms_mean": float(tcn.mean() * 1e3), "mstcn_ms_p95": float(np.percentile(tcn, 95) * 1e3),
                       "ratio_mstcn_over_lstm": float(tcn.mean() / lstm.mean())})
    res = {"episode": eid, "ticks": ticks, "threads": 1, "rounds": rounds,
           "mstcn": {"channels": m.module.cfg.channels, "layers": m.module.cfg.layers, "stages": m.module.cfg.stages,
                     "downsample": m.downsample}}
    write_json(res, a.out, force=True)
    for i, r in enumerate(rounds):
        print(f"round {i + 1}: LSTM {r['lstm_ms_mean']:.2f} ms (p95 {r['lstm_ms_p95']:.2f}), MS-TCN "
              f"{r['mstcn_ms_mean']:.2f} ms (p95 {r['mstcn_ms_p95']:.2f}) per tick: {r['ratio_mstcn_over_lstm']:.2f}x")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
