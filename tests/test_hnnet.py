"""HNNet (seed 002 §2.1): eq. 1 targets and eq. 3 mapping by hand, the grid, a tiny train -> eval
through ``eval --metric pd --checkpoint``, resume, and one-line errors for bad keypoint files."""
from __future__ import annotations

import json
import math
import shutil

import h5py
import numpy as np
import pytest

from conftest import run_cli
from surgkit.systems.cricothyrotomy import heatmaps as hm

TINY = ["--set", "model.region_width=8", "--set", "model.feat_channels=10", "--set", "model.width=8",
        "--batch-size", "4", "--stages", "2", "--set", "save_every=4"]


def test_eq1_target_by_hand():
    w = hm.Window(0, 0, 8, 12)
    t = hm.gaussian_target(np.array([2.5, 0.5]), w, k=2.0, shape_hw=(4, 6), sigma_px=2.0)
    # cell (r, c) centre: x = 2 (c + 1/2) - 1/2 = 2c + 0.5, y = 2r + 0.5
    assert t[0, 1] == pytest.approx(1.0)
    assert t[0, 2] == pytest.approx(math.exp(-4.0 / 4.0))  # 2 px away, sigma 2 px
    assert t[1, 2] == pytest.approx(math.exp(-8.0 / 4.0))
    assert t.shape == (4, 6) and t.argmax() == 1


def test_eq3_mapping_by_hand_and_round_trip():
    w = hm.Window(12, 18, 36, 54)
    heat = np.zeros((18, 27))
    heat[3, 5] = 1.0
    # x = x0 + k (c + 1/2) - 1/2 = 18 + 2 * 5.5 - 0.5; y = 12 + 2 * 3.5 - 0.5
    np.testing.assert_allclose(hm.heatmap_to_image(heat, w, 2.0, refine=False), [28.5, 18.5])
    xy = np.array([40.5, 30.5])  # a cell centre: the target's peak maps back to it exactly
    t = hm.gaussian_target(xy, w, 2.0, (18, 27), 2.0)
    np.testing.assert_allclose(hm.heatmap_to_image(t, w, 2.0), xy, atol=1e-9)


def test_grid_cells_windows_and_region_pd_by_hand():
    hw = (144, 216)  # cells of 12 x 18 px
    np.testing.assert_array_equal(hm.cell_of(np.array([[17.4, 11.4], [17.5, 11.5], [215.0, 143.0]]), hw),
                                  [[0, 0], [1, 1], [11, 11]])
    assert hm.cell_window((0, 0), hw, 12, 3) == hm.Window(0, 0, 36, 54)
    assert hm.cell_window((11, 5), hw, 12, 3) == hm.Window(108, 72, 36, 54)  # slid inside the image
    assert hm.cell_window((5, 5), (48, 72), 12, 5) == hm.Window(12, 18, 20, 30)
    r = hm.region_pd(np.array([[0, 0], [5, 5], [3, 3]]), np.array([[0, 0], [6, 4], [5, 3]]))
    assert r["region_pd"] == {"0": pytest.approx(1 / 3), "1": pytest.approx(2 / 3)} and r["n"] == 3


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("hnnet")
    path = d / "neck.h5"
    code, _, err = run_cli("synth", "neck", "-o", path, "--seed", "4", "--subjects", "2", "--images", "10")
    assert code == 0, err
    return d, path


def test_tiny_training_lowers_the_loss_and_eval_pd_checkpoint(tiny):
    d, path = tiny
    run = d / "run"
    code, out, err = run_cli("train", "hnnet", "--config", "configs/cricothyrotomy/hnnet.toml", "--data", path,
                             "--out", run, "--region-steps", "12", "--keypoint-steps", "12", *TINY)
    assert code == 0, err
    s = json.loads(out)
    assert s["steps"] == {"region": 12, "keypoint": 12}
    for phase in ("region", "keypoint"):
        assert s["final_loss"][phase] < s["first_loss"][phase]
    code, _, err = run_cli("eval", "--metric", "pd", "--checkpoint", run, "--data", path, "--split", "test",
                           "--json-out", d / "pd.json")
    assert code == 0, err
    r = json.loads((d / "pd.json").read_text())
    assert set(r["pd_px"]) == {"5", "10", "20", "30"} and set(r["pd_mm"]) == {"1", "2", "5"}
    assert set(r["region_pd"]) == {"0", "1"} and r["n"] == r["region_n"] >= 1
    assert r["latency_ms"]["region_ms"] > 0 and r["latency_ms"]["keypoint_ms"] > 0
    assert all(0.0 <= v <= 1.0 for v in r["pd_px"].values())


def test_resume_equals_an_uninterrupted_run(tiny):
    """A run stopped after its step-4 checkpoint and resumed ends with the uninterrupted run's weights."""
    import torch

    from surgkit.systems.cricothyrotomy.train_hnnet import TrainConfig, train

    d, path = tiny
    cfg = TrainConfig(stages=2, region_steps=8, keypoint_steps=0, batch_size=4, save_every=4)
    mc = {"region_width": 8, "feat_channels": 10, "width": 8}
    train(path, d / "a", cfg=cfg, model_config=mc)

    def stop(line: str) -> None:
        if "step 4/" in line:
            raise KeyboardInterrupt  # killed right after the step-4 checkpoint

    with pytest.raises(KeyboardInterrupt):
        train(path, d / "b", cfg=cfg, model_config=mc, log=stop)
    assert train(path, d / "b", cfg=cfg, resume=True)["steps"]["region"] == 8
    sa = torch.load(d / "a" / "model.pt", weights_only=True)["state_dict"]
    sb = torch.load(d / "b" / "model.pt", weights_only=True)["state_dict"]
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k], rtol=0, atol=1e-6, msg=k)
    code, _, err = run_cli("train", "hnnet", "--data", path, "--out", d / "a", "--region-steps", "8")
    assert code == 2 and "--force" in err  # an existing run is not overwritten


def _broken(src, dst, fn):
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        fn(f["episodes/neck/annotations"])
    return dst


def test_bad_keypoint_files_one_line_exit_2(tiny):
    d, path = tiny

    def more_rows(ag):
        kp, vis = ag["keypoints_px"][()], ag["keypoints_visible"][()]
        del ag["keypoints_px"], ag["keypoints_visible"]
        ag["keypoints_px"] = np.concatenate([kp, kp[:3]])
        ag["keypoints_visible"] = np.concatenate([vis, vis[:3]])

    def bad_vis(ag):
        v = ag["keypoints_visible"][()]
        v[2, 0] = 3
        ag["keypoints_visible"][...] = v

    for name, fn, needle in (("rows", more_rows, "keypoints_px"), ("vis", bad_vis, "keypoints_visible")):
        bad = _broken(path, d / f"bad_{name}.h5", fn)
        code, _, err = run_cli("train", "hnnet", "--data", bad, "--out", d / f"r_{name}", "--region-steps", "1",
                               "--keypoint-steps", "1", *TINY)
        assert code == 2 and len(err.strip().splitlines()) == 1 and needle in err, err
