"""surgkit eval --device: checked before any file is read; cuda scores match the CPU's (GPU machines only)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conftest import run_cli

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU")


@pytest.mark.parametrize("metric", ["euclid", "f1"])
def test_unknown_device_is_one_line_exit_2(tmp_path, metric):
    code, _, err = run_cli("eval", "--metric", metric, "--checkpoint", tmp_path / "none", "--data", tmp_path / "x.h5",
                           "--device", "tpu")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--device" in err and "tpu" in err


def test_cuda_without_a_gpu_is_one_line_exit_2(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    code, _, err = run_cli("eval", "--metric", "euclid", "--checkpoint", tmp_path / "none", "--data", tmp_path / "x.h5",
                           "--device", "cuda")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "cuda" in err


@pytest.fixture(scope="module")
def camera_run(tmp_path_factory):
    """An untrained GRU checkpoint and two short autocamera-like episodes (scores need no training)."""
    from surgkit.core.geometry import KEYHOLE_M
    from surgkit.data.format import Episode, write_file
    from surgkit.models import checkpoint as ckpt
    from surgkit.models import registry

    d = tmp_path_factory.mktemp("camdev")
    rng = np.random.default_rng(0)
    eps = []
    for e in range(2):
        t = np.arange(300) / 100.0
        mid = np.stack([0.03 * np.sin(1.3 * t + e), 0.02 * np.cos(0.9 * t), 0.004 * np.sin(0.5 * t)], 1)
        u = (mid - KEYHOLE_M) / np.linalg.norm(mid - KEYHOLE_M, axis=1, keepdims=True)
        ecm = mid - 0.1 * u + rng.normal(0, 1e-4, mid.shape)
        eps.append(Episode(id=f"ep{e}", time_s=t, streams={"psm1_tip_m": mid + [0.02, 0, 0],
                                                           "psm2_tip_m": mid - [0.02, 0, 0], "ecm_tip_m": ecm},
                           attrs={"operator": "autocamera", "rate_hz": 100.0, "frame": "scene"}))
    data = d / "cam.h5"
    write_file(data, eps, "test")
    torch.manual_seed(0)
    cfg, model = registry.build("gru")
    ckpt.save(d / "gru" / "model.pt", model_name="gru", config=cfg, state_dict=model.state_dict(), data_file=data)
    return d / "gru", data


def test_camera_eval_on_cpu_by_default(camera_run):
    from surgkit.systems.camera.eval import evaluate

    run, data = camera_run
    a = evaluate(run, data, log=lambda m: None)
    b = evaluate(run, data, log=lambda m: None, device="cpu")
    for k in ("within_1mm", "median_mm"):
        assert a[k] == b[k]
    assert a["rollout"]["mean_mm"] == b["rollout"]["mean_mm"]


@CUDA
def test_camera_eval_on_cuda_matches_cpu(camera_run):
    from surgkit.systems.camera.eval import evaluate

    run, data = camera_run
    cpu = evaluate(run, data, log=lambda m: None)
    gpu = evaluate(run, data, log=lambda m: None, device="cuda")
    assert gpu["median_mm"] == pytest.approx(cpu["median_mm"], rel=1e-3, abs=1e-3)
    assert gpu["windowed"]["median_mm"] == pytest.approx(cpu["windowed"]["median_mm"], rel=1e-3, abs=1e-3)
    assert gpu["rollout"]["mean_mm"] == cpu["rollout"]["mean_mm"]  # the rollout policy is numpy either way


@pytest.fixture(scope="module")
def gesture_run(tmp_path_factory):
    from surgkit.systems.gestures import synth as suturing
    from surgkit.systems.gestures.train import TrainConfig, train

    d = tmp_path_factory.mktemp("gdev")
    data = d / "syn.h5"
    suturing.write(data, users=2, trials=1, seed=2, stitches=2)
    train(data, d / "r", fold="louo:1", arm="left", tc=TrainConfig(epochs=1, batch_size=128, es_patience=50))
    return d / "r", data


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=CUDA)])
def test_gesture_eval_device(gesture_run, device, tmp_path):
    run, data = gesture_run
    outs = {}
    for dev in ("cpu", device):
        js = tmp_path / f"{dev}.json"
        code, _, err = run_cli("eval", "--metric", "f1", "--checkpoint", run, "--data", data, "--json-out", js,
                               "--device", dev, "--force")
        assert code == 0, err
        outs[dev] = json.loads(js.read_text())
    assert outs[device]["left"]["macro_f1"] == pytest.approx(outs["cpu"]["left"]["macro_f1"], abs=0.02)
