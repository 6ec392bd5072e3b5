"""``kill -9`` during ``train gru`` (the camera GRU), then ``--resume``: kill_trials' camera part.

A tiny run (a 1.5 min ``synth camera`` file, 4 epochs of 300 windows, ``--threads 1``) is trained
once uninterrupted, then scored with ``eval --metric euclid`` on ``gru/test``. Then:

* **random kills**, timed by the run's own progress so that the load on the machine does not
  push them before the first checkpoint or past the end: an anchor is drawn uniformly among the
  start and the first three checkpoints, and SIGKILL follows it after a delay uniform over 90 %
  of the reference run's time from that anchor to the next checkpoint. Anchored at the start, the
  kill lands before the first checkpoint (unless this run starts faster than the reference);
  anchored at the k-th checkpoint, somewhere in epoch k + 1 or its checkpoint write. A run that
  finishes first counts as not killed;
* **kills in the middle of a checkpoint write**, one per epoch: the CLI runs with ``os.fsync``
  wrapped (in the child process only, by this bench) so that right after the temporary
  ``.model.pt.*.tmp`` of the k-th checkpoint is complete and synced, before it is published, it
  marks the moment and waits; the bench then sends SIGKILL. Random kills rarely land in that
  window (a few tens of ms per epoch);
* a **finished run** resumed: exit 0, no byte and no mtime of its folder changes;
* **no checkpoint yet** (an empty run folder) resumed: it trains from the start.

After each kill: the ``model.pt`` present (if any) loads with surgkit's checkpoint loader
(weights only, no pickle) and ``loss.csv`` is whole. ``--resume`` then must exit 0 and give the
reference's sha256 of the kept state dict, its ``loss.png`` bytes, its ``loss.csv`` apart from
the timing columns, its ``eval`` JSON apart from paths and timings (and the histogram PNG's
bytes), and leave no temporary or lock file.
"""
from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

DATA = ["--minutes", "1.5", "--seed", "5", "--episode-seconds", "10"]
GRU = ["--epochs", "4", "--windows-per-epoch", "300", "--valid-windows", "200", "--batch-size", "4",
       "--segment-len", "200", "--seed", "3", "--lr", "1e-3", "--threads", "1"]
EPOCHS = 4
TIMING_COLUMNS = ("windows_per_s", "seconds")  # loss.csv columns that measure the machine
EVAL_VOLATILE = ("checkpoint", "data", "histogram_png", "seconds")  # paths and the wall time

# runs the surgkit console script with os.fsync wrapped: after the PAUSE_AT-th fsync of a
# temporary file of one of the outputs PAUSE_NAMES (complete and synced, not yet published) it
# writes PAUSE_MARK and sleeps, so the bench can SIGKILL it exactly there
PAUSE = """
import os, runpy, sys, time
real, at, mark, seen = os.fsync, int(os.environ["PAUSE_AT"]), os.environ["PAUSE_MARK"], [0]
names = tuple("." + n + "." for n in os.environ["PAUSE_NAMES"].split(","))
def fsync(fd):
    real(fd)
    name = os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))
    if name.startswith(names) and name.endswith(".tmp"):
        seen[0] += 1
        if seen[0] == at:
            with open(mark, "w") as f:
                f.write(name)
            time.sleep(600)
os.fsync = fsync
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def watch(cmd: list[str], *, delay: float | None = None, after: int = 0, until=None, watch: Sequence[Path] = (),
           env: dict | None = None, timeout: float = 900.0) -> dict:
    """Run ``cmd``; SIGKILL it ``delay`` s after the ``after``-th publication of one of the files
    ``watch`` (0: the start), or as soon as ``until()``. Returns whether it was killed, when, and
    when each publication happened (a new inode of the file: every publish is a rename or link)."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         env=None if env is None else {**os.environ, **env})
    published: list[float] = []
    ino: dict[Path, tuple] = {}
    killed = False
    while p.poll() is None:
        now = time.perf_counter() - t0
        for w in watch:
            try:
                st = w.stat()
                if (st.st_ino, st.st_mtime_ns) != ino.get(w):
                    ino[w] = (st.st_ino, st.st_mtime_ns)
                    published.append(now)
            except FileNotFoundError:
                pass
        anchor = 0.0 if after == 0 else (published[after - 1] if len(published) >= after else None)
        if (delay is not None and anchor is not None and now >= anchor + delay) or (until is not None and until()) \
                or now > timeout:
            p.send_signal(signal.SIGKILL)
            killed = True
            break
        time.sleep(0.005)
    p.wait()
    err = p.stderr.read()
    if not killed and p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}): {err}")
    return {"killed": killed, "at_s": time.perf_counter() - t0, "published_s": published}


def weights_sha(model_pt: Path, expect_model: str = "gru") -> str:
    """sha256 over the kept state dict's names and tensor bytes, loaded by surgkit's loader."""
    from surgkit.models import checkpoint as ckpt

    sd = ckpt.load(model_pt, expect_model=expect_model)["state_dict"]
    h = hashlib.sha256()
    for k in sorted(sd):
        h.update(k.encode())
        h.update(sd[k].cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def curves(run: Path) -> list[dict] | None:
    """``loss.csv`` without the timing columns; None when a row does not fit the header."""
    with open(run / "loss.csv", newline="") as f:
        rows = list(csv.reader(f))
    if not rows or any(len(r) != len(rows[0]) for r in rows):
        return None
    return [{k: v for k, v in zip(rows[0], r) if k not in TIMING_COLUMNS} for r in rows[1:]]


def leftovers(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.name.endswith((".tmp", ".lock")))


def snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.rglob("*"))
            if p.is_file()}


class Bench:
    """The reference run and the checks every trial makes against it.

    A subclass for another trainer (:mod:`surgkit.bench.kill_gesture`) sets ``WRITES`` (the
    outputs whose temporary files the mid-write kills stop in) and ``WHOLE``, and overrides
    ``__init__`` (the reference, ``published_s`` and ``n_writes``), ``train_cmd``, ``watched``,
    ``evaluate``, ``after_kill``, ``resume_matches``, ``paused_ok`` and ``phases``."""

    WRITES: tuple[str, ...] = ("model.pt",)
    WHOLE: tuple[str, ...] = ("checkpoint_loads", "curves_whole")  # the after_kill checks a trial needs

    def __init__(self, sk: str, work: Path):
        self.sk, self.work = sk, work / "gru"
        shutil.rmtree(self.work, ignore_errors=True)
        self.work.mkdir(parents=True)
        self.data = self.work / "cam.h5"
        watch([sk, "synth", "camera", "-o", str(self.data), *DATA])
        self.ref = self.work / "ref"
        r = watch(self.train_cmd(self.ref), watch=self.watched(self.ref))
        self.duration_s, self.published_s, self.n_writes = r["at_s"], r["published_s"], EPOCHS
        if len(self.published_s) != EPOCHS:
            raise RuntimeError(f"the reference run published {len(self.published_s)} checkpoints, not {EPOCHS}")
        self.sha = weights_sha(self.ref / "model.pt")
        self.curves = curves(self.ref)
        self.png = (self.ref / "loss.png").read_bytes()
        self.eval = self.evaluate(self.ref, "ref")

    def train_cmd(self, out: Path, *extra: str) -> list[str]:
        return [self.sk, "train", "gru", "--data", str(self.data), "--out", str(out), *GRU, *extra]

    def watched(self, out: Path) -> list[Path]:
        """The files whose publications anchor the random kills."""
        return [out / "model.pt"]

    def evaluate(self, run: Path, name: str) -> tuple[dict, str]:
        js = self.work / "eval" / f"{name}.json"
        js.parent.mkdir(exist_ok=True)
        watch([self.sk, "eval", "--metric", "euclid", "--checkpoint", str(run), "--data", str(self.data),
                "--split", "gru/test", "--json-out", str(js), "--force"])
        res = json.loads(js.read_text())
        png = hashlib.sha256(Path(res["histogram_png"]).read_bytes()).hexdigest()
        return {k: v for k, v in res.items() if k not in EVAL_VOLATILE}, png

    def after_kill(self, out: Path) -> dict:
        """What the kill left: does the checkpoint load, which epoch, is loss.csv whole, which leftovers."""
        from surgkit.core.errors import SurgkitError
        from surgkit.models import checkpoint as ckpt

        row: dict = {"epochs_saved": 0, "checkpoint_loads": True, "curves_whole": True}
        if (out / "model.pt").exists():
            try:
                row["epochs_saved"] = int(ckpt.load(out / "model.pt", expect_model="gru")["train_state"]["epoch"])
            except SurgkitError:
                row["checkpoint_loads"] = False
        if (out / "loss.csv").exists():  # written before the checkpoint: at least its epochs
            c = curves(out)
            row["curves_whole"] = c is not None and len(c) >= row["epochs_saved"]
        left = leftovers(out) if out.exists() else []
        row["left_by_kill"] = left
        row["in_checkpoint_write"] = any(x.startswith(".model.pt.") and x.endswith(".tmp") for x in left)
        return row

    def resume_matches(self, out: Path, name: str) -> dict:
        """``--resume`` to the end, then compare with the reference."""
        watch(self.train_cmd(out, "--resume"))
        ev, png = self.evaluate(out, name)
        row = {"weights_equal": weights_sha(out / "model.pt") == self.sha, "curves_equal": curves(out) == self.curves,
               "loss_png_equal": (out / "loss.png").read_bytes() == self.png, "eval_equal": ev == self.eval[0],
               "eval_png_equal": png == self.eval[1], "left_after_resume": leftovers(out)}
        row["resumed_ok"] = all(row[k] for k in ("weights_equal", "curves_equal", "loss_png_equal", "eval_equal",
                                                 "eval_png_equal")) and not row["left_after_resume"]
        return row

    def trial(self, name: str, *, delay: float | None = None, after: int = 0, pause_at: int | None = None) -> dict:
        out = self.work / name
        shutil.rmtree(out, ignore_errors=True)
        if pause_at is None:
            r = watch(self.train_cmd(out), delay=delay, after=after, watch=self.watched(out))
        else:
            mark = self.work / f"{name}.paused"
            mark.unlink(missing_ok=True)
            r = watch([sys.executable, "-c", PAUSE, *self.train_cmd(out)], until=mark.exists,
                       env={"PAUSE_AT": str(pause_at), "PAUSE_MARK": str(mark), "PAUSE_NAMES": ",".join(self.WRITES),
                            "OMP_NUM_THREADS": "1"})
            mark.unlink(missing_ok=True)
        row = {"killed": r["killed"], "at_s": round(r["at_s"], 2), "after_checkpoint": None if pause_at else after,
               "delay_s": None if delay is None else round(delay, 2), **self.after_kill(out)}
        row.update(self.resume_matches(out, name))
        row["ok"] = all(row[k] for k in self.WHOLE) and row["resumed_ok"]
        if pause_at is not None:
            row["ok"] = row["ok"] and row["killed"] and row["in_checkpoint_write"] and self.paused_ok(row, pause_at)
        return row

    def paused_ok(self, row: dict, k: int) -> bool:
        """Killed inside the k-th write: the previous checkpoint is whole, the new one unpublished."""
        return row["epochs_saved"] == k - 1

    def phases(self, killed: list[dict]) -> dict:
        """How many random kills landed in each phase of the run."""
        return {"before_first_checkpoint": sum(r["epochs_saved"] == 0 for r in killed),
                "mid_training": sum(0 < r["epochs_saved"] < EPOCHS for r in killed),
                "after_last_checkpoint": sum(r["epochs_saved"] == EPOCHS for r in killed),
                "in_checkpoint_write": sum(r["in_checkpoint_write"] for r in killed)}

    def finished(self) -> dict:
        before = snapshot(self.ref)
        p = subprocess.run(self.train_cmd(self.ref, "--resume"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                           text=True)
        same = snapshot(self.ref) == before
        return {"exit": p.returncode, "unchanged": same, "ok": p.returncode == 0 and same}

    def no_checkpoint(self) -> dict:
        out = self.work / "empty"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir()
        row = self.resume_matches(out, "empty")
        return {**row, "ok": row["resumed_ok"]}


def run(sk: str, work: Path, trials: int, rng, log=lambda m: print(m, file=sys.stderr), bench=Bench,
        name: str = "train_gru") -> dict:
    """The reference, ``trials`` random kills, one kill inside each of the ``n_writes`` writes, and
    the finished-run and no-checkpoint resumes; ``ok`` counts the cases that passed of ``trials`` in all."""
    b = bench(sk, work)
    n = len(b.published_s)
    gaps = np.diff([0.0, *b.published_s])  # start -> publication 1, publication k -> k + 1
    rows = []
    for i in range(trials):
        after = int(rng.integers(0, n))
        rows.append(b.trial(f"t{i}", after=after, delay=float(rng.uniform(0, 0.9 * gaps[after]))))
        log(f"{name} {i + 1}/{trials}: {rows[-1]}")
    writes = []
    for k in range(1, b.n_writes + 1):
        writes.append(b.trial(f"w{k}", pause_at=k))
        log(f"{name} mid-write {k}/{b.n_writes}: {writes[-1]}")
    fin, empty = b.finished(), b.no_checkpoint()
    log(f"{name} finished run: {fin}; no checkpoint: {empty}")
    killed = [r for r in rows if r["killed"]]
    return {"uninterrupted_s": round(b.duration_s, 1), "checkpoints_s": [round(t, 1) for t in b.published_s],
            "weights_sha256": b.sha,
            "random": {"trials": len(rows), "killed": len(killed), **b.phases(killed),
                       "ok": sum(r["ok"] for r in rows), "rows": rows},
            "mid_checkpoint_write": {"trials": len(writes), "ok": sum(r["ok"] for r in writes), "rows": writes},
            "finished_run": fin, "no_checkpoint": empty,
            "trials": len(rows) + len(writes) + 2,
            "ok": sum(r["ok"] for r in rows) + sum(r["ok"] for r in writes) + fin["ok"] + empty["ok"]}
