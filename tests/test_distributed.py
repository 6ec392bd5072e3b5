"""torchrun data parallelism: 2 processes equal 1 process with the same global batch.

Each test starts real ``torchrun --nproc-per-node 2 -m surgkit train gru`` processes (gloo on the
CPU) on a tiny synthetic file and compares the weights with a one-process run.
"""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from surgkit.train import distributed

TORCHRUN = shutil.which("torchrun", path=str(Path(sys.executable).parent)) or shutil.which("torchrun")
GRU = ["--epochs", "{epochs}", "--batch-size", "8", "--windows-per-epoch", "2000", "--valid-windows", "200",
       "--lr", "1e-3", "--threads", "1", "--seed", "1", "--patience", "50"]

pytestmark = pytest.mark.skipif(TORCHRUN is None, reason="torchrun is not installed")


@pytest.fixture(scope="module")
def cam(tmp_path_factory):
    from surgkit.systems.camera.synth import generate

    p = tmp_path_factory.mktemp("ddp") / "cam.h5"
    generate(p, minutes=1.0, seed=5, episode_seconds=10.0)
    return p


def _train(data: Path, out: Path, nproc: int, epochs: int, *extra: str) -> subprocess.CompletedProcess:
    args = ["train", "gru", "--data", str(data), "--out", str(out), *[a.format(epochs=epochs) for a in GRU], *extra]
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR",
                                                            "MASTER_PORT")}
    if nproc == 1:
        cmd = [sys.executable, "-m", "surgkit", *args]
    else:
        cmd = [TORCHRUN, "--nproc-per-node", str(nproc), "--standalone", "-m", "surgkit", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return r


def _state(run: Path) -> dict:
    return torch.load(run / "model.pt", weights_only=True)["train_state"]


def _close(a: dict, b: dict) -> float:
    """Largest absolute weight difference (the weights are of order 1)."""
    assert a.keys() == b.keys()
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in a)


def test_two_processes_match_one_and_resume_across_a_change_of_n(cam, tmp_path):
    ref, two = tmp_path / "one", tmp_path / "two"
    _train(cam, ref, 1, 1)
    a1 = _state(ref)
    r = _train(cam, two, 2, 1)
    b1 = _state(two)
    # the same global batch of segments, split over the two ranks: the same steps up to float summation order
    assert _close(a1["model"], b1["model"]) < 1e-4
    assert not all(torch.equal(a1["model"][k], b1["model"][k]) for k in a1["model"])  # really two processes
    assert b1["history"][0]["valid_loss"] == pytest.approx(a1["history"][0]["valid_loss"], rel=1e-4)
    assert b1["history"][0]["train_loss"] == pytest.approx(a1["history"][0]["train_loss"], rel=1e-3)
    # rank 0 alone reports and writes: one summary on stdout, the same run files as one process
    assert r.stdout.count('"run"') == 1 and json.loads(r.stdout)["epochs"] == 1
    assert sorted(p.name for p in two.iterdir()) == sorted(p.name for p in ref.iterdir())
    # the 2-process checkpoint resumes on 1 process and lands where the 1-process run does
    _train(cam, ref, 1, 2, "--resume")
    _train(cam, two, 1, 2, "--resume")
    a2, b2 = _state(ref), _state(two)
    assert a2["epoch"] == b2["epoch"] == 2 and _close(a2["model"], b2["model"]) < 1e-3


def test_one_process_is_a_no_op():
    w = distributed.world()
    assert (w.rank, w.size, w.main, w.active) == (0, 1, True, False)
    assert distributed.shard(5).tolist() == [0, 1, 2, 3, 4]
    assert distributed.all_sum(1.5, 2) == (1.5, 2.0)
    model = torch.nn.Linear(2, 1)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    sync = distributed.GradientSync(model, opt)
    model(torch.ones(1, 2)).sum().backward()
    g = model.weight.grad.clone()
    sync.weight = 7.0
    opt.step()  # no hook in one process: the plain step
    assert torch.allclose(model.weight.grad, g)


def test_a_bad_rank_is_refused(monkeypatch):
    from surgkit.core.errors import SurgkitError

    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "five")
    with pytest.raises(SurgkitError, match="RANK"):
        distributed.init("cpu")


def test_mstcn_two_processes_match_one(tmp_path):
    """Whole-trial MS-TCN: each rank fits its trials of the global batch; dropout is seeded per trial."""
    from surgkit.systems.gestures.synth import write

    data = tmp_path / "s.h5"
    write(data, users=3, trials=1, seed=1, stitches=3)
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR",
                                                            "MASTER_PORT")}
    args = ["train", "gesture", "--model", "mstcn", "--set", "model.channels=8", "--set", "model.layers=4",
            "--set", "model.stages=2", "--set", "train.downsample=3", "--set", "train.batch=2", "--epochs", "2",
            "--fold", "louo:1", "--data", str(data), "--seed", "0"]
    for nproc, out in ((1, tmp_path / "one"), (2, tmp_path / "two")):
        pre = [sys.executable, "-m", "surgkit"] if nproc == 1 else [TORCHRUN, "--nproc-per-node", "2", "--standalone",
                                                                    "-m", "surgkit"]
        r = subprocess.run([*pre, *args, "--out", str(out)], capture_output=True, text=True, env=env, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
    for key in ("right", "left"):
        a = torch.load(tmp_path / "one" / "louo_1" / key / "model.pt", weights_only=True)["state_dict"]
        b = torch.load(tmp_path / "two" / "louo_1" / key / "model.pt", weights_only=True)["state_dict"]
        assert _close(a, b) < 1e-5
