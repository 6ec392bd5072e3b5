"""``make reproduce-drilling``: seed 003's Table II in closed loop, and the fine-tuned HECO.

Steps (each a library call of the commands in docs/DRILLING.md, fixed budgets in steps):

1. demonstrations: 110 on the eggshell, 10 on the fine-tuning shell (``synth drilling``);
2. training: HECO and the VAE on the 110 (``configs/drilling/{heco,vae}.toml``), then HECO
   fine-tuned on the 10 (``configs/drilling/heco_finetune.toml``, ``--init-from`` the first);
3. Table II: ``sim drilling`` for heco, vae, clc and expert on the same ``--shells`` seeded test
   shells, at two seeds; the fine-tuned HECO (and the pre-trained one, and the expert) on the
   fine-tuning shell;
4. the t-SNE plots of the latent space (Fig. 8) for HECO and the VAE;
5. the bars of the issue, checked on the numbers, in one JSON with the provenance (the commit, every
   seed, a sha256 of each demonstration file's images and streams), and Table II printed beside
   the paper's.

HECO and the VAE train side by side in two processes; runs of the closed loop go to ``--jobs``
worker processes (one controller and seed each).
"""
from __future__ import annotations

import argparse
import json
import time
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

CONTROLLERS = ("heco", "vae", "clc", "expert")
PAPER = {"heco": "91.7 %, 107 s, 4", "vae": "16.7 %, 133 s, 19", "clc": "33 %, 91 s, 9",
         "expert": "100 %, 148 s, 7 (manual)", "heco_finetuned": '"satisfactory"'}
DIGESTED = ("encoded", "action_m", "burr_m")  # what a demonstration file's seed fixes


def _sim(job: dict[str, Any]) -> dict[str, Any]:
    from surgkit.core.jsonio import write_json
    from surgkit.systems.drilling.closed_loop import simulate

    t0 = time.perf_counter()
    r = simulate(job["controller"], job["shells"], job["seed"], shell_kind=job["shell"],
                 checkpoint=job.get("checkpoint"), record=job.get("record"), force=True,
                 video=job.get("video"), still=job.get("still"))
    r["wall_s"] = time.perf_counter() - t0
    write_json(r, job["json"], force=True)
    return {k: r.get(k) for k in ("controller", "seed", "shell_kind", "n", "success", "success_ci95", "time_s",
                                  "time_s_sd", "jerk_score", "msj_m2_s6", "ldlj", "failures", "breakthrough_by",
                                  "wall_s", "checkpoint", "video")}


def _train(model: str, recipe: Path, data: Path, out: Path, seed: int, init_from: Path | None = None) -> dict:
    from surgkit.core.config import resolve
    from surgkit.models import registry
    from surgkit.systems.drilling.train import TrainConfig, train

    tables = {"train": TrainConfig, "model": registry.get(model).Config}
    rec = resolve(tables, config=recipe, flags={}, sets=[])
    return train(model, data, out, cfg=TrainConfig(**rec["train"]), model_config=rec["model"], seed=seed,
                 init_from=init_from, force=True, log=print)


def _train_job(job: dict[str, Any]) -> dict:
    t = time.perf_counter()
    r = _train(job["model"], Path(job["recipe"]), Path(job["data"]), Path(job["out"]), job["seed"],
               init_from=None if job.get("init_from") is None else Path(job["init_from"]))
    r["wall_s_total"] = time.perf_counter() - t
    return r


def _sim_jobs(work: Path, runs: dict[str, Path], seeds: list[int], shells: int) -> dict[str, list[dict]]:
    """Every closed-loop job, grouped by the trained model it needs (``none``, ``vae``, ``heco``,
    ``heco_finetuned``): Table II per seed, and the fine-tuning shell."""
    after: dict[str, list[dict]] = {"none": [], "vae": [], "heco": [], "heco_finetuned": []}
    for seed in seeds:
        for c in CONTROLLERS:
            after[c if c in runs else "none"].append(
                {"controller": c, "seed": seed, "shells": shells, "shell": "eggshell",
                 "checkpoint": str(runs[c]) if c in runs else None, "json": work / f"table2_{c}_seed{seed}.json",
                 "record": work / f"runs_{c}_seed{seed}.h5" if seed == seeds[0] else None})
    for c in ("heco", "vae"):  # the mp4 and the still of the first test shell's run
        after[c].append({"controller": c, "seed": seeds[0], "shells": 1, "shell": "eggshell", "checkpoint": str(runs[c]),
                         "json": work / f"video_{c}.json", "video": work / f"{c}_shell0.mp4",
                         "still": work / f"{c}_shell0.png", "label": f"video_{c}"})
    for name, c, need in (("heco_finetuned", "heco", "heco_finetuned"), ("heco_pretrained", "heco", "heco"),
                          ("expert", "expert", "none")):
        after[need].append({"controller": c, "seed": seeds[0], "shells": shells, "shell": "finetune",
                            "checkpoint": str(runs[need]) if need in runs else None,
                            "json": work / f"finetune_{name}_seed{seeds[0]}.json", "label": name})
    return after


def table(rows: dict[str, dict]) -> str:
    """Table II as measured, one line per controller, shell and seed, beside the paper's."""
    head = f"{'controller':<16}{'shell':<10}{'seed':>5}{'n':>5}  {'success (Wilson 95 %)':<24}{'time s':>8}" \
           f"{'jerk':>7}  {'failures b/i/t':<15}paper (success, time, jerk)"
    lines = [head, "-" * len(head)]
    for r in rows.values():
        lo, hi = r["success_ci95"]
        f = r["failures"]
        t = "-" if r["time_s"] is None else f"{r['time_s']:.1f}"
        j = "-" if r["jerk_score"] is None else f"{r['jerk_score']:.2f}"
        lines.append(f"{r['controller']:<16}{r['shell_kind']:<10}{r['seed']:>5}{r['n']:>5}  "
                     f"{r['success']:>6.1%} ({lo:.1%}-{hi:.1%}){'':<4}{t:>8}{j:>7}  "
                     f"{f['breakthrough']}/{f['incomplete_window']}/{f['time_out']:<11}"
                     f"{PAPER.get(r['controller'], '') if r['shell_kind'] == 'eggshell' or 'finetuned' in r['controller'] else ''}")
    return "\n".join(lines)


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
    seeds = [int(s) for s in a.seeds.split(",")]
    after = _sim_jobs(a.work, runs, seeds, a.shells)
    train_jobs = {m: {"model": m, "recipe": str(a.configs / f"{m}.toml"), "data": str(pre), "out": str(runs[m]),
                      "seed": 0} for m in ("heco", "vae")}
    train_jobs["heco_finetuned"] = {"model": "heco", "recipe": str(a.configs / "heco_finetune.toml"), "data": str(ft),
                                    "out": str(runs["heco_finetuned"]), "seed": 0, "init_from": str(runs["heco"])}
    t = time.perf_counter()
    sims: list = []
    # Two processes, one thread each. Work is queued as soon as what it needs exists: the two
    # trainings first, the sims that need no model beside them, then the fine-tune (the longest
    # chain) ahead of the sims of the models it waits for.
    # spawn, not fork: the demonstrations rendered through EGL in this process, and a forked child's
    # first renderer then waits forever on the parent's GL state
    with ProcessPoolExecutor(max_workers=max(2, a.jobs), mp_context=multiprocessing.get_context("spawn")) as ex:
        pending = {} if a.skip_train else {m: ex.submit(_train_job, train_jobs[m]) for m in ("heco", "vae")}
        sims += [(job, ex.submit(_sim, job)) for job in after["none"]]

        def done(m: str) -> None:
            if m in pending:
                summary[f"train_{m}"] = pending[m].result()
                timings[f"train_{m}_done_s"] = time.perf_counter() - t

        done("vae")
        done("heco")
        if not a.skip_train:
            pending["heco_finetuned"] = ex.submit(_train_job, train_jobs["heco_finetuned"])
        sims += [(job, ex.submit(_sim, job)) for job in after["heco"] + after["vae"]]
        done("heco_finetuned")
        sims += [(job, ex.submit(_sim, job)) for job in after["heco_finetuned"]]
        results = [(job, f.result()) for job, f in sims]
    timings["train_and_sims_s"] = time.perf_counter() - t
    rows = {}
    for job, r in results:
        label = job.get("label", job["controller"])
        if "video" in job:
            summary.setdefault("videos", {})[label] = r["video"]
            continue
        r["controller"] = label
        rows[f"{job['shell']}/{label}/seed{job['seed']}"] = r
    summary["table2"] = rows
    from surgkit.systems.drilling.figures import plot_depth_traces

    summary["depth_trace"] = plot_depth_traces(
        [(c, a.work / f"runs_{c}_seed{seeds[0]}.h5", "run_000") for c in CONTROLLERS], a.work / "depth_trace.png",
        title=f"depth error on the first test shell (seed {seeds[0]})")
    summary["jerk_of_demos"] = {k: v for k, v in evaluate_jerk(data=pre).items() if k != "episodes"}
    summary["tsne"] = {m: evaluate_tsne(checkpoint=runs[m], data=pre, episodes=[f"demo_{k:03d}" for k in range(8)],
                                        plot=a.work / f"tsne_{m}.png", seed=0) for m in ("heco", "vae")}
    summary["bars"] = _bars(rows)
    from surgkit.models.checkpoint import content_digest, git_commit

    summary["provenance"] = {"commit": git_commit(), "seeds": {"demos_pre": 0, "demos_ft": 0, "train": 0,
                                                              "test_shells": seeds},
                             "data_sha256": {p.name: content_digest(p, DIGESTED) for p in (pre, ft)}}
    timings["total_s"] = time.perf_counter() - t0
    summary["timings"] = timings
    write_json(summary, a.out, force=True)
    print(table(rows))
    print(json.dumps({"bars": summary["bars"], "timings": timings, "provenance": summary["provenance"]}, indent=1))
    return summary


if __name__ == "__main__":
    main()
