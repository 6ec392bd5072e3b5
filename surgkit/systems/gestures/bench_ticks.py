"""``make bench-gesture-ticks``: online time per 30 Hz tick, the MS-TCN and the GRU against GRACE's LSTM.

The models are trained briefly on the same JIGSAWS file (one thread; their scores do not matter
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

SEQ = ("mstcn", "gru")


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

    from surgkit.core.config import recipe_path, resolve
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
    models = {}
    for name in SEQ:  # the online recipe of each (configs/gestures/<name>_online.toml), one epoch
        rec = resolve({"train": Q.SeqTrainConfig, "model": Q.SeqModelRecipe},
                      config=recipe_path(f"gestures/{name}_online.toml"), sets=["train.epochs=1"])
        train(data, a.work / name, fold="louo:B", force=True, model=name,
              seq_recipe=Q.SeqModelRecipe(**rec["model"]), seq_tc=Q.SeqTrainConfig(**rec["train"]))
        models[name] = load_model(a.work / name / "louo_B" / "gesture" / "model.pt")
    f = open_file(data)
    eid = [e for e in f.episode_ids() if str(f.episode_attrs(e).get("user")) == "B"][0]  # held out by all
    ticks = min(a.ticks, f.n_frames(eid))
    rounds = []
    for _ in range(2):  # interleaved, so all see the same load
        lstm = _lstm_ticks(a.work / "lstm", f, eid, ticks)
        r = {"lstm_ms_mean": float(lstm.mean() * 1e3), "lstm_ms_p95": float(np.percentile(lstm, 95) * 1e3)}
        for name, m in models.items():
            t = SO.tick_times(m, f, eid, ticks)
            r.update({f"{name}_ms_mean": float(t.mean() * 1e3), f"{name}_ms_p95": float(np.percentile(t, 95) * 1e3),
                      f"ratio_{name}_over_lstm": float(t.mean() / lstm.mean())})
        rounds.append(r)
    res = {"episode": eid, "ticks": ticks, "threads": 1, "rounds": rounds,
           "models": {name: {**{k: v for k, v in vars(m.module.cfg).items() if k not in ("n_features", "n_classes")},
                             "downsample": m.downsample,
                             "parameters": int(sum(p.numel() for p in m.module.parameters()))}
                      for name, m in models.items()}}
    write_json(res, a.out, force=True)
    for i, r in enumerate(rounds):
        print(f"round {i + 1}: LSTM {r['lstm_ms_mean']:.2f} ms (p95 {r['lstm_ms_p95']:.2f})" + "".join(
            f", {name} {r[f'{name}_ms_mean']:.2f} ms (p95 {r[f'{name}_ms_p95']:.2f}, {r[f'ratio_{name}_over_lstm']:.2f}x)"
            for name in models) + " per tick")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
