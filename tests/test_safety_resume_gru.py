"""``train gru --resume`` is bit-exact and leaves a finished run alone (docs/SAFETY.md).

Kill-free: 2 epochs then ``--resume`` to 3 equals 3 at once (sha256 of the kept state dict and the
live weights, the curves apart from timings, the loss PNG's bytes); a finished run resumes to exit 0
without changing a byte; a run that dies after its last epoch's curves but before its checkpoint
resumes to complete curves. ``python -m surgkit.bench.kill_trials --gru-trials N`` does the same
under SIGKILL.
"""
import hashlib

import pytest
import torch
from conftest import run_cli

ARGS = ["--windows-per-epoch", "300", "--valid-windows", "200", "--batch-size", "4", "--segment-len", "200",
        "--seed", "3", "--lr", "1e-3", "--threads", "1"]  # --rollout-p 0.5 (default): gap rollouts from epoch 2


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from surgkit.systems.camera.synth import generate

    p = tmp_path_factory.mktemp("cam") / "cam.h5"
    generate(p, minutes=1.5, seed=5, episode_seconds=10.0)
    return p


def train(data, out, epochs, *extra):
    code, _, err = run_cli("train", "gru", "--data", data, "--out", out, "--epochs", str(epochs), *ARGS, *extra)
    assert code == 0, err


def sha(sd: dict) -> str:
    h = hashlib.sha256()
    for k in sorted(sd):
        h.update(k.encode())
        h.update(sd[k].cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def state(run):
    p = torch.load(run / "model.pt", weights_only=True)
    return sha(p["state_dict"]), sha(p["train_state"]["model"]), p["train_state"]["epoch"]


def curves(run):
    """loss.csv without its timing columns (windows_per_s, seconds)."""
    head, *rows = [r.split(",") for r in (run / "loss.csv").read_text().splitlines()]
    keep = [i for i, c in enumerate(head) if c not in ("windows_per_s", "seconds")]
    return [[r[i] for i in keep] for r in rows]


def snapshot(run):
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(run.iterdir())}


@pytest.fixture(scope="module")
def full(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "run"
    train(data, out, 3)
    return out


def test_two_epochs_then_resume_to_three_equals_three_at_once(data, full, tmp_path):
    out = tmp_path / "part"
    train(data, out, 2)
    assert state(out)[2] == 2
    train(data, out, 3, "--resume")
    assert state(out) == state(full)
    assert len(curves(full)) == 3 and curves(out) == curves(full)
    assert (out / "loss.png").read_bytes() == (full / "loss.png").read_bytes()
    assert not [p.name for p in out.iterdir() if p.name.endswith((".tmp", ".lock"))]


def test_a_finished_run_resumes_to_exit_0_and_changes_nothing(data, full):
    before = snapshot(full)
    train(data, full, 3, "--resume")
    assert snapshot(full) == before


def test_killed_after_the_last_curves_resume_completes_them(data, full, tmp_path, monkeypatch):
    """The checkpoint is an epoch's last write: dying after the curves of epoch 3 leaves the
    checkpoint of epoch 2, so --resume reruns epoch 3 (a finished run's curves are never rewritten)."""
    from surgkit.systems.camera import train as ctrain

    real, calls = ctrain.write_curves, []

    class Killed(BaseException):
        pass

    def dies_on_the_third(*a, **k):
        calls.append(1)
        real(*a, **k)
        if len(calls) == 3:
            raise Killed

    monkeypatch.setattr(ctrain, "write_curves", dies_on_the_third)
    out = tmp_path / "r"
    with pytest.raises(Killed):
        train(data, out, 3)
    monkeypatch.setattr(ctrain, "write_curves", real)
    assert state(out)[2] == 2 and len(curves(out)) == 3
    train(data, out, 3, "--resume")
    assert state(out) == state(full) and curves(out) == curves(full)
