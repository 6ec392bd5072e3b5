"""``make reproduce-hnnet`` (vision half): seed 002's Table 4 figures on the synthetic neck set.

Renders the training set (seed 0: 12 subjects, a quarter of them held out) and a second seed's set
(seed 1: 4 new subjects), trains HNNet^MS4 and the whole-image multi-stage baseline with fixed
step budgets, and scores both on the seed-0 test subjects and on every labelled seed-1 image
with ``eval --metric pd``'s evaluator. Writes one JSON with each figure next to the paper's.

``python -m surgkit.systems.cricothyrotomy.reproduce_hnnet --work data/reproduce_hnnet --out data/reproduce_hnnet.json``
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

PAPER = {"pd_px_30_ms4": 0.966, "region_pd_1": 0.997, "region_pd_0": 0.731, "ms_ms4": 97.8,
         "pd_px_30_whole": 0.968, "pd_px_5_ms4": 0.471, "pd_px_5_whole": 0.080}


def main(argv: list[str] | None = None) -> dict:
    from surgkit.core.jsonio import write_json
    from surgkit.metrics.image_eval import evaluate_pd
    from surgkit.systems.cricothyrotomy.synth_neck import generate
    from surgkit.systems.cricothyrotomy.train_hnnet import ModelRecipe, TrainConfig, train
    from surgkit.core.config import check_file, load_toml

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--work", default="data/reproduce_hnnet")
    ap.add_argument("--checkpoints", default="checkpoints/reproduce-hnnet")
    ap.add_argument("--out", default="data/reproduce_hnnet.json")
    ap.add_argument("--images", type=int, default=1200)
    ap.add_argument("--subjects", type=int, default=12)
    ap.add_argument("--images-s1", type=int, default=300)
    ap.add_argument("--region-steps", type=int, default=None)
    ap.add_argument("--keypoint-steps", type=int, default=None)
    ap.add_argument("--force", action="store_true")
    a = ap.parse_args(argv)
    work, ck = Path(a.work), Path(a.checkpoints)
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    res: dict = {"paper": PAPER, "timings_s": {}}
    sets = {"s0": (work / "neck_s0.h5", 0, a.subjects, a.images, 0.25), "s1": (work / "neck_s1.h5", 1, 4, a.images_s1, 0.5)}
    for name, (path, seed, subj, n, tf) in sets.items():
        if not path.exists() or a.force:
            res[f"synth_{name}"] = generate(path, n_images=n, n_subjects=subj, seed=seed, test_fraction=tf, force=True)
    res["timings_s"]["synth"] = round(time.perf_counter() - t0, 1)
    runs = {"hnnet": "configs/cricothyrotomy/hnnet.toml", "whole": "configs/cricothyrotomy/hnnet_whole.toml"}
    for name, recipe in runs.items():
        t1 = time.perf_counter()
        tables = {"train": TrainConfig, "model": ModelRecipe}
        rec = check_file(load_toml(recipe), tables, recipe)
        tc = dict(rec.get("train", {}))
        for key, val in (("region_steps", a.region_steps), ("keypoint_steps", a.keypoint_steps)):
            if val is not None and not (name == "whole" and key == "region_steps"):
                tc[key] = val
        res[f"train_{name}"] = train(sets["s0"][0], ck / name, cfg=TrainConfig(**tc),
                                     model_config=ModelRecipe(**rec.get("model", {})).to_config(), seed=0, force=True)
        res["timings_s"][f"train_{name}"] = round(time.perf_counter() - t1, 1)
        for split_name, (data, split) in {"s0_test": (sets["s0"][0], "test"), "s1_all": (sets["s1"][0], None)}.items():
            out = work / f"{name}_{split_name}.json"
            r = evaluate_pd(checkpoint=ck / name, data=data, split=split, json_out=out, force=True)
            write_json(r, out, force=True)
            res[f"pd_{name}_{split_name}"] = {k: r.get(k) for k in ("pd_px", "pd_mm", "region_pd", "region_n", "n",
                                                                    "mean_px", "median_px", "mm", "latency_ms")}
    res["timings_s"]["total"] = round(time.perf_counter() - t0, 1)
    write_json(res, a.out, force=True)
    return res


if __name__ == "__main__":
    main()
