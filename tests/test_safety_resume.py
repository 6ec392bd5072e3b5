"""--resume continues the same run or refuses: full-content data digest, settings, no checkpoint yet,
a finished run, --force and a stale last.pt, the merged manifest, and SIGKILL mid-epoch and
mid-checkpoint-write giving the same final weights as an uninterrupted run."""
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import REPO, run_cli

from surgkit.systems.gestures import synth as suturing

ARGS = ["--fold", "louo:2", "--arm", "left", "--seed", "3", "--batch-size", "256", "--es-patience", "50",
        "--stride", "2", "--threads", "1"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    p = tmp_path_factory.mktemp("syn") / "syn.h5"
    suturing.write(p, users=3, trials=1, seed=1, stitches=3)
    return p


def train(data, out, epochs, *extra):
    return run_cli("train", "gesture", "--data", data, "--out", out, "--epochs", str(epochs), *ARGS, *extra)


def weights_sha(run: Path) -> str:
    import torch

    sd = torch.load(run / "louo_2" / "left" / "model.pt", weights_only=True)["state_dict"]
    h = hashlib.sha256()
    for k in sorted(sd):
        h.update(k.encode())
        h.update(sd[k].cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def snapshot(run: Path) -> dict:
    return {str(p.relative_to(run)): (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(run.rglob("*"))
            if p.is_file()}


@pytest.fixture(scope="module")
def full(data, tmp_path_factory):
    """The uninterrupted 3-epoch run every resumed one must equal."""
    out = tmp_path_factory.mktemp("full") / "run"
    code, o, err = train(data, out, 3)
    assert code == 0, err
    return out


def test_resume_refuses_a_same_size_edit_late_in_the_data(tmp_path):
    from surgkit.data.format import FileWriter

    d = tmp_path / "d.h5"  # uncompressed, so one value can be changed in place, bytes for bytes
    eps = suturing.episodes(3, 1, 1, 3)
    with FileWriter(d, "synth-suturing", compression_level=0) as w:
        for e in eps:
            w.add_episode(e)
        for name, ids in suturing.louo_splits(eps).items():
            w.set_split(name, ids)
    out = tmp_path / "r"
    assert train(d, out, 1)[0] == 0
    st = d.stat()
    with h5py.File(d, "r") as h5:  # the file offset of the last episode's last tip value
        ds = h5["episodes"][sorted(h5["episodes"])[-1]]["streams"]["psm2_tip_m"]
        at = ds.id.get_offset() + ds.id.get_storage_size() - 8
    assert at > st.st_size // 2  # late in the file, past anything a prefix digest would read here
    with open(d, "r+b") as f:
        f.seek(at)
        v = np.frombuffer(f.read(8), "<f8")[0]
        f.seek(at)
        f.write(np.array([v + 1e-3], "<f8").tobytes())
    os.utime(d, ns=(st.st_atime_ns, st.st_mtime_ns))  # even with the mtime put back
    assert d.stat().st_size == st.st_size and d.stat().st_mtime_ns == st.st_mtime_ns
    before = snapshot(out)
    code, o, err = train(d, out, 3, "--resume")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "not the one this run was trained on" in err, err
    assert snapshot(out) == before


def test_resume_refuses_other_settings(data, tmp_path):
    out = tmp_path / "r"
    assert train(data, out, 1)[0] == 0
    before = snapshot(out)
    code, o, err = run_cli("train", "gesture", "--data", data, "--out", out, "--epochs", "3", "--resume",
                           *[a if a != "256" else "128" for a in ARGS])
    assert code == 2 and len(err.strip().splitlines()) == 1 and "batch_size" in err, err
    code, o, err = run_cli("train", "gesture", "--data", data, "--out", out, "--epochs", "3", "--resume",
                           "--window", "7", *ARGS)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "window" in err, err
    assert snapshot(out) == before


def test_finished_run_resumes_to_exit_0_and_changes_nothing(data, full):
    before = snapshot(full)
    code, o, err = train(data, full, 3, "--resume")
    assert code == 0, err
    assert snapshot(full) == before


def test_no_checkpoint_yet_resume_starts_from_the_beginning(data, full, tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    code, o, err = train(data, out, 3, "--resume")
    assert code == 0, err
    assert weights_sha(out) == weights_sha(full)


def test_force_does_not_leave_a_stale_last_pt(data, full, tmp_path, monkeypatch):
    import shutil

    from surgkit.train import engine

    out = tmp_path / "r"
    shutil.copytree(full, out)
    last = out / "louo_2" / "left" / "last.pt"
    assert last.exists()

    class Killed(Exception):
        pass

    def dies(*a, **k):
        raise Killed  # the --force run dies before its first checkpoint

    monkeypatch.setattr(engine, "EpochProgress", dies)
    with pytest.raises(Killed):
        from surgkit.systems.gestures.train import TrainConfig
        from surgkit.systems.gestures.train import train as gtrain

        gtrain(data, out, fold="louo:2", arm="left", seed=9, force=True,
               tc=TrainConfig(epochs=3, batch_size=256, es_patience=50))
    assert not last.exists()  # a later --resume cannot continue the old run's state


def test_manifest_keeps_the_folds_of_earlier_calls(data, tmp_path):
    out = tmp_path / "r"
    assert run_cli("train", "gesture", "--data", data, "--out", out, "--epochs", "1", "--fold", "louo:1",
                   *ARGS[2:])[0] == 0
    code, o, err = train(data, out, 1, "--resume")  # another fold into the same run
    assert code == 0, err
    man = json.loads((out / "gesture_run.json").read_text())
    assert sorted(man["folds"]) == ["louo_1", "louo_2"]
    assert (out / man["folds"]["louo_1"]["models"]["left"]).exists()


# ------------------------------------------------------------------ SIGKILL

# the CLI with every fsync slowed down: a checkpoint write then spends 0.4 s with its temporary file
# complete but not yet published, a window the test can kill the process in
SLOW_FSYNC = """
import os, sys, time
real = os.fsync
def slow(fd):
    time.sleep(float(os.environ["SLOW_FSYNC_S"]))
    real(fd)
os.fsync = slow
from surgkit.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _kill_when(args, ready, slow_s=0.0, timeout=300):
    """Start the CLI with ``args``; SIGKILL it as soon as ``ready()``; return whether it was killed."""
    env = dict(os.environ, SLOW_FSYNC_S=str(slow_s), OMP_NUM_THREADS="1")
    p = subprocess.Popen([sys.executable, "-c", SLOW_FSYNC, *map(str, args)], env=env, cwd=REPO,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.monotonic()
    try:
        while p.poll() is None and time.monotonic() - t0 < timeout:
            if ready():
                p.send_signal(signal.SIGKILL)
                p.wait()
                return True
            time.sleep(0.002)
        return False
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def _epochs_in(last: Path) -> int:
    import torch

    try:
        return int(torch.load(last, weights_only=True)["train_state"]["epoch"])
    except Exception:
        return 0


def test_sigkill_mid_epoch_and_mid_checkpoint_write_then_resume_is_bit_exact(data, full, tmp_path):
    args = ["train", "gesture", "--data", data, "--epochs", "3", *ARGS]
    d = tmp_path / "mid_epoch" / "louo_2" / "left"
    # 1) killed in epoch 2: the first checkpoint is out, the second not yet
    assert _kill_when([*args, "--out", tmp_path / "mid_epoch"], lambda: (d / "last.pt").exists())
    assert _epochs_in(d / "last.pt") == 1 and not (d / "model.pt").exists()
    # 2) killed while writing the checkpoint of epoch 2: its temporary file is complete, not published
    w = tmp_path / "mid_write" / "louo_2" / "left"

    def writing_second():
        return _epochs_in(w / "last.pt") == 1 and any(p.name.startswith(".last.pt.") and p.name.endswith(".tmp")
                                                       for p in w.iterdir())

    assert _kill_when([*args, "--out", tmp_path / "mid_write"], lambda: w.exists() and writing_second(), slow_s=0.4)
    assert _epochs_in(w / "last.pt") == 1  # the previous good checkpoint is intact
    assert [p.name for p in w.iterdir() if p.name.endswith(".tmp")]  # the dead writer's leftover
    for run in ("mid_epoch", "mid_write"):
        code, o, err = train(data, tmp_path / run, 3, "--resume")
        assert code == 0, err
        assert weights_sha(tmp_path / run) == weights_sha(full), run
        left = [p.name for p in (tmp_path / run).rglob("*") if p.name.endswith((".tmp", ".lock"))]
        assert left == [], left  # the leftover was swept by the next write of last.pt


# ------------------------------------------------------------------ train dense / gru

def test_camera_resume_checks_the_data_starts_over_without_a_checkpoint_and_keeps_a_finished_run(tmp_path):
    import torch
    from test_camera_models import stand_in_episodes

    from surgkit.core.errors import SurgkitError
    from surgkit.data.format import write_file
    from surgkit.systems.camera.train import TrainConfig
    from surgkit.systems.camera.train import train as ctrain

    ids = [f"ep{e:02d}" for e in range(8)]
    files = []
    for seed in (0, 1):
        p = tmp_path / f"cam{seed}.h5"
        write_file(p, stand_in_episodes(seed=seed), "test stand-in",
                   splits={"train": ids[:5], "valid": ids[5:7], "test": ids[7:]})
        files.append(p)
    cfg = dict(lr=1e-3, batch_size=64, valid_windows=200)
    ctrain("dense", files[0], tmp_path / "full", seed=3, cfg=TrainConfig(epochs=2, **cfg))
    empty = tmp_path / "empty"
    empty.mkdir()  # killed before its first checkpoint: --resume starts from the beginning
    ctrain("dense", files[0], empty, seed=3, cfg=TrainConfig(epochs=2, **cfg), resume=True)
    a = torch.load(tmp_path / "full" / "model.pt", weights_only=True)["train_state"]["model"]
    b = torch.load(empty / "model.pt", weights_only=True)["train_state"]["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    before = snapshot(tmp_path / "full")
    ctrain("dense", files[0], tmp_path / "full", seed=3, cfg=TrainConfig(epochs=2, **cfg), resume=True)
    assert snapshot(tmp_path / "full") == before  # finished: nothing rewritten
    with pytest.raises(SurgkitError, match="not the one this run was trained on"):
        ctrain("dense", files[1], tmp_path / "full", seed=3, cfg=TrainConfig(epochs=3, **cfg), resume=True)
    assert snapshot(tmp_path / "full") == before
