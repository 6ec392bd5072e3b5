"""``kill -9`` at random moments during ``ingest``, ``data split``, ``train gesture`` and ``train gru``.

An ``ingest`` or ``data split`` trial starts the command, sends SIGKILL after a random delay drawn
uniformly over the first 80 % of the command's measured duration (on a loaded machine a run may
still finish first; such a trial counts as not killed), and checks what is left:

* ``ingest grace``: the output is absent or exactly the uninterrupted output (every stream);
  rerunning it gives that output and leaves no temporary or lock file;
* ``data split``: the file is byte-identical to before, or holds the new splits and otherwise
  the same episodes (never partial); it always opens;
* ``train gesture`` and ``train gru``: kills timed by the run's own progress and kills inside
  each checkpoint write; every checkpoint present loads, and ``--resume`` reaches final weights
  whose sha256 equals the uninterrupted run's, the same curves and ``eval`` figures apart from
  paths and timings, with no temporary or lock file left; a finished run and an empty run folder
  resumed (:mod:`surgkit.bench.kill_gesture`, :mod:`surgkit.bench.kill_gru`).

A count of 0 skips that command (and its reference run).

    python -m surgkit.bench.kill_trials --trials 20 --train-trials 20 --gru-trials 20 \
        --work data/kill_trials --json-out data/kill_trials.json
"""
from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from surgkit.bench.kill_gru import leftovers as _leftovers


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


def _without_rows(v):
    """The report without its per-trial rows (the summary printed on stdout)."""
    return {k: _without_rows(x) for k, x in v.items() if k != "rows"} if isinstance(v, dict) else v


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=20, help="trials of ingest and of data split")
    ap.add_argument("--train-trials", type=int, default=20, help="random-kill trials of train gesture")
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
    if a.trials:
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
    for name, n, fn in todo:
        rows = []
        for i in range(n):
            rows.append(fn(i))
            print(f"{name} {i + 1}/{n}: {rows[-1]}", file=sys.stderr)
        rep[name] = {"trials": len(rows), "killed": sum(r["killed"] for r in rows), "ok": sum(r["ok"] for r in rows),
                     "rows": rows}
    from surgkit.bench import kill_gesture, kill_gru

    if a.train_trials:
        rep["train_gesture"] = kill_gru.run(sk, work, a.train_trials, rng, bench=kill_gesture.Bench,
                                            name="train_gesture")
    if a.gru_trials:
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
