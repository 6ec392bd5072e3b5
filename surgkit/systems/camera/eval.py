"""``surgkit eval --metric euclid``: score a dense or GRU camera checkpoint (seed 000 §4).

Teacher-forced scores: for every frame, the network's ECM tip against the
recorded one, as the paper's Figs. 5 and 9 do, with the error split into zoom
(along the keyhole -> ECM line) and pan/tilt (across it). The GRU is scored in
its deployed streaming mode (state carried through the episode, primed with the
first row), computed in one batched torch pass that the tests check against the
per-tick Policy; the paper's windowed mode is scored on a subsample of frames
(re-running 50 steps per frame costs 50x) and compared with streaming.

Baselines on the same frames: *persistence* (the ECM stays where it was at the
last tick) and *teacher replay* (autocamera episodes: the teacher's noise-free
command ``ecm_cmd_m``). ``active`` restricts to frames where the teacher is
re-aiming or zooming (``teacher_active``), where copying the ECM history earns
nothing; ``persistence_ratio`` is persistence's mean error over the model's there.

Rollout (GRU): the streaming Policy is fed its own outputs as ECM history for a
whole episode (no MuJoCo), starting from the recorded first ECM position, and
compared with the teacher's run on the same tool motion (the recorded ECM of
autocamera episodes).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.metrics import euclid

WINDOWED_MAX_FRAMES = 20_000  # windowed scoring subsample (frames)


def _active_mask(ep) -> np.ndarray | None:
    if "teacher_active" in ep.streams:
        return np.asarray(ep.streams["teacher_active"]).reshape(-1) > 0
    return None


def _block(pred: np.ndarray, true: np.ndarray, active: np.ndarray | None, persist_err: np.ndarray | None) -> dict:
    out = euclid.full_summary(pred, true)
    if active is not None:
        a = euclid.full_summary(pred[active], true[active])
        if persist_err is not None:
            a["persistence_ratio"] = euclid.persistence_ratio(persist_err[active], euclid.distances_mm(pred[active], true[active]))
        out["active"] = a
    return out


def _scores(preds: list[np.ndarray], eps: list, which: list[int] | None = None) -> dict:
    """Full block, plus per-operator blocks, over the episodes in ``which``."""
    which = list(range(len(eps))) if which is None else which

    def cat(idx):
        p = np.concatenate([preds[i] for i in idx])
        t = np.concatenate([eps[i].ecm for i in idx])
        acts = [_active_mask(eps[i]) for i in idx]
        act = np.concatenate(acts) if all(a is not None for a in acts) else None
        pers = np.concatenate([euclid.distances_mm(_persistence(eps[i]), eps[i].ecm) for i in idx])
        return _block(p, t, act, pers)

    out = cat(which)
    ops = sorted({eps[i].operator or "unknown" for i in which})
    out["by_operator"] = {op: cat([i for i in which if (eps[i].operator or "unknown") == op]) for op in ops}
    return out


def _persistence(ep) -> np.ndarray:
    return np.concatenate([ep.ecm[:1], ep.ecm[:-1]], 0)


def gru_streaming_teacher_forced(model, ep) -> np.ndarray:
    """Streaming predictions with the recorded ECM history: one torch pass over the primed episode."""
    import torch

    from surgkit.systems.camera.data import gru_rows

    rows = gru_rows(ep.psm1, ep.psm2, ep.ecm)
    w = model.cfg.window
    rows = np.concatenate([np.repeat(rows[:1], w - 1, 0), rows], 0)
    with torch.inference_mode():
        x = torch.from_numpy(rows.astype(np.float32))[None].to(next(model.parameters()).device)
        raw, _ = model.forward_seq_raw(x)
        raw = raw[0, w - 1:].double().cpu().numpy()
    d = raw * model.cfg.out_scale_m
    return ep.ecm_prev + d if model.cfg.residual else d


def gru_windowed_teacher_forced(model, ep, frames: np.ndarray) -> np.ndarray:
    """Windowed (paper) predictions at ``frames``: each from a fresh 50-step window."""
    import torch

    from surgkit.systems.camera.data import gru_rows

    rows = gru_rows(ep.psm1, ep.psm2, ep.ecm)
    w = model.cfg.window
    rows = np.concatenate([np.repeat(rows[:1], w - 1, 0), rows], 0).astype(np.float32)
    out = []
    dev = next(model.parameters()).device
    with torch.inference_mode():
        for i in range(0, len(frames), 1024):
            f = frames[i:i + 1024]
            idx = f[:, None] + np.arange(w)[None, :]
            raw = model.forward_seq_raw(torch.from_numpy(rows[idx]).to(dev))[0][:, -1].double().cpu().numpy()
            out.append(raw)
    d = np.concatenate(out) * model.cfg.out_scale_m if out else np.zeros((0, 3))
    return ep.ecm_prev[frames] + d if model.cfg.residual else d


def rollout(policy, ep) -> np.ndarray:
    """Feed the policy its own outputs as ECM history over the whole episode; (N, 3) ECM tips."""
    policy.reset()
    out = np.empty((ep.n, 3))
    ecm = ep.ecm[0]
    for t in range(ep.n):
        ecm = policy.step({"psm1_tip_m": ep.psm1[t], "psm2_tip_m": ep.psm2[t], "ecm_tip_m": ecm})
        out[t] = ecm
    return out


GATE_STATES = tuple(f"{s}_{z}" for s in ("still", "moving") for z in ("zoom_in", "hold", "zoom_out"))


def zoom_gate_steps(ep, run: np.ndarray) -> dict[str, np.ndarray] | None:
    """Per-tick step along the scope (mm) of a free run ``run`` (N, 3) and of the autocamera from
    the same camera, sorted by the teacher's two zoom gates at that camera (where a free run's zoom
    goes wrong).

    The camera at tick k is the command the run's last two tips imply through the servo lag; the
    tools' stillness comes from the teacher's own trace (it depends on the tools alone); the zone
    from the farther tool's radial fraction (inner / outer zone). Returns ``{state: (n, 2)
    array of [model step, teacher step]}`` for :data:`GATE_STATES`, or None where the episode
    cannot be labelled (not a synth autocamera episode with the default teacher).
    """
    from surgkit.systems.camera.data import gru_rows
    from surgkit.systems.camera.teacher import (episode_keyhole, expert_context, expert_labels, implied_command,
                                                teacher_rule, zone_fraction)

    try:
        ctx = expert_context(ep)
    except SurgkitError:
        return None
    K = episode_keyhole(ep)
    rule = teacher_rule()
    inner, outer = rule.inner, rule.outer
    prev = np.concatenate([run[:1], run[:-1]])  # ecm(k-1): the history the model read at tick k
    prev2 = np.concatenate([prev[:1], prev[:-1]])
    ins, d = implied_command(prev[None], prev2[None], ctx[None, :, 6:7], K)
    r = zone_fraction(K + ins[0] * d[0], d[0], ep.psm1, ep.psm2, rule)[:, 0]
    teacher = expert_labels(gru_rows(ep.psm1, ep.psm2, run)[None], ctx[None], K)[0]
    u = (prev - K) / np.linalg.norm(prev - K, axis=1, keepdims=True)
    steps = np.stack([np.sum((run - prev) * u, 1), np.sum((teacher - prev) * u, 1)], 1) * 1e3
    still = ctx[:, 5] > 0.5
    zones = {"zoom_in": r < inner, "hold": (r >= inner) & (r <= outer), "zoom_out": r > outer}
    ok = np.arange(ep.n) >= 2  # the servo inversion needs two ticks of history
    return {f"{sn}_{zn}": steps[ok & sm & zm] for sn, sm in (("still", still), ("moving", ~still))
            for zn, zm in zones.items()}


def _gate_summary(parts: list[dict[str, np.ndarray]]) -> dict:
    out = {}
    for state in GATE_STATES:
        a = np.concatenate([p[state] for p in parts]) if parts else np.zeros((0, 2))
        out[state] = {"n": int(len(a)),
                      "model_step_mm": float(np.mean(a[:, 0])) if len(a) else None,
                      "teacher_step_mm": float(np.mean(a[:, 1])) if len(a) else None,
                      "model_frac_over_0.3mm": float(np.mean(np.abs(a[:, 0]) > 0.3)) if len(a) else None}
    return out


def evaluate(checkpoint, data, split=None, episodes=None, json_out=None, plot=None, seed=0, *,
             rollout_episodes: int | None = None, log=None, device: str = "cpu", **kwargs) -> dict:
    """Score ``checkpoint`` on ``data`` (``split`` or ``episodes``; default every episode).

    :param device: where the teacher-forced GRU passes run (``cpu`` or ``cuda``); the policies of the
        rollouts and the dense net run in numpy on the CPU either way.
    """
    import torch

    from surgkit.core.device import resolve_device

    from surgkit.systems.camera.policies.learned import DensePolicy, GRUPolicy
    from surgkit.data.format import open_file
    from surgkit.models import checkpoint as ckpt
    from surgkit.systems.camera.data import load_episodes

    torch.set_num_threads(1)
    log = log or (lambda m: print(m, file=sys.stderr))
    t0 = time.perf_counter()
    payload = ckpt.load(checkpoint, expect_model=("dense", "gru"))
    _, model = ckpt.build_model(payload)
    model.to(resolve_device(device))
    name = payload["model"]
    f = open_file(data)
    if episodes:
        ids = list(episodes)
        have = set(f.episode_ids())
        missing = [e for e in ids if e not in have]
        if missing:
            raise SurgkitError(f"no episode {missing[0]!r}", path=data, field="--episode")
    elif split:
        ids = f.split(split)
    else:
        ids = f.episode_ids()
    f.close()
    eps = load_episodes(data, ids, extras=("ecm_cmd_m", "teacher_active"))
    for ep in eps:
        ep.ecm_prev = _persistence(ep)
    trained_on = set((payload.get("extra") or {}).get("train_episodes", []))
    same_file = (payload.get("data") or {}).get("path") == str(Path(data).resolve())
    overlap = sorted(set(ids) & trained_on) if same_file else []
    if overlap:
        log(f"warning: {len(overlap)} scored episode(s) were in the training split (e.g. {overlap[0]})")

    if name == "dense":
        pol = DensePolicy(model, payload)
        preds = [pol.predict(np.concatenate([ep.psm1, ep.psm2], 1)).astype(np.float64) for ep in eps]
    else:
        preds = [gru_streaming_teacher_forced(model, ep) for ep in eps]

    result: dict = {"metric": "euclid", "model": name, "checkpoint": str(payload["path"]), "data": str(data),
                    "split": split, "episodes": len(eps), "train_overlap_episodes": len(overlap)}
    if name == "gru":
        result["mode"] = "streaming"
    result.update(_scores(preds, eps))

    # baselines on the same frames
    base = {"persistence": _scores([_persistence(ep) for ep in eps], eps)}
    auto = [i for i, ep in enumerate(eps) if ep.operator == "autocamera" and "ecm_cmd_m" in ep.streams]
    if auto:
        tr_preds = [np.asarray(ep.streams["ecm_cmd_m"], float) if i in auto else ep.ecm for i, ep in enumerate(eps)]
        base["teacher_replay"] = _scores(tr_preds, eps, auto)
    result["baselines"] = base

    if name == "gru":
        # the paper's windowed mode on a subsample, and its agreement with streaming
        rng = np.random.default_rng(seed)
        total = sum(ep.n for ep in eps)
        frac = min(1.0, WINDOWED_MAX_FRAMES / max(total, 1))
        wp, wt, ws = [], [], []
        for ep, p in zip(eps, preds):
            fr = np.flatnonzero(rng.random(ep.n) < frac)
            if len(fr):
                wp.append(gru_windowed_teacher_forced(model, ep, fr))
                wt.append(ep.ecm[fr])
                ws.append(p[fr])
        if wp:
            wp, wt, ws = np.concatenate(wp), np.concatenate(wt), np.concatenate(ws)
            wblock = euclid.full_summary(wp, wt)
            d = euclid.distances_mm(wp, ws)
            wblock["vs_streaming_median_mm"] = float(np.median(d))
            wblock["vs_streaming_p99_mm"] = float(np.percentile(d, 99))
            wblock["vs_streaming_max_mm"] = float(np.max(d))
            result["windowed"] = wblock
        # closed-loop rollout against the teacher's own run
        pol = GRUPolicy(model, payload, mode="streaming")
        ro_eps = [ep for ep in eps if ep.operator == "autocamera"] or []
        if rollout_episodes is not None:
            ro_eps = ro_eps[:rollout_episodes]
        if ro_eps:
            errs, finals, per, gates = [], [], [], []
            for ep in ro_eps:
                run = rollout(pol, ep)
                e = euclid.distances_mm(run, ep.ecm)
                g = zoom_gate_steps(ep, run)
                if g is not None:
                    gates.append(g)
                errs.append(e)
                last = max(1, int(round(ep.rate_hz)))
                finals.append(float(np.mean(e[-last:])))
                per.append(float(np.mean(e)))
            e = np.concatenate(errs)
            result["rollout"] = {"mean_mm": float(np.mean(e)), "p95_mm": float(np.percentile(e, 95)),
                                 "max_mm": float(np.max(e)),
                                 "seconds": float(np.mean([ep.n / ep.rate_hz for ep in ro_eps])),
                                 "episodes": len(ro_eps), "last_second_mean_mm": float(np.mean(finals)),
                                 "worst_episode_mean_mm": float(np.max(per)), "reference": "teacher (autocamera episodes' recorded ECM)",
                                 "n": int(e.size)}
            if gates:  # where the free run's zoom goes wrong: its step against the teacher's, by gate
                result["rollout"]["zoom_gates"] = {"episodes": len(gates), **_gate_summary(gates)}

    err = np.concatenate([euclid.distances_mm(p, ep.ecm) for p, ep in zip(preds, eps)])
    png = Path(plot) if plot else (Path(json_out).with_suffix(".png") if json_out and str(json_out) != "-" else None)
    if png is not None:
        title = f"{name} ({'streaming' if name == 'gru' else 'frame'}): {len(err):,} frames"
        euclid.histogram_png(err, png, title)
        result["histogram_png"] = str(png)
    log(f"{name}: Euclidean error, {len(err):,} frames\n" + euclid.terminal_histogram(err))
    result["seconds"] = round(time.perf_counter() - t0, 2)
    return result


# ---------------------------------------------------------------- demo and reproduce glue

def train_recipe(model: str, recipe: str, data: Path, out: Path, seed: int, sets: Sequence[str] = ()) -> dict:
    """Train ``model`` with ``configs/camera/<recipe>.toml`` and ``KEY=VALUE`` overrides (a new run in ``out``)."""
    from surgkit.core.config import recipe_path, resolve
    from surgkit.models import registry
    from surgkit.systems.camera.train import TrainConfig, train

    rec = resolve({"train": TrainConfig, "model": registry.get(model).Config},
                  config=recipe_path(f"camera/{recipe}.toml"), sets=sets)
    return train(model, data, out, seed=seed, force=True, cfg=TrainConfig(**rec["train"]), model_config=rec["model"])


# the GRU demo's budget: the stage-1 recipe on a few epochs of small ones; the weight average
# follows a few hundred steps instead of a thousand, which a 3-epoch run would not outgrow
DEMO_GRU_BUDGET = ("epochs=3", "select_from=1", "windows_per_epoch=12000", "valid_windows=6000", "ema=0.99")


def demo_step(out: Path, ckpt: Path, seed: int) -> dict:
    """``make demo``: 10 min of simulated data -> short dense and GRU training -> euclid scores.

    10 minutes (10 episodes) is the smallest file whose stratified test split holds an
    autocamera episode, which the GRU's rollout score needs. The networks train with the recipes
    of ``make reproduce-camera`` (``configs/camera/{dense,gru_stage1}.toml``) on small budgets."""
    from surgkit.systems.camera.synth import generate

    out, ckpt = Path(out), Path(ckpt)
    data = out / "camera_demo.h5"
    generate(data, 10.0, seed, force=True)
    d = train_recipe("dense", "dense", data, ckpt / "camera_dense", seed,
                     ["epochs=3", "windows_per_epoch=40000", "valid_windows=20000"])
    g = train_recipe("gru", "gru_stage1", data, ckpt / "camera_gru", seed, DEMO_GRU_BUDGET)
    quiet = lambda m: None  # noqa: E731
    rd = evaluate(ckpt / "camera_dense", data, split="test", log=quiet, plot=out / "camera_dense_euclid.png")
    rg = evaluate(ckpt / "camera_gru", data, split="gru/test", log=quiet, rollout_episodes=1,
                  plot=out / "camera_gru_euclid.png")
    import json

    from surgkit.core.fileio import write_text_atomic

    for name, r in (("dense", rd), ("gru", rg)):
        write_text_atomic(out / f"camera_{name}_euclid.json", json.dumps(r, indent=2, default=float) + "\n")
    return {"test_frames": rd["n"], "dense_within_10mm": round(rd["within_10mm"], 3),
            "dense_pan_tilt_within_10mm": round(rd["pan_tilt"]["within_10mm"], 3),
            "gru_within_1mm": round(rg["within_1mm"], 4),
            "gru_active_persistence_ratio": round(rg["active"]["persistence_ratio"] or 0, 2),
            "gru_rollout_mean_mm": round(rg["rollout"]["mean_mm"], 2) if "rollout" in rg else None,
            "train_windows_per_s": {"dense": round(d["windows_per_s"]), "gru": round(g["windows_per_s"])}}


def reproduce_summary(data_dir: str | Path = "data", t0_file: str | Path | None = None,
                      out: str | Path = "data/reproduce_camera.json", bars: str | Path | None = None,
                      run_dir: str | Path = "checkpoints/reproduce-camera") -> dict:
    """Collect the JSONs ``make reproduce-camera`` wrote into one report with its pass bars.

    :param bars: the bar manifest (default ``configs/camera/bars.toml``, see :mod:`surgkit.core.bars`).
    :param run_dir: the folder holding the target's runs (``dense``, ``gru``, ``gru_stage1_seedS``, ...).
    """
    import json

    from surgkit.core.bars import check_bars, load_bars
    from surgkit.core.config import recipe_path
    from surgkit.core.fileio import write_text_atomic
    from surgkit.models import checkpoint as ckpt
    from surgkit.systems.camera.train import best_scores

    bars_path = Path(bars) if bars is not None else recipe_path("camera/bars.toml")
    bar_list = load_bars(bars_path)  # a bad manifest fails before any report is read
    d = Path(data_dir)
    load = lambda n: json.loads((d / n).read_text())  # noqa: E731
    gt, gs = load("reproduce_camera_gru_test.json"), load("reproduce_camera_gru_seed1.json")
    dt, ds = load("reproduce_camera_dense_test.json"), load("reproduce_camera_dense_seed1.json")
    lat = load("reproduce_camera_latency.json")
    runs = {}
    run_dir = Path(run_dir)
    # dense, the GRU's stages and seeds (gru_stage1[_seedS], gru_seedS; whatever the recipe left), the kept gru
    extra = sorted(q.name for q in run_dir.glob("gru_*") if (q / "model.pt").exists())
    for name in ["dense", *extra, "gru"]:
        p = ckpt.load(run_dir / name, expect_model=name.split("_")[0])
        ts = p["train_state"]
        runs[name] = {"epochs": ts["epoch"], "best_epoch": ts["best_epoch"],
                      "loss": ts["train_config"].get("loss", "mse"),
                      **best_scores(ts["history"], ts["best_epoch"], ts["best"],
                                     ts["train_config"].get("select", "loss")),
                      "config": p["config"],
                      "train_config": ts["train_config"],
                      "windows_per_s_median": float(np.median([h["windows_per_s"] for h in ts["history"]])),
                      "train_seconds": float(sum(h["seconds"] for h in ts["history"])),
                      "init_from": p.get("extra", {}).get("init_from")}
    met = check_bars(bar_list, {"gru_test": gt, "gru_seed1": gs, "dense_test": dt, "dense_seed1": ds,
                                "latency": lat}, manifest=bars_path)
    pick = lambda r: {k: r.get(k) for k in ("n", "within_1mm", "within_10mm", "median_mm", "p95_mm", "max_mm")}  # noqa: E731
    rep = {
        "bars_met": met,
        "gru": {s: {**pick(r), "active": r["active"], "rollout": r.get("rollout"),
                    "zoom": pick(r["zoom"]), "pan_tilt": pick(r["pan_tilt"]),
                    "windowed": r.get("windowed")} for s, r in (("test", gt), ("seed1", gs))},
        "dense": {s: {**pick(r), "zoom": pick(r["zoom"]), "pan_tilt": pick(r["pan_tilt"])}
                  for s, r in (("test", dt), ("seed1", ds))},
        "baselines_test": {k: {**pick(v), "active_mean_mm": v.get("active", {}).get("mean_mm")}
                           for k, v in gt["baselines"].items()},
        "latency": {k: lat[k] for k in ("dense_ms", "dense_p99_ms", "gru_windowed_ms", "gru_windowed_p99_ms",
                                        "gru_streaming_ms", "gru_streaming_p99_ms", "streaming_speedup",
                                        "dense_torch_ms", "gru_streaming_torch_ms", "streaming_vs_windowed_mm",
                                        "dense_cold_ms", "gru_streaming_cold_ms", "block_ticks",
                                        "load_average", "cpu") if k in lat},
        "training": runs,
        "files": {k: str(d / f"reproduce_camera_{k}.json") for k in ("gru_test", "gru_seed1", "dense_test",
                                                                      "dense_seed1", "latency")},
    }
    if (d / "reproduce_camera_pick.json").exists():  # which seed's GRU was kept, by its validation free run
        rep["gru_pick"] = load("reproduce_camera_pick.json")
    if t0_file is not None and Path(t0_file).exists():
        rep["wall_s"] = round(time.time() - float(Path(t0_file).read_text().strip()), 1)
    write_text_atomic(out, json.dumps(rep, indent=2, default=float) + "\n")
    return rep


if __name__ == "__main__":  # python -m surgkit.systems.camera.eval summary DATA_DIR T0_FILE OUT [BARS [RUNS]]
    args = sys.argv[1:]
    if args[:1] == ["summary"]:
        try:
            r = reproduce_summary(*args[1:])
        except SurgkitError as e:
            print(f"error: {e}", file=sys.stderr)
            sys.exit(2)
        print("\n".join(f"{k}: {v}" for k, v in r["bars_met"].items()))
        print(f"wall_s: {r.get('wall_s')}")
