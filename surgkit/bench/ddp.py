"""``torchrun`` on this machine: every torch trainer on 1 and on N processes, same global batch.

For each trainer the bench makes a small synthetic file, trains it once as ``python -m surgkit
train ...`` and once as ``torchrun --nproc-per-node N -m surgkit train ...`` with the same recipe,
one thread per process, and reports:

* the throughput (the trainer's own windows/s where it counts windows, else steps/s of wall time)
  and its ratio to the one-process run, measured one after the other in this process's run;
* the final validation (or training) score of both runs;
* the largest absolute difference between the two runs' final weights. Models without batch
  norm take the same steps on N processes up to float summation order; with batch norm each rank
  normalises over its own rows (as ``DistributedDataParallel`` does without ``SyncBatchNorm``),
  so the runs differ a little more.

It also runs the closed-loop sweep ``sim camera`` with ``--workers 1`` and ``--workers N`` and
checks the two JSON files are equal apart from timings.

    python -m surgkit.bench.ddp --nproc 2 --work data/ddp --json-out data/ddp.json
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from surgkit.core.jsonio import write_json
from surgkit.sim.metrics import without_timings

PY = [sys.executable, "-m", "surgkit"]
ENV_DROP = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")


def _torchrun() -> str:
    exe = shutil.which("torchrun", path=str(Path(sys.executable).parent)) or shutil.which("torchrun")
    if exe is None:
        raise SystemExit("torchrun is not installed")
    return exe


def _run(cmd: list[str]) -> tuple[str, float]:
    env = {k: v for k, v in os.environ.items() if k not in ENV_DROP}
    env["OMP_NUM_THREADS"] = "1"
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({r.returncode}): {r.stderr[-1500:]}")
    return r.stdout, dt


def _weights(path: Path) -> dict:
    import torch

    return torch.load(path, weights_only=True)["state_dict"]


def _max_diff(a: dict, b: dict) -> float:
    return max((float((a[k].double() - b[k].double()).abs().max()) for k in a if a[k].is_floating_point()),
               default=0.0)


def _json_tail(stdout: str) -> dict:
    """The summary JSON a ``train`` command prints (the last JSON object of its stdout)."""
    i = stdout.find("{")
    return json.loads(stdout[i:]) if i >= 0 else {}


# --- the trainers -----------------------------------------------------------------------------
# each: (make data, train args, the model.pt to compare, throughput and score from the run)

SYNTH = {  # the small file each trainer reads: name -> the `synth` command that makes it
    "camera": ["camera", "--minutes", "2", "--seed", "5", "--episode-seconds", "20"],
    "suturing": ["suturing", "--users", "3", "--trials", "2", "--stitches", "4", "--seed", "1"],
    "neck": ["neck", "--seed", "4", "--subjects", "2", "--images", "24"],
    "drilling": ["drilling", "--seed", "2", "--demos", "4"],
    "conveyor": ["conveyor", "--seed", "3", "--images", "48"],
}


def _data(work: Path, name: str) -> Path:
    """``work/<name>.h5``, made by ``surgkit synth`` the first time."""
    p = work / f"{name}.h5"
    if not p.exists():
        kind, *args = SYNTH[name]
        _run([*PY, "synth", kind, "-o", str(p), *args])
    return p


def _camera_score(run: Path, stdout: str) -> tuple[float, float]:
    s = _json_tail(stdout)
    return float(s["windows_per_s"]), float(s["best_valid_loss"])


def _gesture_score(run: Path, stdout: str) -> tuple[float, float]:
    man = json.loads((run / "gesture_run.json").read_text())
    s = next(iter(man["folds"].values()))["summary"]["left"]
    return float(s["train_windows_per_s"]), float(s["best_val_macro_f1"])


TRAINERS: dict[str, dict] = {
    "gru": {"data": "camera", "model": "model.pt", "score": "best valid loss (m^2)", "rate": "windows/s",
            "args": ["train", "gru", "--epochs", "3", "--batch-size", "16", "--windows-per-epoch", "20000",
                     "--valid-windows", "2000", "--lr", "1e-3", "--seed", "1", "--patience", "50"],
            "read": _camera_score},
    "dense": {"data": "camera", "model": "model.pt", "score": "best valid loss (m^2)", "rate": "windows/s",
              "args": ["train", "dense", "--epochs", "3", "--batch-size", "64", "--lr", "1e-3", "--seed", "1",
                       "--patience", "50"],
              "read": _camera_score},
    "gesture": {"data": "suturing", "model": "louo_1/left/model.pt", "score": "best val macro F1",
                "rate": "windows/s",
                "args": ["train", "gesture", "--fold", "louo:1", "--arm", "left", "--epochs", "4", "--batch-size",
                         "128", "--stride", "1", "--es-patience", "50", "--seed", "0"],
                "read": _gesture_score},
    "gesture-linear": {"data": "suturing", "model": "left/model.pt", "score": "train loss", "rate": None,
                       "args": ["train", "gesture-linear", "--split", "louo:1", "--arm", "left", "--seed", "0"],
                       "read": lambda run, so: (None, float(json.loads((run / "gesture_linear_run.json").read_text())
                                                         ["summary"]["left"]["train_loss"]))},
    "hnnet": {"data": "neck", "model": "model.pt", "score": "final keypoint loss", "rate": None,
              "args": ["train", "hnnet", "--region-steps", "20", "--keypoint-steps", "20", "--batch-size", "8",
                       "--seed", "0"],
              "read": lambda run, so: (None, float(_json_tail(so)["final_loss"]["keypoint"]))},
    "heco": {"data": "drilling", "model": "model.pt", "score": "final loss (eq. 8)", "rate": None,
             "args": ["train", "heco", "--steps", "20", "--seed", "3", "--set", "model.z_dim=4", "--set",
                      "model.hidden=16", "--set", "model.filters=8", "--set", "train.image_batch=16", "--set",
                      "train.seq_batch=4", "--set", "train.log_every=5"],
             "read": lambda run, so: (None, float(_json_tail(so)["final"]["loss"]))},
    "vae": {"data": "drilling", "model": "model.pt", "score": "final loss", "rate": None,
            "args": ["train", "vae", "--steps", "20", "--seed", "3", "--set", "model.z_dim=4", "--set",
                     "model.filters=8", "--set", "train.image_batch=16", "--set", "train.log_every=5"],
            "read": lambda run, so: (None, float(_json_tail(so)["final"]["loss"]))},
    "detector": {"data": "conveyor", "model": "model.pt", "score": "final training loss", "rate": None,
                 "args": ["train", "detector", "--epochs", "1", "--batch-size", "8", "--seed", "0"],
                 "read": lambda run, so: (None, float(_json_tail(so)["final_loss"]))},
}


def bench_trainer(name: str, work: Path, nproc: int) -> dict:
    t = TRAINERS[name]
    data = _data(work, t["data"])
    rows = {}
    for n in (1, nproc):
        run = work / f"{name}_n{n}"
        args = [*t["args"], "--data", str(data), "--out", str(run), "--force", "--threads", "1"]
        cmd = [*PY, *args] if n == 1 else [_torchrun(), "--nproc-per-node", str(n), "--standalone", "-m", "surgkit",
                                           *args]
        stdout, wall = _run(cmd)
        rate, score = t["read"](run, stdout)
        rows[n] = {"processes": n, "wall_s": round(wall, 2), "rate": rate, "score": score}
    a, b = (_weights(work / f"{name}_n{n}" / t["model"]) for n in (1, nproc))
    r1, rn = rows[1]["rate"], rows[nproc]["rate"]
    return {"trainer": name, "score_name": t["score"], "rate_name": t["rate"] or "wall s (incl. start-up)",
            "one": rows[1], "many": rows[nproc], "rate_ratio": (rn / r1) if r1 and rn else None,
            "wall_ratio": rows[1]["wall_s"] / rows[nproc]["wall_s"], "max_weight_diff": _max_diff(a, b)}


def bench_sim_workers(work: Path, nproc: int) -> dict:
    data = _data(work, "camera")
    outs = {}
    for n in (1, nproc):
        j = work / f"sim_camera_w{n}.json"
        _, wall = _run([*PY, "sim", "camera", "--controller", "autocamera", "--data", str(data), "--seconds", "10",
                        "--workers", str(n), "--json-out", str(j), "--force"])
        outs[n] = (json.loads(j.read_text()), wall)
    equal = without_timings(outs[1][0]) == without_timings(outs[nproc][0])
    return {"episodes": len(outs[1][0].get("episodes", [])), "equal": equal,
            "wall_s": {str(n): round(outs[n][1], 2) for n in outs}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nproc", type=int, default=2)
    ap.add_argument("--trainers", default=",".join(TRAINERS))
    ap.add_argument("--work", default="data/ddp")
    ap.add_argument("--json-out", default="data/ddp.json")
    a = ap.parse_args(argv)
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    results = []
    for name in [s for s in a.trainers.split(",") if s]:
        r = bench_trainer(name, work, a.nproc)
        results.append(r)
        ratio = f"{r['rate_ratio']:.2f}x {r['rate_name']}" if r["rate_ratio"] else f"{r['wall_ratio']:.2f}x wall"
        print(f"{name:15s} 1 proc {r['one']['score']:.6g} | {a.nproc} procs {r['many']['score']:.6g} "
              f"({r['score_name']}); {ratio}; max |dw| {r['max_weight_diff']:.2e}", flush=True)
    sim = bench_sim_workers(work, a.nproc)
    print(f"sim camera --workers {a.nproc}: JSON equal to --workers 1: {sim['equal']} ({sim['wall_s']})")
    write_json({"nproc": a.nproc, "cpu_count": os.cpu_count(), "trainers": results, "sim_camera": sim},
               Path(a.json_out))
    return 0 if sim["equal"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
