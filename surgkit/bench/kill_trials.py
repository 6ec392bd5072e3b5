"""``kill -9`` at random moments during ``ingest``, ``data split`` and ``train gesture``.

Each trial starts the command, sends SIGKILL after a random delay drawn uniformly over the first
80 % of the command's measured duration (on a loaded machine a run may still finish first; such a
trial counts as not killed), and checks what is left:

* ``ingest grace``: the output is absent or exactly the uninterrupted output (every stream);
  rerunning it gives that output and leaves no temporary or lock file;
* ``data split``: the file is byte-identical to before, or holds the new splits and otherwise
  the same episodes (never partial); it always opens;
* ``train gesture``: every checkpoint present loads; ``--resume`` reaches final weights whose
  sha256 equals the uninterrupted run's, with no temporary file left;
* ``train gru``: the same, plus ``eval`` equal apart from paths and timings, a kill inside each
  epoch's checkpoint write, a finished run and an empty run folder resumed
  (:mod:`surgkit.bench.kill_gru`).

A count of 0 skips that command (and its reference run).

    python -m surgkit.bench.kill_trials --trials 20 --train-trials 20 --gru-trials 20 \
        --work data/kill_trials --json-out data/kill_trials.json
"""
from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

GESTURE = ["--fold", "louo:2", "--arm", "left", "--seed", "3", "--batch-size", "256", "--es-patience", "50",
           "--stride", "2", "--threads", "1", "--epochs", "3"]


def _run(cmd: list[str], delay: float | None) -> tuple[bool, float]:
    """Run ``cmd``; SIGKILL it after ``delay`` s (None: let it finish). Returns (killed, seconds)."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        p.wait(timeout=delay)
        if delay is None and p.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed: {p.stderr.read()}")
        return False, time.perf_counter() - t0
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGKILL)
        p.wait()
        return True, time.perf_counter() - t0


def _leftovers(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.name.endswith((".tmp", ".lock")))


def weights_sha(model_pt: Path) -> str:
    import torch

    sd = torch.load(model_pt, weights_only=True)["state_dict"]
    h = hashlib.sha256()
    for k in sorted(sd):
        h.update(k.encode())
        h.update(sd[k].cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def trial_ingest(sk: str, work: Path, csv: Path, ref: dict, dur: float, rng) -> dict:
    from surgkit.bench.write_race import same, streams_of

    out = work / "ingest" / "out.h5"
    shutil.rmtree(out.parent, ignore_errors=True)
    out.parent.mkdir(parents=True)
    killed, at = _run([sk, "ingest", "grace", str(csv), "-o", str(out)], rng.uniform(0, 0.8 * dur))
    state = "absent" if not out.exists() else ("complete" if same(streams_of(out), ref) else "WRONG")
    left = _leftovers(out.parent)
    _run([sk, "ingest", "grace", str(csv), "-o", str(out), "--force"], None)
    ok = state in ("absent", "complete") and same(streams_of(out), ref) and not _leftovers(out.parent)
    return {"killed": killed, "at_s": round(at, 2), "output": state, "left_by_kill": left, "ok": bool(ok)}


def trial_split(sk: str, work: Path, src: Path, dur: float, rng) -> dict:
    from surgkit.data import open_file

    f = work / "split" / "f.h5"
    shutil.rmtree(f.parent, ignore_errors=True)
    f.parent.mkdir(parents=True)
    shutil.copy(src, f)
    before = f.read_bytes()
    killed, at = _run([sk, "data", "split", str(f), "--by", "episode", "--prefix", "k"], rng.uniform(0, 0.8 * dur))
    if f.read_bytes() == before:
        state = "unchanged"
    else:
        g = open_file(f)
        try:
            state = "split" if g.split("k/train") and g.episode_ids() == open_file(src).episode_ids() else "WRONG"
        finally:
            g.close()
    left = _leftovers(f.parent)
    return {"killed": killed, "at_s": round(at, 2), "file": state, "left_by_kill": left,
            "ok": state in ("unchanged", "split")}


def trial_train(sk: str, work: Path, data: Path, want: str, dur: float, rng, i: int) -> dict:
    import torch

    out = work / "train" / f"t{i}"
    shutil.rmtree(out, ignore_errors=True)
    killed, at = _run([sk, "train", "gesture", "--data", str(data), "--out", str(out), *GESTURE],
                      rng.uniform(0, 0.8 * dur))
    loads = True
    for p in out.rglob("*.pt") if out.exists() else []:
        try:
            torch.load(p, weights_only=True)
        except Exception:
            loads = False
    d = out / "louo_2" / "left"
    epochs = int(torch.load(d / "last.pt", weights_only=True)["train_state"]["epoch"]) if (d / "last.pt").exists() \
        else 0
    left = _leftovers(out) if out.exists() else []
    _run([sk, "train", "gesture", "--data", str(data), "--out", str(out), *GESTURE, "--resume"], None)
    equal = weights_sha(d / "model.pt") == want
    return {"killed": killed, "at_s": round(at, 2), "epochs_saved": epochs, "checkpoints_load": loads,
            "left_by_kill": left, "resumed_weights_equal": equal, "ok": loads and equal and not _leftovers(out)}


def _without_rows(v):
    """The report without its per-trial rows (the summary printed on stdout)."""
    return {k: _without_rows(x) for k, x in v.items() if k != "rows"} if isinstance(v, dict) else v


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=20, help="trials of ingest and of data split")
    ap.add_argument("--train-trials", type=int, default=20, help="trials of train gesture")
    ap.add_argument("--gru-trials", type=int, default=20, help="random-kill trials of train gru")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, default=Path("data/kill_trials"))
    ap.add_argument("--json-out", type=Path, default=None)
    a = ap.parse_args(argv)
    from surgkit.bench.write_race import streams_of, write_csv

    sk = str(Path(sys.executable).with_name("surgkit"))
    rng = np.random.default_rng(a.seed)
    work = a.work
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    rep: dict = {"seed": a.seed, "uninterrupted_s": {}}
    todo = []
    if a.trials:
        csv = work / "user1_1.csv"
        write_csv(csv, 20000, seed=0)
        _, t_ingest = _run([sk, "ingest", "grace", str(csv), "-o", str(work / "ref.h5")], None)
        ref = streams_of(work / "ref.h5")
        todo += [("ingest", a.trials, lambda i: trial_ingest(sk, work, csv, ref, t_ingest, rng))]
    if a.trials or a.train_trials:
        data = work / "syn.h5"
        # through the CLI: the bench layer does not import a system
        _run([sk, "synth", "suturing", "-o", str(data), "--users", "3", "--trials", "1", "--seed", "1", "--stitches",
              "3"], None)
    if a.trials:
        shutil.copy(data, work / "split_timing.h5")
        _, t_split = _run([sk, "data", "split", str(work / "split_timing.h5"), "--by", "episode", "--prefix", "k"],
                          None)
        shutil.copy(data, work / "split_src.h5")
        todo += [("data_split", a.trials, lambda i: trial_split(sk, work, work / "split_src.h5", t_split, rng))]
        rep["uninterrupted_s"].update(ingest=round(t_ingest, 1), split=round(t_split, 1))
    if a.train_trials:
        _, t_train = _run([sk, "train", "gesture", "--data", str(data), "--out", str(work / "full"), *GESTURE], None)
        want = weights_sha(work / "full" / "louo_2" / "left" / "model.pt")
        todo += [("train_gesture", a.train_trials, lambda i: trial_train(sk, work, data, want, t_train, rng, i))]
        rep["uninterrupted_s"]["train"] = round(t_train, 1)
    for name, n, fn in todo:
        rows = []
        for i in range(n):
            rows.append(fn(i))
            print(f"{name} {i + 1}/{n}: {rows[-1]}", file=sys.stderr)
        rep[name] = {"trials": len(rows), "killed": sum(r["killed"] for r in rows), "ok": sum(r["ok"] for r in rows),
                     "rows": rows}
    if a.gru_trials:
        from surgkit.bench import kill_gru

        rep["train_gru"] = kill_gru.run(sk, work, a.gru_trials, rng)
    text = json.dumps(rep, indent=2)
    print(json.dumps(_without_rows(rep), indent=2))
    if a.json_out is not None:
        from surgkit.core.fileio import write_text_atomic

        write_text_atomic(a.json_out, text + "\n")
    return rep


if __name__ == "__main__":
    r = main()
    sys.exit(0 if all(r[k]["ok"] == r[k]["trials"] for k in ("ingest", "data_split", "train_gesture", "train_gru")
                      if k in r) else 1)
