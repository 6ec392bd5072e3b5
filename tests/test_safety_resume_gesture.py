"""``train gesture`` dying in the writes that end a model or a fold, then ``--resume`` (docs/SAFETY.md).

A model's final writes are its curves (``loss.csv``, ``loss.png``), then ``model.pt``, whose
summary marks the model finished; the fold's manifest follows. A process that dies anywhere in
that sequence must resume to the uninterrupted run's weights, curves and manifest: a finished
model is never trained or written again, so anything it lacks after ``model.pt`` would stay
missing. ``python -m surgkit.bench.kill_trials --train-trials N`` does the same under SIGKILL.
"""
import hashlib
import json

import pytest
import torch
from conftest import run_cli

from surgkit.systems.gestures import synth as suturing

ARGS = ["--fold", "louo:2", "--arm", "left", "--seed", "3", "--batch-size", "256", "--es-patience", "50",
        "--stride", "2", "--threads", "1", "--epochs", "2"]
TIMINGS = ("train_seconds", "train_windows_per_s")  # the manifest's summary fields that measure the machine


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    p = tmp_path_factory.mktemp("syn") / "syn.h5"
    suturing.write(p, users=3, trials=1, seed=1, stitches=3)
    return p


def train(data, out, *extra):
    code, _, err = run_cli("train", "gesture", "--data", data, "--out", out, *ARGS, *extra)
    assert code == 0, err


def result(run):
    """What a resumed run must reproduce: weights sha256, curves without timings, loss PNG, manifest."""
    d = run / "louo_2" / "left"
    sd = torch.load(d / "model.pt", weights_only=True)["state_dict"]
    h = hashlib.sha256()
    for k in sorted(sd):
        h.update(k.encode())
        h.update(sd[k].cpu().contiguous().numpy().tobytes())
    head, *rows = [r.split(",") for r in (d / "loss.csv").read_text().splitlines()]
    curves = [[v for c, v in zip(head, r) if c != "seconds"] for r in rows]
    man = json.loads((run / "gesture_run.json").read_text())
    for f in man["folds"].values():
        for s in f["summary"].values():
            for k in TIMINGS:
                s.pop(k)
    return h.hexdigest(), curves, (d / "loss.png").read_bytes(), man


@pytest.fixture(scope="module")
def full(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "run"
    train(data, out)
    return out


class Killed(BaseException):
    pass


@pytest.mark.parametrize("where", ["write_csv", "plot_curves", "model.pt", "merge_folds"])
def test_killed_in_the_final_writes_resume_completes_them(data, full, tmp_path, monkeypatch, where):
    """Dies before the curves, after the CSV, after the final model.pt, or before the manifest."""
    from surgkit.models import checkpoint as ckpt
    from surgkit.systems.gestures import train as gtrain
    from surgkit.train import engine

    if where == "model.pt":
        real = ckpt.save

        def dies(path, **k):
            real(path, **k)
            if path.name == "model.pt":
                raise Killed
        monkeypatch.setattr(ckpt, "save", dies)
    else:
        mod = gtrain if where == "merge_folds" else engine

        def dies(*a, **k):
            raise Killed
        monkeypatch.setattr(mod, where, dies)
    out = tmp_path / "r"
    with pytest.raises(Killed):
        train(data, out)
    monkeypatch.undo()
    assert (out / "louo_2" / "left" / "last.pt").exists()
    train(data, out, "--resume")
    assert result(out) == result(full)
    assert not [p for p in out.rglob("*") if p.name.endswith((".tmp", ".lock"))]
