"""Writers: the lock, the race-free publish, fsync before the name appears, stale temporary files,
edits that cannot lose each other's change, checkpoints that keep the last good one."""
import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from surgkit.core import fileio
from surgkit.core.errors import SurgkitError


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith((".tmp", ".lock")))


def test_publish_refuses_an_output_written_meanwhile(tmp_path):
    out = tmp_path / "o.json"
    with pytest.raises(SurgkitError, match="meanwhile"):
        with fileio.atomic_path(out) as tmp:
            tmp.write_text("mine")
            out.write_text("theirs")  # another writer got there between our check and our publish
    assert out.read_text() == "theirs"  # never replaced without --force
    assert _leftovers(tmp_path) == []
    with fileio.atomic_path(out, force=True) as tmp:  # --force replaces
        tmp.write_text("mine")
    assert out.read_text() == "mine" and _leftovers(tmp_path) == []
    with pytest.raises(SurgkitError, match="--force"):
        fileio.write_text_atomic(out, "again", force=False)


def test_file_and_folder_are_synced_before_and_after_the_name_appears(tmp_path, monkeypatch):
    events = []
    real_fsync, real_link = os.fsync, os.link

    def fsync(fd):
        events.append(("fsync-dir" if os.path.isdir(f"/proc/self/fd/{fd}") else "fsync-file",
                       os.path.exists(tmp_path / "o.txt")))
        real_fsync(fd)

    def link(a, b):
        events.append(("link", os.path.exists(b)))
        real_link(a, b)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "link", link)
    fileio.write_text_atomic(tmp_path / "o.txt", "x", force=False)
    # the data is durable before the output has its name, the name durable right after
    assert events == [("fsync-file", False), ("link", False), ("fsync-dir", True)]


def test_dead_writers_temporary_files_are_swept_and_reported(tmp_path):
    from surgkit.data.validate import validate_file
    from surgkit.systems.gestures import synth

    out = tmp_path / "s.h5"
    synth.write(out, users=1, trials=1, seed=1, stitches=1)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # its pid no longer runs
    stale = tmp_path / f".s.h5.{dead.pid}.0a1b2c3d.tmp"
    live = tmp_path / f".s.h5.{os.getpid()}.0a1b2c3d.tmp"  # a writer that is still running (us)
    legacy = tmp_path / ".s.h5.k3j9x_qa.tmp"  # an older surgkit's name: owner unknown
    for p in (stale, live, legacy):
        p.write_bytes(b"\0" * 1000)
    rep = validate_file(out)
    warned = {w.field for w in rep.warnings}
    assert stale.name in warned and legacy.name in warned and live.name not in warned
    # the next writer of that output removes only the dead process's file
    fileio.write_text_atomic(tmp_path / "other.txt", "x")
    assert stale.exists()
    with fileio.atomic_path(out, force=True) as tmp:
        tmp.write_bytes(out.read_bytes())
    assert not stale.exists() and live.exists() and legacy.exists()


def _append_line(path: str, line: str, start) -> None:
    start.wait()
    with fileio.atomic_path(path, copy_existing=True) as tmp:
        text = Path(tmp).read_text()
        time.sleep(0.2)  # widen the read-modify-publish window
        Path(tmp).write_text(text + line + "\n")


def test_two_edits_of_one_file_keep_both_changes(tmp_path):
    """Two processes editing a copy of one file (like ``data split`` and ``ingest video --into``)."""
    path = tmp_path / "f.txt"
    path.write_text("base\n")
    ctx = mp.get_context("fork")
    start = ctx.Barrier(2)
    procs = [ctx.Process(target=_append_line, args=(str(path), name, start)) for name in ("a", "b")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    assert [p.exitcode for p in procs] == [0, 0]
    assert sorted(path.read_text().split()) == ["a", "b", "base"]
    assert _leftovers(tmp_path) == []


def test_lock_is_reentrant_in_one_thread_and_removed_after(tmp_path):
    out = tmp_path / "m.json"
    with fileio.locked(out):
        assert fileio.lock_path(out).exists()
        fileio.write_text_atomic(out, "{}")  # publishes under the lock it already holds
    assert out.read_text() == "{}" and _leftovers(tmp_path) == []


def test_checkpoint_keeps_the_previous_one_when_a_write_fails(tmp_path, monkeypatch):
    import torch

    from surgkit.models import checkpoint as ckpt

    path = tmp_path / "model.pt"
    ckpt.save(path, model_name="dense", config={}, state_dict={"w": torch.ones(3)})
    good = path.read_bytes()

    def dies(obj, f, *a, **k):
        Path(f).write_bytes(good[: len(good) // 2])  # half a file, then the process "dies"
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", dies)
    with pytest.raises(KeyboardInterrupt):
        ckpt.save(path, model_name="dense", config={}, state_dict={"w": torch.zeros(3)})
    assert path.read_bytes() == good and _leftovers(tmp_path) == []
    assert torch.equal(ckpt.load(path)["state_dict"]["w"], torch.ones(3))


def test_two_ingests_started_together_one_wins(tmp_path):
    """The quick version of ``make bench-write-race`` (100 rounds): 3 rounds of two processes."""
    from surgkit.bench import write_race as W

    surgkit = str(Path(sys.executable).with_name("surgkit"))
    inputs = [tmp_path / "user1_1.csv", tmp_path / "user2_1.csv"]
    refs = []
    for i, p in enumerate(inputs):
        W.write_csv(p, 300, seed=i)
        ref = tmp_path / f"ref{i}.h5"
        subprocess.run([surgkit, "ingest", "grace", str(p), "-o", str(ref)], check=True, capture_output=True)
        refs.append(W.streams_of(ref))
    (tmp_path / "race").mkdir()
    for _ in range(3):
        r = W.one_round(surgkit, inputs, refs, tmp_path / "race" / "out.h5")
        assert r["ok"], r
