"""``make reproduce-drilling``: seed 003's Table II in closed loop, and the fine-tuned HECO.

Steps (each a library call of the commands in docs/DRILLING.md, fixed budgets in steps):

1. demonstrations: 110 on the eggshell, 10 on the fine-tuning shell (``synth drilling``);
2. training: HECO and the VAE on the 110 (``configs/drilling/{heco,vae}.toml``), then HECO
   fine-tuned on the 10 (``configs/drilling/heco_finetune.toml``, ``--init-from`` the first);
3. Table II: ``sim drilling`` for heco, vae, clc and expert on the same ``--shells`` seeded test
   shells, at two seeds; the fine-tuned HECO (and the pre-trained one, and the expert) on the
   fine-tuning shell;
4. the t-SNE plots of the latent space (Fig. 8) for HECO and the VAE;
5. the bars of the issue, checked on the numbers, in one JSON.

Runs of the closed loop go to ``--jobs`` worker processes (one controller and seed each).
"""
from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

CONTROLLERS = ("heco", "vae", "clc", "expert")


def _sim(job: dict[str, Any]) -> dict[str, Any]:
    from surgkit.core.jsonio import write_json
    from surgkit.systems.drilling.closed_loop import simulate

    t0 = time.perf_counter()
    r = simulate(job["controller"], job["shells"], job["seed"], shell_kind=job["shell"],
                 checkpoint=job.get("checkpoint"), record=job.get("record"), force=True)
    r["wall_s"] = time.perf_counter() - t0
    write_json(r, job["json"], force=True)
    return {k: r[k] for k in ("controller", "seed", "shell_kind", "n", "success", "success_ci95", "time_s",
                              "time_s_sd", "jerk_score", "msj_m2_s6", "ldlj", "failures", "breakthrough_by",
                              "wall_s", "checkpoint")}


def _train(model: str, recipe: Path, data: Path, out: Path, seed: int, init_from: Path | None = None) -> dict:
    from surgkit.core.config import resolve
    from surgkit.models import registry
    from surgkit.systems.drilling.train import TrainConfig, train

    tables = {"train": TrainConfig, "model": registry.get(model).Config}
    rec = resolve(tables, config=recipe, flags={}, sets=[])
    return train(model, data, out, cfg=TrainConfig(**rec["train"]), model_config=rec["model"], seed=seed,
                 init_from=init_from, force=True, log=print)


def _bars(rows: dict[str, dict]) -> dict[str, Any]:
    """The issue's bars, per seed, from the Table II rows."""
    out: dict[str, Any] = {}
    for seed in sorted({r["seed"] for r in rows.values() if r["shell_kind"] == "eggshell"}):
        g = {r["controller"]: r for r in rows.values() if r["seed"] == seed and r["shell_kind"] == "eggshell"}
        h, e = g["heco"], g["expert"]
        out[f"seed_{seed}"] = {
            "heco_success_ge_0.917": h["success"] >= 0.917,
            "heco_above_vae": h["success"] > g["vae"]["success"],
            "heco_above_clc": h["success"] > g["clc"]["success"],
            "heco_jerk_below_expert": (h["jerk_score"] or 1e9) < (e["jerk_score"] or 0),
            "heco_faster_than_expert": (h["time_s"] or 1e9) < (e["time_s"] or 0),
        }
    ft = [r for r in rows.values() if r["shell_kind"] == "finetune" and r["controller"] == "heco_finetuned"]
    if ft:
        out["finetuned_success_ge_0.90"] = ft[0]["success"] >= 0.90
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("data/reproduce_drilling"))
    ap.add_argument("--checkpoints", type=Path, default=Path("checkpoints/reproduce-drilling"))
    ap.add_argument("--configs", type=Path, default=Path("configs/drilling"))
    ap.add_argument("--out", type=Path, default=Path("data/reproduce_drilling.json"))
    ap.add_argument("--shells", type=int, default=60)
    ap.add_argument("--seeds", type=str, default="0,1")
    ap.add_argument("--demos", type=int, default=110)
    ap.add_argument("--ft-demos", type=int, default=10)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--skip-data", action="store_true", help="Reuse the demonstration files in --work.")
    ap.add_argument("--skip-train", action="store_true", help="Reuse the runs in --checkpoints.")
    a = ap.parse_args(argv)
    from surgkit.core.jsonio import write_json
    from surgkit.systems.drilling.evaluate import evaluate_jerk, evaluate_tsne
    from surgkit.systems.drilling.synth import generate

    t0 = time.perf_counter()
    a.work.mkdir(parents=True, exist_ok=True)
    pre, ft = a.work / "demos_pre.h5", a.work / "demos_ft.h5"
    timings: dict[str, float] = {}
    summary: dict[str, Any] = {"shells": a.shells, "seeds": a.seeds}
    if not a.skip_data:
        t = time.perf_counter()
        summary["demos_pre"] = generate(pre, a.demos, 0, force=True)
        summary["demos_ft"] = generate(ft, a.ft_demos, 0, finetune=True, force=True)
        timings["demos_s"] = time.perf_counter() - t
    ck = a.checkpoints
    runs = {"heco": ck / "heco", "vae": ck / "vae", "heco_finetuned": ck / "heco_finetuned"}
    if not a.skip_train:
        t = time.perf_counter()
        summary["train_heco"] = _train("heco", a.configs / "heco.toml", pre, runs["heco"], 0)
        timings["train_heco_s"] = time.perf_counter() - t
        t = time.perf_counter()
        summary["train_vae"] = _train("vae", a.configs / "vae.toml", pre, runs["vae"], 0)
        timings["train_vae_s"] = time.perf_counter() - t
        t = time.perf_counter()
        summary["train_heco_finetuned"] = _train("heco", a.configs / "heco_finetune.toml", ft,
                                                 runs["heco_finetuned"], 0, init_from=runs["heco"])
        timings["train_finetune_s"] = time.perf_counter() - t
    seeds = [int(s) for s in a.seeds.split(",")]
    jobs = []
    for seed in seeds:
        for c in CONTROLLERS:
            jobs.append({"controller": c, "seed": seed, "shells": a.shells, "shell": "eggshell",
                         "checkpoint": str(runs[c]) if c in runs else None,
                         "json": a.work / f"table2_{c}_seed{seed}.json",
                         "record": a.work / f"runs_{c}_seed{seed}.h5" if seed == seeds[0] else None})
    for name, c in (("heco_finetuned", "heco"), ("heco_pretrained", "heco"), ("expert", "expert")):
        jobs.append({"controller": c, "seed": seeds[0], "shells": a.shells, "shell": "finetune",
                     "checkpoint": str(runs["heco_finetuned" if name == "heco_finetuned" else "heco"]) if c == "heco" else None,
                     "json": a.work / f"finetune_{name}_seed{seeds[0]}.json", "label": name})
    t = time.perf_counter()
    with ProcessPoolExecutor(max_workers=max(1, a.jobs)) as ex:
        results = list(ex.map(_sim, jobs))
    timings["sims_s"] = time.perf_counter() - t
    rows = {}
    for job, r in zip(jobs, results):
        label = job.get("label", job["controller"])
        r["controller"] = label
        rows[f"{job['shell']}/{label}/seed{job['seed']}"] = r
    summary["table2"] = rows
    summary["jerk_of_demos"] = {k: v for k, v in evaluate_jerk(data=pre).items() if k != "episodes"}
    summary["tsne"] = {m: evaluate_tsne(checkpoint=runs[m], data=pre, episodes=[f"demo_{k:03d}" for k in range(8)],
                                        plot=a.work / f"tsne_{m}.png", seed=0) for m in ("heco", "vae")}
    summary["bars"] = _bars(rows)
    timings["total_s"] = time.perf_counter() - t0
    summary["timings"] = timings
    write_json(summary, a.out, force=True)
    print(json.dumps({"table2": {k: {f: v[f] for f in ("success", "success_ci95", "time_s", "jerk_score", "failures")}
                                 for k, v in rows.items()}, "bars": summary["bars"], "timings": timings}, indent=1))
    return summary


if __name__ == "__main__":
    main()
