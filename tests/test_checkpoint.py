"""Checkpoints load weights-only: plain data round-trips, and a file that carries code is refused unrun."""
from __future__ import annotations

import os
import pickle
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import run_cli
from surgkit.core.errors import SurgkitError
from surgkit.models import checkpoint as ckpt


class Payload:
    """Unpickling this creates ``marker`` (and would run any other call just the same)."""

    def __init__(self, marker: Path, shell: bool):
        self.marker, self.shell = marker, shell

    def __reduce__(self):
        if self.shell:
            return os.system, (f"touch {self.marker}",)
        return Path.touch, (self.marker,)


def plant(run: Path, marker: Path, *, shell: bool, zipped: bool) -> Path:
    """A run folder whose model.pt is a pickle payload dressed as a checkpoint."""
    run.mkdir(parents=True, exist_ok=True)
    bad = {"kind": ckpt.CHECKPOINT_KIND, "version": 1, "model": "dense", "config": {},
           "state_dict": {}, "extra": {"x": Payload(marker, shell)}}
    f = run / "model.pt"
    if zipped:
        torch.save(bad, f)
    else:
        f.write_bytes(pickle.dumps(bad, protocol=4))
    return f


@pytest.fixture
def data_file(tmp_path):
    from surgkit.data.format import Episode, write_file

    t = np.arange(20) / 100.0
    z = np.zeros((20, 3))
    p = tmp_path / "cam.h5"
    write_file(p, [Episode(id="ep00", time_s=t, streams={"psm1_tip_m": z, "psm2_tip_m": z, "ecm_tip_m": z},
                           attrs={"rate_hz": 100.0, "frame": "scene"})], "test")
    return p


def test_the_planted_payload_is_live(tmp_path):
    """Guard for the tests below: an unrestricted unpickle of the plant does create the marker."""
    marker = tmp_path / "ran"
    f = plant(tmp_path / "run", marker, shell=False, zipped=False)
    pickle.loads(f.read_bytes())
    assert marker.exists()


@pytest.mark.parametrize("shell", [False, True])
@pytest.mark.parametrize("zipped", [True, False])
def test_payload_is_refused_by_the_loader_without_running(tmp_path, shell, zipped):
    marker = tmp_path / "ran"
    f = plant(tmp_path / "run", marker, shell=shell, zipped=zipped)
    with pytest.raises(SurgkitError) as e:
        ckpt.load(tmp_path / "run")
    msg = str(e.value)
    assert "\n" not in msg and str(f) in msg and "pickle" in msg and "refused" in msg
    assert ("system" if shell else "pathlib") in msg  # names what it refused
    assert not marker.exists()


def test_payload_is_refused_by_eval_euclid(tmp_path, data_file):
    marker = tmp_path / "ran"
    plant(tmp_path / "run", marker, shell=True, zipped=True)
    code, out, err = run_cli("eval", "--metric", "euclid", "--checkpoint", tmp_path / "run", "--data", data_file)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "refused" in err and "model.pt" in err
    assert not marker.exists()


@pytest.mark.parametrize("load", ["learned", "online", "controller", "sim"])
def test_every_checkpoint_reader_refuses_it(tmp_path, data_file, load):
    marker = tmp_path / "ran"
    run = tmp_path / "run"
    plant(run, marker, shell=False, zipped=True)
    if load == "sim":
        code, _, err = run_cli("sim", "camera", "--controller", "dense", "--checkpoint", run, "--data", data_file,
                               "--json-out", tmp_path / "sim.json")
        assert code == 2 and len(err.strip().splitlines()) == 1 and "refused" in err
    else:
        with pytest.raises(SurgkitError, match="refused"):
            if load == "learned":
                from surgkit.systems.camera.policies.learned import from_checkpoint

                from_checkpoint(run)
            elif load == "online":
                from surgkit.systems.gestures.online import load_model

                load_model(run)
            else:
                from surgkit.systems.camera.closed_loop import build_controller

                build_controller("gru", checkpoint=run)
    assert not marker.exists()


@dataclass
class Cfg:
    width: int = 3
    scale: float = 0.5


def test_trainer_state_round_trips_as_plain_data(tmp_path):
    """numpy arrays, scalars, RNG state, dataclasses and an optimiser survive a weights-only load."""
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model(torch.randn(5, 3)).sum().backward()
    opt.step()
    rng = np.random.default_rng(7)
    ts = {"optimizer": opt.state_dict(), "np_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
          "history": [{"epoch": 1, "loss": np.float32(0.25), "ok": np.bool_(True)}], "best": np.float64(0.1),
          "ema": {k: v.clone() for k, v in model.state_dict().items()}, "cfg": Cfg(), "where": tmp_path}
    f = ckpt.save(tmp_path / "model.pt", model_name="dense", config=Cfg(), state_dict=model.state_dict(),
                  norm={"mean": np.arange(3.0), "std": np.ones(3, np.float32)}, extra={"n": np.int64(4)},
                  train_state=ts)
    p = ckpt.load(f)
    assert p["config"] == {"width": 3, "scale": 0.5}
    assert p["norm"]["mean"] == [0.0, 1.0, 2.0] and p["extra"]["n"] == 4 and type(p["extra"]["n"]) is int
    t = p["train_state"]
    assert t["history"][0] == {"epoch": 1, "loss": 0.25, "ok": True} and t["best"] == 0.1
    assert t["cfg"] == {"width": 3, "scale": 0.5} and t["where"] == str(tmp_path)
    again = np.random.default_rng()
    again.bit_generator.state = t["np_rng"]
    assert again.random() == rng.random()
    assert isinstance(p["state_dict"], OrderedDict) and p["state_dict"]._metadata == model.state_dict()._metadata
    fresh = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    fresh.load_state_dict(p["state_dict"])
    torch.optim.AdamW(fresh.parameters(), lr=1e-3).load_state_dict(t["optimizer"])


def test_an_unstorable_object_fails_at_save_and_writes_nothing(tmp_path):
    with pytest.raises(TypeError, match=r"extra\.fn"):
        ckpt.save(tmp_path / "model.pt", model_name="dense", config={}, state_dict={}, extra={"fn": len})
    assert not (tmp_path / "model.pt").exists()


def _good(tmp_path) -> Path:
    return ckpt.save(tmp_path / "good.pt", model_name="dense", config={}, state_dict={"w": torch.ones(64, 64)})


@pytest.mark.parametrize("damage, field", [
    ("truncated", None), ("garbage", None), ("foreign", "kind"), ("version", "version"),
    ("state_dict", "state_dict"), ("config", "config"), ("extra", "extra")])
def test_damaged_files_are_one_line_errors(tmp_path, damage, field):
    f = tmp_path / "model.pt"
    if damage == "truncated":
        raw = _good(tmp_path).read_bytes()
        f.write_bytes(raw[: len(raw) // 2])
    elif damage == "garbage":
        f.write_bytes(b"not a checkpoint")
    elif damage == "foreign":
        torch.save({"weights": torch.zeros(2)}, f)
    else:
        p = torch.load(_good(tmp_path), weights_only=True)
        p[damage] = {"version": 99, "state_dict": {"w": [1.0]}, "config": [1], "extra": "x"}[damage]
        torch.save(p, f)
    with pytest.raises(SurgkitError) as e:
        ckpt.load(f)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(f))
    if field:
        assert msg.startswith(f"{f}: {field}:")
    else:
        assert "corrupt" in msg
    code, _, err = run_cli("eval", "--metric", "euclid", "--checkpoint", f, "--data", f)
    assert code == 2 and len(err.strip().splitlines()) == 1 and str(f) in err
