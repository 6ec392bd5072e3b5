"""``kill -9`` during ``train gesture`` (GRACE's per-arm LSTMs), then ``--resume``: kill_trials' gesture part.

The same trials as :mod:`surgkit.bench.kill_gru`, on a tiny run: a ``synth suturing`` file of
3 users, one LOUO fold (``louo:2``), both arms (two models, ``right`` then ``left``), 3 epochs,
``--threads 1``. Trained once uninterrupted and scored with ``eval --metric f1``. Then:

* **random kills** anchored on the run's own progress: the publications of each model's
  ``last.pt`` (one per epoch) and ``model.pt``, and of the manifest, 9 in all. An anchor is drawn
  among the start and the first 8, and SIGKILL follows it after a delay uniform over 90 % of the
  reference's time from that anchor to the next publication;
* **kills in the middle of every write** of the run (each ``last.pt``, ``loss.csv``, ``loss.png``
  and ``model.pt`` of each model, then ``gesture_run.json``: 13): the child's ``os.fsync`` stops
  right after the temporary file is complete and synced, before it is published;
* a **finished run** resumed (exit 0, no byte or mtime of its folder changes) and an **empty run
  folder** resumed (it trains from the start).

After each kill every ``.pt`` present loads with surgkit's checkpoint loader, a ``loss.csv``
present is whole and the manifest present parses. ``--resume`` then must exit 0 and give, for
every model, the reference's sha256 of the kept state dict, ``loss.csv`` apart from its timing
column and ``loss.png``'s bytes; the manifest apart from its timings; the ``eval`` JSON apart
from paths and timings (and its confusion PNG's bytes); and no temporary or lock file.
"""
from __future__ import annotations

import hashlib
import json
import shutil
from collections import Counter
from pathlib import Path

from surgkit.bench import kill_gru as K

MODELS = ("right", "left")  # in training order
FOLD = "louo_2"
EPOCHS = 3
GESTURE = ["--fold", "louo:2", "--arm", "both", "--seed", "3", "--batch-size", "256", "--es-patience", "50",
           "--stride", "2", "--threads", "1", "--epochs", str(EPOCHS)]
SYNTH = ["--users", "3", "--trials", "1", "--seed", "1", "--stitches", "3"]
MANIFEST = "gesture_run.json"
MODEL_NAME = "gesture_lstm"
MODEL_WRITES = ["last.pt"] * EPOCHS + ["loss.csv", "loss.png", "model.pt"]  # one model's writes, in order
EVAL_VOLATILE = ("checkpoint", "data", "timing", "confusion_png")  # paths and the online step times
MANIFEST_TIMINGS = ("train_seconds", "train_windows_per_s")


class Bench(K.Bench):
    WHOLE = (*K.Bench.WHOLE, "manifest_whole")
    WRITES = (*dict.fromkeys(MODEL_WRITES), MANIFEST)
    # the run's writes in order, as the paths (in the run folder) of their temporary files' prefixes
    ORDER = [f"{FOLD}/{m}/.{w}." for m in MODELS for w in MODEL_WRITES] + [f".{MANIFEST}."]

    def __init__(self, sk: str, work: Path):
        self.sk, self.work = sk, work / "gesture"
        shutil.rmtree(self.work, ignore_errors=True)
        self.work.mkdir(parents=True)
        self.data = self.work / "syn.h5"
        K.watch([sk, "synth", "suturing", "-o", str(self.data), *SYNTH])
        self.ref = self.work / "ref"
        r = K.watch(self.train_cmd(self.ref), watch=self.watched(self.ref))
        self.duration_s, self.published_s, self.n_writes = r["at_s"], r["published_s"], len(self.ORDER)
        want = len(MODELS) * (EPOCHS + 1) + 1  # each epoch's last.pt and the model.pt of each model, the manifest
        if len(self.published_s) != want:
            raise RuntimeError(f"the reference run published {len(self.published_s)} files, not {want}")
        self.outputs = self.result(self.ref)
        self.sha = self.outputs["weights"]
        self.eval = self.evaluate(self.ref, "ref")

    def train_cmd(self, out: Path, *extra: str) -> list[str]:
        return [self.sk, "train", "gesture", "--data", str(self.data), "--out", str(out), *GESTURE, *extra]

    def watched(self, out: Path) -> list[Path]:
        return [out / FOLD / m / n for m in MODELS for n in ("last.pt", "model.pt")] + [out / MANIFEST]

    def result(self, run: Path) -> dict:
        """What a resumed run must reproduce: per model the weights sha256, the curves without
        timings and the loss PNG's sha256; the manifest without timings."""
        out: dict = {"weights": {}, "curves": {}, "loss_png": {}}
        for m in MODELS:
            d = run / FOLD / m
            out["weights"][m] = K.weights_sha(d / "model.pt", MODEL_NAME)
            out["curves"][m] = K.curves(d)
            out["loss_png"][m] = hashlib.sha256((d / "loss.png").read_bytes()).hexdigest()
        man = json.loads((run / MANIFEST).read_text())
        for fold in man["folds"].values():
            for s in fold["summary"].values():
                for k in MANIFEST_TIMINGS:
                    s.pop(k, None)
        out["manifest"] = man
        return out

    def evaluate(self, run: Path, name: str) -> tuple[dict, str]:
        js = self.work / "eval" / f"{name}.json"
        js.parent.mkdir(exist_ok=True)
        K.watch([self.sk, "eval", "--metric", "f1", "--checkpoint", str(run), "--data", str(self.data),
                  "--json-out", str(js), "--force"])
        res = json.loads(js.read_text())
        png = hashlib.sha256(Path(res["confusion_png"]).read_bytes()).hexdigest()
        return {k: v for k, v in res.items() if k not in EVAL_VOLATILE}, png

    def after_kill(self, out: Path) -> dict:
        """What the kill left: do the checkpoints load, which epochs are saved, are the curves and
        the manifest whole, which phase the run was in, which leftovers."""
        from surgkit.core.errors import SurgkitError
        from surgkit.models import checkpoint as ckpt

        row: dict = {"epochs_saved": {}, "checkpoint_loads": True, "curves_whole": True, "manifest_whole": True}
        for p in sorted(out.rglob("*.pt")) if out.exists() else []:
            try:
                c = ckpt.load(p, expect_model=MODEL_NAME)
                if p.name == "last.pt":
                    row["epochs_saved"][p.parent.name] = int(c["train_state"]["epoch"])
            except SurgkitError:
                row["checkpoint_loads"] = False
        for m in MODELS:
            if (out / FOLD / m / "loss.csv").exists():  # written once, after the model's last epoch
                c = K.curves(out / FOLD / m)
                row["curves_whole"] &= c is not None and len(c) == row["epochs_saved"].get(m)
        if (out / MANIFEST).exists():
            try:
                row["manifest_whole"] = isinstance(json.loads((out / MANIFEST).read_text()).get("folds"), dict)
            except ValueError:
                row["manifest_whole"] = False
        left = K.leftovers(out) if out.exists() else []
        row["left_by_kill"] = left
        row["in_checkpoint_write"] = any(x.endswith(".tmp") for x in left)
        todo = [m for m in MODELS if not (out / FOLD / m / "model.pt").exists()]
        row["stage"] = ("before the first checkpoint" if not row["epochs_saved"] else
                        f"training {todo[0]}" if todo else
                        "models done, no manifest" if not (out / MANIFEST).exists() else "manifest written")
        return row

    def resume_matches(self, out: Path, name: str) -> dict:
        K.watch(self.train_cmd(out, "--resume"))
        ev, png = self.evaluate(out, name)
        got = self.result(out)
        row = {"weights_equal": got["weights"] == self.sha, "curves_equal": got["curves"] == self.outputs["curves"],
               "loss_png_equal": got["loss_png"] == self.outputs["loss_png"],
               "manifest_equal": got["manifest"] == self.outputs["manifest"], "eval_equal": ev == self.eval[0],
               "eval_png_equal": png == self.eval[1], "left_after_resume": K.leftovers(out)}
        row["resumed_ok"] = all(row[k] for k in ("weights_equal", "curves_equal", "loss_png_equal", "manifest_equal",
                                                 "eval_equal", "eval_png_equal")) and not row["left_after_resume"]
        return row

    def paused_ok(self, row: dict, k: int) -> bool:
        """Killed inside the k-th write of the run: its temporary file is the one left."""
        return any(x.startswith(self.ORDER[k - 1]) and x.endswith(".tmp") for x in row["left_by_kill"])

    def phases(self, killed: list[dict]) -> dict:
        return {**{k.replace(" ", "_").replace(",", ""): v for k, v in Counter(r["stage"] for r in killed).items()},
                "in_checkpoint_write": sum(r["in_checkpoint_write"] for r in killed)}
