"""``make reproduce-closed-loop``: every camera controller on the same replayed tool motion.

Sources (each replayed identically for every controller):

- ``synthetic``: the test split of the data file the camera checkpoints were trained on
  (``checkpoints/reproduce-camera/{dense,gru}``, from ``make reproduce-camera``; the dense
  net's file, which ``make reproduce-camera-closed-loop`` does not change), at most
  ``--synthetic-episodes`` episodes.  Without those checkpoints a small synthetic set is
  generated and small stand-in networks are trained quickly (flagged in the JSON).
- ``grace``: the real GRACE suturing trials (``surgkit ingest grace``), two arms, 30 Hz.
- ``dvrk_bag``: the real dVRK PSM2 bag (``surgkit ingest dvrk-bag --rate 100``), one arm.
- ``jigsaws``: the first JIGSAWS Suturing trial of each surgeon (``surgkit ingest jigsaws``), two
  arms, 30 Hz; no camera model trains on it, and no recipe was chosen by it.

Controllers: static, autocamera, scan, dense, gru, and any other camera controller that
is registered and importable (e.g. the gesture-aware ``grace``).  Writes the JSON, one
short video and a still, and prints a table.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from surgkit.core.subcommand import run_surgkit

BASE_CONTROLLERS = ["static", "autocamera", "scan", "dense", "gru"]
EXTRA_CONTROLLERS = ["grace"]  # run when registered and importable
PAPER = {"dense": {"frames_any_tool_in_view": 1333, "frames": 1333},
         "gru": {"frames_any_tool_in_view": 1282, "frames": 1354, "blind_frames": 72}}


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _surgkit(*args: str) -> None:
    run_surgkit(*args, say=_say)


def jigsaws_trials(root: Path) -> list[str]:
    """Each JIGSAWS Suturing surgeon's first trial under ``root`` (``B002``, ``C001``, ...): real
    two-arm da Vinci motion that no camera model trains on or is tuned by."""
    first: dict[str, str] = {}
    for p in sorted((root / "Suturing" / "kinematics" / "AllGestures").glob("Suturing_*.txt")):
        trial = p.stem.split("_", 1)[1]
        first.setdefault(trial[:1], trial)
    return [first[k] for k in sorted(first)]


def _camera_checkpoints(ckpt_dir: Path, work: Path, seed: int) -> tuple[dict[str, Path], Path, str, bool]:
    """(checkpoints by model, synthetic data file, test split, stand_in?)."""
    from surgkit.core.config import recipe_path
    from surgkit.models.checkpoint import load

    runs = {m: ckpt_dir / m for m in ("dense", "gru")}
    if all((r / "model.pt").exists() for r in runs.values()):
        # the dense net's file: the reproduction's own (the GRU's may be it merged with the motion of
        # make reproduce-camera-closed-loop, whose test split holds other episodes under other ids)
        payload = load(runs["dense"], expect_model="dense")
        data = Path((payload.get("data") or {}).get("path") or "")
        if data.exists():
            return runs, data, "test", False
        _say(f"note: {runs['dense']} was trained on {data}, which is gone; using a fresh synthetic set")
    _say(f"note: no camera checkpoints in {ckpt_dir} (run `make reproduce-camera` for the real ones); "
         "training small stand-in dense/gru networks on a small synthetic set")
    data = work / "synth_camera_small.h5"
    if not data.exists():
        _surgkit("synth", "camera", "-o", str(data), "--minutes", "6", "--episode-seconds", "30", "--seed", str(seed))
    small = work / "standin_checkpoints"
    # the recipes of `make reproduce-camera` (configs/camera), on small budgets
    for m, recipe, budget in (("dense", "dense", ["epochs=6", "windows_per_epoch=100000"]),
                              ("gru", "gru_stage1", ["epochs=8", "select_from=1", "windows_per_epoch=50000"])):
        if not (small / m / "model.pt").exists():
            sets = [a for kv in [*budget, "valid_windows=2000"] for a in ("--set", kv)]
            _surgkit("train", m, "--config", str(recipe_path(f"camera/{recipe}.toml")), "--data", str(data),
                     "--out", str(small / m), "--seed", str(seed), *sets, "--force")
    return {m: small / m for m in ("dense", "gru")}, data, "test", True


def _controllers() -> list[str]:
    from surgkit.models.registry import controllers
    CONTROLLERS = controllers()
    from surgkit.systems.camera.closed_loop import controller_factory

    names = list(BASE_CONTROLLERS)
    for extra in EXTRA_CONTROLLERS:
        if extra in CONTROLLERS:
            try:
                controller_factory(extra)
                names.append(extra)
            except Exception as e:  # registered but not importable yet
                _say(f"note: skipping controller {extra!r}: {e}")
    return names


def _run_grace(spec: dict[str, Any], run: Path, sim, seconds: float | None, seed: int) -> tuple[dict[str, Any], str]:
    """The gesture-aware controller on GRACE trials, one policy per trial.

    With a gesture run (``make reproduce-gestures``) each trial uses the fold model that
    never saw its user (leave-one-user-out); without one the recorded gesture labels
    drive the camera laws (an oracle: it checks the laws, not the recogniser).
    """
    from surgkit.models.registry import make_controller
    from surgkit.data.format import open_file
    from surgkit.systems.camera.closed_loop import run_camera_check
    from surgkit.sim.metrics import combine

    from surgkit.core.errors import SurgkitError

    sf = open_file(spec["data"])
    users = {eid: str(sf.episode_attrs(eid).get("user")) for eid in spec["episodes"]}
    sf.close()
    policies: dict[str, Any] = {}
    mode = f"gesture models from {run} (LOUO fold of each trial's user)"
    try:
        for eid, user in users.items():
            policies[eid] = make_controller("grace", checkpoint=run, fold=user)
    except SurgkitError as e:  # no (complete) gesture run: every trial uses the oracle, never a mix
        mode = f"recorded gesture labels (oracle; gesture run unusable: {e})"
        policies = {eid: make_controller("grace", gestures="labels") for eid in users}
    per, eps = [], []
    for eid, pol in policies.items():
        r = run_camera_check("grace", spec["data"], episodes=[eid], seconds=seconds, policy=pol, sim=sim, seed=seed)
        per.append(r)
        eps.extend(r["episodes"])
    tot = combine(eps, width_px=sim.cfg.camera.width_px)
    wall = sum(e["wall_s"] for e in eps)
    sim_s = sum(e["sim_s"] for e in eps)
    out = {**{k: v for k, v in per[0].items() if k not in tot and k != "episodes"}, **tot, "n": tot["frames"],
           "n_episodes": len(eps), "wall_s": wall, "sim_s": sim_s, "ticks_per_s": tot["frames"] / wall,
           "realtime_factor": sim_s / wall, "grace_mode": mode, "episodes": eps}
    return out, mode


def versus_teacher(r: dict[str, Any], teacher: dict[str, Any]) -> dict[str, Any]:
    """A learned controller's closed-loop figures as ratios to the autocamera's on the same motion
    (``None`` where the autocamera's figure is 0 or missing), and its both-tools share against
    the bar's ``min(0.90, the autocamera's)``."""
    def ratio(a, b):
        return None if a is None or not b else float(a) / float(b)

    both, t_both = r["frac_both_tools_in_view"], teacher["frac_both_tools_in_view"]
    return {"offset_ratio": ratio(r["mean_tool_offset_px"], teacher["mean_tool_offset_px"]),
            "p95_offset_ratio": ratio(r.get("p95_tool_offset_px"), teacher.get("p95_tool_offset_px")),
            "path_ratio": ratio(r["ecm_path_m"], teacher["ecm_path_m"]),
            "zoom_ratio": ratio(r["zoom_m"]["mean"], teacher["zoom_m"]["mean"]),
            "mean_tool_offset_px": r["mean_tool_offset_px"], "p95_tool_offset_px": r.get("p95_tool_offset_px"),
            "mean_tool_offset_frac": r.get("mean_tool_offset_frac"), "p95_tool_offset_frac": r.get("p95_tool_offset_frac"),
            "teacher_mean_tool_offset_px": teacher["mean_tool_offset_px"],
            "frac_both_tools_in_view": both, "teacher_frac_both_tools_in_view": t_both,
            "both_tools_margin": None if both is None or t_both is None else float(both) - min(0.90, float(t_both)),
            "frac_any_tool_in_view": r["frac_any_tool_in_view"], "blind_frames": r["blind_frames"],
            "frames": r["frames"]}


def _fmt(v, spec: str, scale: float = 1.0) -> str:
    return "n/a" if v is None else format(v * scale, spec)


def _row(name: str, src: str, r: dict[str, Any]) -> str:
    return (f"{src:9s} {name:10s} {r['frames']:7d} {_fmt(r['frac_any_tool_in_view'], '7.2f', 100)} "
            f"{_fmt(r['frac_both_tools_in_view'], '7.2f', 100)} {r['blind_frames']:6d} {_fmt(r['ecm_path_m'], '8.3f')} "
            f"{_fmt(r['ecm_jerk'], '10.3g')} {_fmt(r['mean_tool_offset_px'], '8.1f')} {_fmt(r.get('p95_tool_offset_px'), '7.1f')} "
            f"{_fmt(r['zoom_m']['mean'], '7.1f', 1000)} "
            f"{_fmt(r['ticks_per_s'], '8.0f')}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("data/reproduce_closed_loop.json"))
    ap.add_argument("--work", type=Path, default=Path("data/closed_loop"), help="ingested data, video, still")
    ap.add_argument("--checkpoints", type=Path, default=Path("checkpoints/reproduce-camera"))
    ap.add_argument("--realdata", type=Path, default=Path("../shared/realdata"))
    ap.add_argument("--synthetic-episodes", type=int, default=4, help="at most this many synthetic test episodes")
    ap.add_argument("--grace-trials", type=int, default=5, help="at most this many GRACE trials (>= 3)")
    ap.add_argument("--seconds", type=float, default=None, help="cap every episode at S seconds")
    ap.add_argument("--grace-run", type=Path, default=Path("data/reproduce_gestures/grace_w5_abs"),
                    help="gesture run (LOUO folds) for the grace controller; without it recorded labels drive it")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-causes", action="store_true", help="do not measure the closed-loop candidates")
    ap.add_argument("--causes-seconds", type=float, default=60.0,
                    help="replay at most S seconds of each of the first two episodes per source for the candidates")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from surgkit.data.format import open_file
    from surgkit.systems.camera.closed_loop import build_controller, run_camera_check
    from surgkit.sim.config import SceneConfig
    from surgkit.sim.loop import CameraSim

    t_all = time.time()
    args.work.mkdir(parents=True, exist_ok=True)
    ckpts, synth_data, synth_split, stand_in = _camera_checkpoints(args.checkpoints, args.work, args.seed)

    sources: dict[str, dict[str, Any]] = {}
    sf = open_file(synth_data)
    ids = sf.split(synth_split) if synth_split in sf.splits() else sf.episode_ids()[-args.synthetic_episodes:]
    sources["synthetic"] = {"data": synth_data, "episodes": ids[:args.synthetic_episodes]}
    sf.close()

    grace_dir = args.realdata / "grace"
    bag = args.realdata / "dvrk" / "bags" / "pitch_exp_traj_01_test_cropped.bag"
    if grace_dir.exists():
        grace_h5 = args.work / "grace.h5"
        if not grace_h5.exists():
            csvs = sorted(str(p) for p in grace_dir.glob("user*.csv"))
            _surgkit("ingest", "grace", *csvs, "-o", str(grace_h5))
        sf = open_file(grace_h5)
        sources["grace"] = {"data": grace_h5, "episodes": sf.episode_ids()[:args.grace_trials]}
        sf.close()
    else:
        _say(f"note: {grace_dir} is absent; skipping the GRACE trials")
    if bag.exists():
        bag_h5 = args.work / "dvrk_psm2_bag.h5"
        if not bag_h5.exists():
            _surgkit("ingest", "dvrk-bag", str(bag), "-o", str(bag_h5), "--rate", "100")
        sf = open_file(bag_h5)
        sources["dvrk_bag"] = {"data": bag_h5, "episodes": sf.episode_ids()}
        sf.close()
    else:
        _say(f"note: {bag} is absent; skipping the dVRK bag")
    trials = jigsaws_trials(args.realdata / "jigsaws")
    if trials:
        jig_h5 = args.work / "jigsaws_suturing.h5"
        if not jig_h5.exists():
            _surgkit("ingest", "jigsaws", str(args.realdata / "jigsaws"), "--task", "Suturing",
                     *[a for t in trials for a in ("--trial", t)], "-o", str(jig_h5))
        sf = open_file(jig_h5)
        sources["jigsaws"] = {"data": jig_h5, "episodes": sf.episode_ids()}
        sf.close()
    else:
        _say(f"note: no JIGSAWS Suturing kinematics under {args.realdata / 'jigsaws'}; skipping them")

    sim = CameraSim(SceneConfig())
    controllers = _controllers()
    results: dict[str, dict[str, Any]] = {src: {} for src in sources}
    header = (f"{'source':9s} {'controller':10s} {'frames':>7s} {'any%':>7s} {'both%':>7s} {'blind':>6s} "
              f"{'path_m':>8s} {'jerk':>10s} {'off_px':>8s} {'p95_px':>7s} {'zoom_mm':>7s} {'ticks/s':>8s}")
    lines = []
    grace_note = None
    for name in controllers:
        ck = ckpts.get(name)
        for src, spec in sources.items():
            if name == "grace":
                if src != "grace":
                    continue  # the gesture models need GRACE's per-arm streams (quaternions, jaws, ...)
                r, grace_note = _run_grace(spec, args.grace_run, sim, args.seconds, args.seed)
                results[src][name] = r
                lines.append(_row(name, src, r))
                _say(lines[-1] + f"   ({grace_note})")
                continue
            policy = build_controller(name, ck)
            t0 = time.time()
            r = run_camera_check(name, spec["data"], checkpoint=ck, episodes=spec["episodes"], seconds=args.seconds,
                                 policy=policy, sim=sim, seed=args.seed)
            results[src][name] = r
            lines.append(_row(name, src, r))
            _say(lines[-1] + f"   ({time.time() - t0:.0f} s)")

    # speed: a 1354-frame episode (the paper's GRU run length), without and with a 320x240 video
    speed: dict[str, Any] = {}
    first = sources["synthetic"]["episodes"][0]
    for label, vid in (("no_video", None), ("video_320x240", args.work / "gru_synthetic_1354.mp4")):
        r = run_camera_check("gru", synth_data, checkpoint=ckpts["gru"], episodes=[first], seconds=13.53,
                             policy=build_controller("gru", ckpts["gru"]), sim=sim, video=vid,
                             still=args.work / "gru_synthetic_still.png" if vid else None, force=True)
        e = r["episodes"][0]
        if vid is None:
            speed[label] = {"frames": e["frames"], "wall_s": e["wall_s"], "realtime_factor": e["realtime_factor"],
                            "ticks_per_s": e["ticks_per_s"]}
        else:
            v = r["video"]
            speed[label] = {"frames": e["frames"], "wall_s": v["wall_s_with_video"],
                            "realtime_factor": v["realtime_factor_with_video"], "video": v["path"],
                            "still": v["still"], "video_frames": v["frames"], "fps": v["fps"]}
    # one short real-motion video: the GRU on the first GRACE trial
    if "grace" in sources:
        vid = args.work / "gru_grace_10s.mp4"
        run_camera_check("gru", sources["grace"]["data"], checkpoint=ckpts["gru"],
                         episodes=sources["grace"]["episodes"][:1], seconds=10.0,
                         policy=build_controller("gru", ckpts["gru"]), sim=sim, video=vid,
                         still=args.work / "gru_grace_still.png", force=True)
        speed["grace_video"] = str(vid)

    checks = {}
    for name in ("gru", "autocamera"):
        # the static camera's figure is the context: motion that never leaves the first view proves little
        per = {src: {"frac_any_tool_in_view": results[src][name]["frac_any_tool_in_view"],
                     "blind_frames": results[src][name]["blind_frames"],
                     "frac_both_tools_in_view": results[src][name]["frac_both_tools_in_view"],
                     "static_frac_any_tool_in_view": results[src]["static"]["frac_any_tool_in_view"],
                     "static_frac_both_tools_in_view": results[src]["static"]["frac_both_tools_in_view"]}
               for src in sources}
        checks[f"{name}_any_tool_ge_99.5pct_and_no_blind"] = {
            "pass": all(v["frac_any_tool_in_view"] >= 0.995 and v["blind_frames"] == 0 for v in per.values()),
            "per_source": per}
    compare = {src: {n: versus_teacher(results[src][n], results[src]["autocamera"]) for n in ("dense", "gru")}
               for src in sources}
    from surgkit.core.bars import check_bars, load_bars
    from surgkit.core.config import recipe_path

    bars_path = recipe_path("camera/closed_loop_bars.toml")
    bars = load_bars(bars_path)
    known = {b.report for b in bars}
    bars_met = check_bars([b for b in bars if b.report in sources], {src: compare[src]["gru"] for src in sources},
                          manifest=bars_path)
    for src in sorted(known - set(sources)):  # a source whose recording is absent cannot pass its bars
        bars_met.update({b.label: False for b in bars if b.report == src})

    from surgkit.systems.camera import loop_causes

    causes = None
    if not args.skip_causes:
        _say("measuring the closed-loop candidates (docs/SIM.md) ...")
        cause_sources = {src: {"data": spec["data"], "episodes": spec["episodes"][:2]} for src, spec in sources.items()}
        causes = loop_causes.measure(ckpts["gru"], cause_sources, synth_data, seconds=args.causes_seconds)

    report = {
        "controllers": controllers,
        "checkpoints": {k: str(v) for k, v in ckpts.items()},
        "stand_in_checkpoints": stand_in,
        "sources": {src: {"data": str(s["data"]), "episodes": s["episodes"]} for src, s in sources.items()},
        "results": results,
        "checks": checks,
        "grace_controller": grace_note or "not run (controller not available)",
        "learned_vs_autocamera": compare,
        "bars": {"manifest": str(bars_path), "met": bars_met, "all_met": all(bars_met.values())},
        "causes": causes,
        "speed_1354_frames": speed,
        "paper_seed000": PAPER,
        "seconds": round(time.time() - t_all, 1),
    }
    from surgkit.core.jsonio import write_json

    write_json(report, args.out, force=True)
    print(header)
    for ln in lines:
        print(ln)
    print(f"speed (1354 frames, gru): no video {speed['no_video']['realtime_factor']:.1f}x real time "
          f"({speed['no_video']['wall_s']:.2f} s); 320x240 video {speed['video_320x240']['realtime_factor']:.2f}x")
    for k, v in checks.items():
        print(f"{k}: {'PASS' if v['pass'] else 'FAIL'}")
    print(f"{'source':9s} {'model':6s} {'offset x':>8s} {'p95 x':>6s} {'path x':>6s} {'zoom x':>6s} "
          f"{'both%':>6s} {'teacher both%':>13s}")
    for src, per in compare.items():
        for n, c in per.items():
            print(f"{src:9s} {n:6s} {_fmt(c['offset_ratio'], '8.2f')} {_fmt(c['p95_offset_ratio'], '6.2f')} "
                  f"{_fmt(c['path_ratio'], '6.2f')} {_fmt(c['zoom_ratio'], '6.2f')} {_fmt(c['frac_both_tools_in_view'], '6.1f', 100)} "
                  f"{_fmt(c['teacher_frac_both_tools_in_view'], '13.1f', 100)}")
    if causes is not None:
        print("\n".join(loop_causes.table(causes)))
    for label, ok in bars_met.items():
        print(f"{'PASS' if ok else 'FAIL'} {label}")
    print(f"wrote {args.out} in {report['seconds']} s" + ("  [stand-in checkpoints]" if stand_in else ""))
    return 0 if all(bars_met.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
