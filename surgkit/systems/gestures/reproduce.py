"""``make reproduce-gestures``: GRACE (seed 001) gesture recognition on real and synthetic data.

Steps (each result is written to the JSON as soon as it exists, so a partial run
still reports what it measured):

1. **GRACE, paper recipe**: ingest the labelled GRACE CSVs (users 1, 3, 6), train the
   per-arm LSTMs leave-one-user-out with 5-step windows, score online; fusion variants
   (the paper's max-confidence, our joint rule) and causal smoothing are scored on the
   same pass.
2. **GRACE, other configurations**: absolute tip positions (no window-relative subtraction);
   ``--full`` adds a 10- and a 15-step window and no standardisation (each costs about as much
   CPU as the recipe).
3. **Baselines**: majority class and a per-frame logistic regression, per fold.
4. **JIGSAWS Suturing** (surgeons B-F): one G1-G15 LSTM from both arms, LOUO, online.
5. **Synthetic suturing**: LOUO on ``surgkit synth suturing`` data.
6. **The benchmark tables** (:mod:`benchmark`), in two worker processes beside steps 1-5: the
   baselines, the MS-TCN and the GRU, online and offline, LOUO on JIGSAWS and on GRACE, printed
   with the LSTM rows.

GRACE's camera laws against SCAN in the MuJoCo loop are ``make bench-grace-scan``
(:mod:`scan_study`).

The "best configuration" is the one with the highest mean fused macro F1 over the
three GRACE folds (chosen on those three users only, as the issue asks).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.data import streams as S
from surgkit.data.format import open_file
from surgkit.metrics import classification as C
from surgkit.models.checkpoint import source_digest

VARIANTS = [("max_conf", 0.0), ("joint", 0.0), ("max_conf", 0.33), ("joint", 0.2), ("joint", 0.33), ("joint", 0.5)]


def _log(msg: str) -> None:
    print(f"[reproduce-gestures {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _summary(ev: dict) -> dict:
    """Compact per-fold and mean±std figures of one evaluation."""
    out: dict[str, Any] = {"fusion": ev["fusion"], "smooth_s": ev["smooth_s"], "timing": ev["timing"]}
    for k in ("right", "left", "fused", "gesture"):
        if k not in ev:
            continue
        ms = ev["mean_std"][k]
        out[k] = {
            "pooled": {m: ev[k][m] for m in ("macro_f1", "accuracy", "n", "edit", "f1@10", "f1@25", "f1@50")},
            "mean_std": {m: ms[m] for m in C_KEYS},
            "worst_fold": ev["worst_fold"][k],
            "per_fold": {fo: {m: v[k][m] for m in ("macro_f1", "accuracy", "n", "edit", "f1@10", "f1@25", "f1@50")}
                         for fo, v in ev["folds"].items() if k in v},
            "confusion_normalised": ev[k]["confusion_normalised"],
            "labels": ev[k]["labels"],
        }
    out["variants"] = ev["variants"]
    return out


C_KEYS = ("macro_f1", "accuracy", "edit", "f1@10", "f1@25", "f1@50")


def recipe(name: str, sets: Sequence[str] = ()) -> tuple[Any, Any]:
    """``(TrainConfig, ModelRecipe)`` of ``configs/gestures/<name>.toml`` with ``KEY=VALUE`` overrides."""
    from surgkit.core.config import recipe_path, resolve
    from surgkit.systems.gestures.recipe import ModelRecipe
    from surgkit.systems.gestures.train import TrainConfig

    rec = resolve({"train": TrainConfig, "model": ModelRecipe}, config=recipe_path(f"gestures/{name}.toml"), sets=sets)
    return TrainConfig(**rec["train"]), ModelRecipe(**rec["model"])


def _train_eval(data: Path, run: Path, *, recipe_name: str, sets: Sequence[str] = (), seed: int, variants,
                json_out: Path) -> dict:
    """Train every LOUO fold with a recipe (and overrides), evaluate online, summarise."""
    from dataclasses import asdict

    from surgkit.systems.gestures.train import train
    from surgkit.systems.gestures.eval import evaluate

    t0 = time.time()
    tc, m = recipe(recipe_name, sets)
    man = train(data, run, all_folds=True, tc=tc, seed=seed, force=True, **asdict(m))
    t_train = time.time() - t0
    t1 = time.time()
    ev = evaluate(run, data, json_out=json_out, variants=variants)
    from surgkit.core.jsonio import write_json

    write_json(ev, json_out)
    res = _summary(ev)
    res["train"] = {fo: {k: {m: s[m] for m in ("epochs", "best_epoch", "train_seconds", "train_windows_per_s",
                                                "n_train_windows")} for k, s in e["summary"].items()}
                    for fo, e in man["folds"].items()}
    res["train_wall_s"] = round(t_train, 1)
    res["eval_wall_s"] = round(time.time() - t1, 1)
    res["config"] = {"window": m.window, "standardise": m.standardise, "relative_positions": m.relative,
                     "epochs_max": tc.epochs, "stride": tc.stride,
                     "seed": seed, "batch_size": tc.batch_size, "lr_patience": tc.lr_patience,
                     "es_patience": tc.es_patience}
    res["eval_json"] = str(json_out)
    return res


def baselines(data: Path, seed: int = 0) -> dict:
    """Majority class and per-frame logistic regression per LOUO fold (per arm and fused)."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.preprocessing import StandardScaler

    from surgkit.systems.gestures import features as G
    from surgkit.systems.gestures.online import FUSED_NAMES, fuse, fused_truth
    from surgkit.systems.gestures.train import folds_of

    f = open_file(data)
    folds = folds_of(f)
    specs = {"right": G.FeatureSpec(arms=("psm1",), window=1, relative=False),
             "left": G.FeatureSpec(arms=("psm2",), window=1, relative=False)}
    res: dict[str, dict] = {"majority": {}, "logreg": {}}
    for u, sp in folds.items():
        ys: dict[str, dict[str, list]] = {"majority": {}, "logreg": {}}
        probs_te: dict[str, list] = {}
        truth_te: dict[str, list] = {}
        for side, spec in specs.items():
            lab = G.DEFAULT_LABEL[side]
            tr = [(G.raw_features(G.episode_streams(f, e, spec), spec), f.labels(e, lab)) for e in sp["train"]]
            te = [(G.raw_features(G.episode_streams(f, e, spec), spec), f.labels(e, lab)) for e in sp["test"]]
            xtr = np.concatenate([x for x, _ in tr])
            ytr = np.concatenate([y for _, y in tr]).astype(int)
            keep = ytr >= 0
            sc = StandardScaler().fit(xtr[keep])
            lr = LogisticRegression(max_iter=300).fit(sc.transform(xtr[keep]), ytr[keep])
            maj = int(np.bincount(ytr[keep]).argmax())
            n_cls = len(f.label_names(sp["test"][0], lab))
            probs_te[side], truth_te[side] = [], []
            for x, y in te:
                p = np.zeros((len(x), n_cls))
                p[:, lr.classes_] = lr.predict_proba(sc.transform(x))
                probs_te[side].append(p)
                truth_te[side].append(y.astype(int))
                ys["logreg"].setdefault(side, []).append((y.astype(int), p.argmax(1)))
                ys["majority"].setdefault(side, []).append((y.astype(int), np.full(len(y), maj)))
        # fused truth and predictions
        for i in range(len(sp["test"])):
            ft = fused_truth(truth_te["left"][i], truth_te["right"][i])
            pl, pr = probs_te["left"][i], probs_te["right"][i]
            for rule in ("max_conf", "joint"):
                fp = np.array([fuse(pl[t], pr[t], rule) for t in range(len(ft))])
                ys["logreg"].setdefault(f"fused_{rule}", []).append((ft, fp))
            trf = [fused_truth(f.labels(e, S.GESTURE_LEFT), f.labels(e, S.GESTURE_RIGHT)) for e in sp["train"]]
            trf = np.concatenate(trf)
            ys["majority"].setdefault("fused", []).append((ft, np.full(len(ft), int(np.bincount(trf[trf >= 0]).argmax()))))
        for kind in ys:
            res[kind][u] = {}
            for k, trials in ys[kind].items():
                yt = np.concatenate([t for t, _ in trials])
                yp = np.concatenate([p for _, p in trials])
                n_cls = 4 if k.startswith("fused") else (3 if k == "right" else 2)
                sc_ = C.frame_scores(yt, yp, n_cls)
                sc_.pop("confusion_normalised")
                sc_.update(C.segmental_scores(trials))
                res[kind][u][k] = sc_
    out: dict[str, Any] = {"per_fold": res, "mean": {}}
    for kind, per in res.items():
        keys = next(iter(per.values())).keys()
        out["mean"][kind] = {k: {m: C.mean_std([per[u][k][m] for u in per]) for m in ("macro_f1", "accuracy")}
                             for k in keys}
    out["fused_names"] = FUSED_NAMES
    return out


PUBLISHED = {
    "jigsaws": "Published (kinematics only, Suturing LOUO over 8 surgeons, training on 7): accuracy about "
               "0.80-0.89 (MS-TCN family, MS-TCRNet; a transformer 0.893, arXiv 2212.01683). Bars here: "
               "offline accuracy >= 0.80 with edit and F1@10 >= 0.80, online accuracy >= 0.75.",
    "grace": "Paper (seed 001, 10 users): macro F1 0.84, accuracy 0.84 (fused). Bars here: right arm worst "
             "fold >= 0.90 with the mean >= 0.923; left arm >= 0.97 on every fold.",
}


def _tables(res: dict) -> None:
    """The benchmark tables (one row per model) into ``res`` and onto stdout."""
    from surgkit.systems.gestures import benchmark as B

    for name, step, lstm_name, title in (
            ("jigsaws", "jigsaws_suturing", "lstm (window 5, absolute)",
             "JIGSAWS Suturing, LOUO over surgeons B-F (mean ± std over 5 folds)"),
            ("grace", "grace_recipe_w5", "lstm (paper recipe)",
             "GRACE right arm (NH/NP/TB), LOUO over users 1, 3, 6 (3 folds)")):
        got = res.get("benchmark", {}).get(name)
        if not got:
            continue
        rows = {k: got["rows"][k] for k in ("majority", "logreg") if k in got["rows"]}
        lstm = res.get(step, {}).get(got["block"])
        if lstm is not None:
            rows[lstm_name] = {"online": True, "mean_std": lstm["mean_std"], "tick_ms": res[step]["timing"]["step_ms_mean"],
                               "worst_fold": {"fold": lstm["worst_fold"]["fold"], "accuracy": lstm["worst_fold"]["accuracy"]}}
        rows.update({k: got["rows"][k] for m in B.SEQ_MODELS for k in (m, f"{m}_offline") if k in got["rows"]})
        res[f"{name}_table"] = B.table(title, rows) + "\n\n" + PUBLISHED[name]
        print(res[f"{name}_table"] + "\n", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("data/reproduce_gestures.json"))
    ap.add_argument("--work", type=Path, default=Path("data/reproduce_gestures"))
    ap.add_argument("--realdata", type=Path, default=Path("../shared/realdata"))
    ap.add_argument("--epochs", type=int, default=None, help="override every recipe's epochs (configs/gestures/*.toml)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sets", default="grace,jigsaws",
                    help="comma-separated data sets: grace (the GRACE steps, synthetic suturing and the GRACE "
                    "table) and/or jigsaws (the JIGSAWS LSTM and the JIGSAWS table)")
    ap.add_argument("--quick", action="store_true", help="paper recipe, baselines and synthetic only")
    ap.add_argument("--full", action="store_true", help="also a 10- and a 15-step window and no standardisation "
                    "(each costs about as much CPU as the recipe)")
    a = ap.parse_args(argv)
    sets = {x.strip() for x in a.sets.split(",") if x.strip()}
    if not sets or sets - {"grace", "jigsaws"}:
        ap.error(f"--sets takes grace and/or jigsaws, got {a.sets!r}")
    budget = [f"epochs={a.epochs}"] if a.epochs is not None else []
    import torch

    torch.set_num_threads(1)
    a.work.mkdir(parents=True, exist_ok=True)
    res: dict[str, Any] = {"paper": {"macro_f1": 0.84, "accuracy": 0.84, "users": 10, "online_tick_ms": 30},
                           "steps_s": {}}
    t_all = time.time()

    def save() -> None:
        from surgkit.core.jsonio import write_json

        res["total_s"] = round(time.time() - t_all, 1)
        write_json(res, a.out)

    def timed(name: str, fn):
        t0 = time.time()
        _log(f"{name} ...")
        try:
            res[name] = fn()
        except Exception as e:  # keep going: one failing step must not hide the others
            res[name] = {"error": f"{e.__class__.__name__}: {e}"}
            _log(f"{name} FAILED: {e}")
        res["steps_s"][name] = round(time.time() - t0, 1)
        save()

    jroot = a.realdata / "jigsaws" / "Suturing"
    jobs: dict = {}
    inputs: dict[str, str] = {}  # the recordings the steps read, for the provenance
    if not a.quick:
        # the sequence-model and baseline rows (the longest steps) train in two processes of their own
        # beside the rest, longest first, so the three processes share the two cores to the end
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        from surgkit.systems.gestures import benchmark as B

        files = B.ingest_sets(jroot if jroot.is_dir() and "jigsaws" in sets else None,
                              sorted((a.realdata / "grace").glob("user*_*.csv")) if "grace" in sets else [],
                              a.work / "tcn")
        pool = ProcessPoolExecutor(2, mp_context=mp.get_context("spawn"))
        for name, model, mode in B.jobs([n for n in ("jigsaws", "grace") if n in files]):
            jobs[(name, model, mode)] = pool.submit(B.sequence_job, name, files[name], model, a.work / "tcn",
                                                    a.seed, a.epochs, mode)
        _log(f"{len(jobs)} sequence-model and baseline jobs ({', '.join(files)}) started in two more processes")
    grace_dir = a.realdata / "grace"
    gfile = a.work / "grace.h5"
    have_grace = grace_dir.is_dir() and any(grace_dir.glob("user*_*.csv"))
    if "grace" not in sets:
        pass
    elif have_grace:
        from surgkit.data.readers.grace import ingest_grace

        ingest_grace(sorted(grace_dir.glob("user*_*.csv")), gfile, force=True)
        inputs["grace"] = source_digest(sorted(grace_dir.glob("user*_*.csv")), grace_dir)
        timed("grace_recipe_w5", lambda: _train_eval(gfile, a.work / "grace_w5", recipe_name="grace", sets=budget,
                                                       seed=a.seed, variants=VARIANTS,
                                                       json_out=a.work / "grace_w5_eval.json"))
        timed("grace_baselines", lambda: baselines(gfile, a.seed))
        if not a.quick:
            # absolute tip positions (no window-relative subtraction): the per-frame logistic
            # regression baseline, which sees them, beats the recipe on the right arm
            timed("grace_w5_abs", lambda: _train_eval(gfile, a.work / "grace_w5_abs",
                                                      recipe_name="grace_absolute", sets=budget, seed=a.seed,
                                                      variants=VARIANTS, json_out=a.work / "grace_w5_abs_eval.json"))
        if a.full:
            # a longer window (1/3 s instead of 1/6 s), every 4th frame to keep the CPU cost near the recipe's
            timed("grace_w10", lambda: _train_eval(gfile, a.work / "grace_w10", recipe_name="grace",
                                                   sets=["window=10", "stride=4", *budget], seed=a.seed,
                                                   variants=[("max_conf", 0.0), ("joint", 0.0), ("joint", 0.2)],
                                                   json_out=a.work / "grace_w10_eval.json"))
        if a.full:
            timed("grace_w5_nostd", lambda: _train_eval(gfile, a.work / "grace_w5_nostd", recipe_name="grace",
                                                        sets=["standardise=false", "stride=3", *budget], seed=a.seed,
                                                        variants=[("max_conf", 0.0), ("joint", 0.0), ("joint", 0.2)],
                                                        json_out=a.work / "grace_w5_nostd_eval.json"))
            timed("grace_w15", lambda: _train_eval(gfile, a.work / "grace_w15", recipe_name="grace",
                                                   sets=["window=15", "stride=4", *budget], seed=a.seed,
                                                   variants=[("max_conf", 0.0), ("joint", 0.0), ("joint", 0.2)],
                                                   json_out=a.work / "grace_w15_eval.json"))
        # choose the best configuration on the three users (mean fused macro F1 over folds)
        best = None
        for cfg_name in ("grace_recipe_w5", "grace_w5_abs", "grace_w10", "grace_w5_nostd", "grace_w15"):
            r = res.get(cfg_name)
            if not r or "variants" not in r:
                continue
            for vname, v in r["variants"].items():
                score = v["fused"]["mean_macro_f1"]
                if best is None or score > best["mean_fused_macro_f1"]:
                    best = {"config": cfg_name, "variant": vname, "mean_fused_macro_f1": score,
                            "right": v["right"], "left": v["left"], "fused": v["fused"]}
        rec = res.get("grace_recipe_w5", {}).get("variants", {}).get("max_conf+ema0s")
        res["grace_side_by_side"] = {"paper_recipe": {"config": "grace_recipe_w5", "variant": "max_conf+ema0s",
                                                      **(rec or {})}, "best": best}
        save()
    else:
        res["grace_recipe_w5"] = {"skipped": f"no GRACE CSVs under {grace_dir}"}
    if jroot.is_dir() and not a.quick and "jigsaws" in sets:
        def jig() -> dict:
            from surgkit.data.readers.jigsaws import ingest_jigsaws

            jfile = a.work / "jigsaws_suturing.h5"
            ingest_jigsaws(jroot, jfile, force=True, labelled_only=True)
            inputs["jigsaws_suturing"] = source_digest(sorted(p for p in jroot.rglob("*") if p.is_file()
                                                              and p.relative_to(jroot).parts[0] != "video"), jroot)
            out = {"recipe": "configs/gestures/jigsaws_suturing.toml"}
            out.update(_train_eval(jfile, a.work / "jigsaws_w5", recipe_name="jigsaws_suturing", sets=budget,
                                   seed=a.seed, variants=[("max_conf", 0.0), ("max_conf", 0.33), ("max_conf", 1.0)],
                                   json_out=a.work / "jigsaws_eval.json"))
            return out

        timed("jigsaws_suturing", jig)

    def synth() -> dict:
        from surgkit.systems.gestures.synth import write

        sfile = a.work / "synth_suturing.h5"
        write(sfile, users=4, trials=2, seed=a.seed, stitches=5, force=True)
        inputs["synthetic"] = f"surgkit synth suturing: users 4, trials 2, stitches 5, seed {a.seed}"
        return _train_eval(sfile, a.work / "synth_w5", recipe_name="synth_suturing", sets=budget, seed=a.seed,
                           variants=[("max_conf", 0.0), ("joint", 0.0), ("joint", 0.33)],
                           json_out=a.work / "synth_eval.json")

    if "grace" in sets:
        timed("synthetic", synth)
    from surgkit.models.checkpoint import git_commit

    res["provenance"] = {"commit": git_commit(), "seed": a.seed, "data_sha256": inputs}
    if jobs:
        bench: dict[str, Any] = {}
        for (name, model, mode), job in jobs.items():
            entry = bench.setdefault(name, {"block": B.BLOCKS[name], "rows": {}, "wall_s": {}})
            tag = model if model == "baselines" else f"{model}_{mode}"
            try:
                got = job.result()
                entry["rows"].update(got["rows"])
                entry["wall_s"][tag] = got["wall_s"]
            except Exception as e:  # keep going: one failing step must not hide the others
                entry["rows"][tag] = {"error": f"{e.__class__.__name__}: {e}"}
                _log(f"benchmark rows {name}/{tag} FAILED: {e}")
        res["benchmark"] = bench
        pool.shutdown()
        _tables(res)
    save()
    prov = res["provenance"]
    print(f"commit {prov['commit']}, seed {prov['seed']}; data sha256: "
          + "; ".join(f"{k} {v[:16] if ' ' not in v else v}" for k, v in prov["data_sha256"].items()), flush=True)
    _log(f"done in {res['total_s']} s -> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
