"""surgkit train detector and eval --metric map --checkpoint: torchvision's Faster R-CNN at 128 px,
training that lowers the loss on a tiny set, resume, the checkpoint path scored by the same shared
code as a predictions file, one-line errors, and the mean-box baseline (hand-worked)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli

from surgkit.data.episode import Annotations, Episode, ImageStream
from surgkit.data.format import write_file

CLASSES = ["square", "bar"]


def _tiny_file(path: Path, n: int = 8, size: int = 96, depth: bool = False) -> Path:
    """``n`` grey images, each with a red square (class 0) and a blue bar (class 1) at random places."""
    rng = np.random.default_rng(0)
    rgb = (rng.integers(90, 130, (n, size, size, 3))).astype(np.uint8)
    boxes, frames, classes = [], [], []
    for i in range(n):
        x, y = rng.integers(4, size - 40, 2)
        rgb[i, y:y + 32, x:x + 32] = (220, 30, 30)
        boxes.append((x, y, x + 32, y + 32)); frames.append(i); classes.append(0)
        bx, by = rng.integers(4, size - 44, 2)
        if abs(bx - x) < 36 and abs(by - y) < 36:
            bx, by = (x + 40) % (size - 44), (y + 48) % (size - 20)
        rgb[i, by:by + 16, bx:bx + 40] = (30, 40, 220)
        boxes.append((bx, by, bx + 40, by + 16)); frames.append(i); classes.append(1)
    ann = Annotations(camera="main", boxes_xyxy_px=np.array(boxes, np.float32), boxes_frame=np.array(frames),
                      boxes_class=np.array(classes), class_names=list(CLASSES))
    img = ImageStream(rgb=rgb, size_hw=np.tile([size, size], (n, 1)), files=[f"im{i}.png" for i in range(n)])
    if depth:
        img.depth_m = np.full((n, size, size), 0.3, np.float32)
    ep = Episode(id="images", time_s=np.arange(n, dtype=float), images={"main": img}, annotations=ann)
    write_file(path, [ep], "test", force=True)
    code, _, err = run_cli("data", "split", path, "--by", "image", "--ratios", "0.75,0.25", "--seed", "0")
    assert code == 0, err
    return path


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return _tiny_file(tmp_path_factory.mktemp("det") / "tiny.h5")


def _train(tiny: Path, out: Path, epochs: int, **kw):
    from surgkit.systems.detection.data import AugmentConfig
    from surgkit.systems.detection.train import TrainConfig, train

    cfg = TrainConfig(epochs=epochs, batch_size=3, lr=1e-3, warmup_steps=2, valid_fraction=0.0, **kw)
    return train(tiny, out, cfg=cfg, augment=AugmentConfig(color=0.0), split="train", force=True)


def test_model_is_torchvision_faster_rcnn_at_128px():
    from torchvision.models.detection import FasterRCNN

    from surgkit.systems.detection.models.detector import Config, Model

    m = Model(Config())
    assert isinstance(m, FasterRCNN)
    assert tuple(m.transform.min_size) == (128,) and m.transform.max_size == 128
    assert 0.8e6 < sum(p.numel() for p in m.parameters()) < 1.5e6  # sized for a CPU (docs/DETECTION.md)
    m.eval()
    import torch

    with torch.no_grad():  # a 128 px image is not resized: boxes come back in its own pixels
        out = m([torch.rand(3, 128, 128)])[0]
    assert out["boxes"].shape[1] == 4 and (out["boxes"] <= 128).all()


def test_recipe_sets_the_roi_sampler():
    import pytest

    from surgkit.systems.detection.models.detector import Config, Model
    from surgkit.systems.detection.train import ModelRecipe

    kw = ModelRecipe(roi_batch=64, roi_positive_fraction=0.5, representation=256).to_config()
    assert kw == {"roi_batch": 64, "roi_positive_fraction": 0.5, "representation": 256}
    sampler = Model(Config(**kw)).roi_heads.fg_bg_sampler  # torchvision's own sampler gets the values
    assert sampler.batch_size_per_image == 64 and sampler.positive_fraction == 0.5
    assert Model(Config()).roi_heads.fg_bg_sampler.positive_fraction == 0.25  # unset: torchvision's default
    with pytest.raises(ValueError, match="roi_positive_fraction"):
        Config(roi_positive_fraction=1.5)


def test_training_lowers_the_loss_and_resumes_exactly(tiny, tmp_path, monkeypatch):
    import torch

    from surgkit.models import checkpoint as ckpt

    s = _train(tiny, tmp_path / "a", epochs=8)
    hist = ckpt.load(tmp_path / "a")["train_state"]["history"]
    losses = [h["loss"] for h in hist]
    assert np.mean(losses[-2:]) < 0.75 * losses[0], losses
    assert s["steps"] == 8 * 2 and s["train_images"] == 6
    # a run of 8 stopped by the wall-clock safety net after 4, then resumed: the same weights as 8 straight
    from surgkit.core.errors import SurgkitError
    from surgkit.systems.detection.train import TrainConfig, train
    from surgkit.train import engine

    monkeypatch.setattr(engine.TimeBudget, "would_overrun", lambda self, done: done >= 4)
    with pytest.raises(SurgkitError, match="max_minutes"):
        _train(tiny, tmp_path / "b", epochs=8)
    monkeypatch.undo()
    assert ckpt.load(tmp_path / "b")["train_state"]["epoch"] == 4
    train(tiny, tmp_path / "b", cfg=TrainConfig(epochs=8), resume=True)
    wa, wb = ckpt.load(tmp_path / "a")["state_dict"], ckpt.load(tmp_path / "b")["state_dict"]
    assert all(torch.allclose(wa[k].float(), wb[k].float(), atol=1e-5) for k in wa)
    code, _, err = run_cli("train", "detector", "--data", tiny, "--out", tmp_path / "a", "--epochs", "1")
    assert code == 2 and "--force" in err


def test_rgbd_run_starts_an_rgb_one(tmp_path):
    """--init-from an RGB-D run on images without depth: its RGB filters and normalisation carry over."""
    import torch

    from surgkit.core.errors import SurgkitError
    from surgkit.models import checkpoint as ckpt
    from surgkit.systems.detection.data import AugmentConfig
    from surgkit.systems.detection.train import STEM, TrainConfig, train

    rgbd = _tiny_file(tmp_path / "rgbd.h5", depth=True)
    rgb = _tiny_file(tmp_path / "rgb.h5")
    _train(rgbd, tmp_path / "d", epochs=1, depth=True)
    src = ckpt.load(tmp_path / "d")
    assert src["config"]["in_channels"] == 4 and src["state_dict"][STEM].shape[1] == 4
    cfg = TrainConfig(epochs=1, batch_size=3, lr=0.0, warmup_steps=1, lr_final_frac=1.0, valid_fraction=0.0)
    train(rgb, tmp_path / "r", cfg=cfg, augment=AugmentConfig(color=0.0), split="train", init_from=tmp_path / "d")
    dst = ckpt.load(tmp_path / "r")
    assert dst["config"]["in_channels"] == 3
    assert dst["config"]["image_mean"] == src["config"]["image_mean"][:3]
    assert dst["config"]["image_std"] == src["config"]["image_std"][:3]
    assert torch.equal(dst["state_dict"][STEM], src["state_dict"][STEM][:, :3])  # lr 0: the weights as carried over
    with pytest.raises(SurgkitError, match="3-channel run cannot start a 4-channel"):
        train(rgbd, tmp_path / "x", cfg=TrainConfig(epochs=1, depth=True, valid_fraction=0.0), init_from=tmp_path / "r")


def test_eval_checkpoint_is_scored_like_its_predictions_file(tiny, tmp_path):
    from surgkit.models import checkpoint as ckpt
    from surgkit.systems.detection.predict import detect, load_detector

    run = tmp_path / "run"
    code, out, err = run_cli("train", "detector", "--data", tiny, "--out", run, "--epochs", "4", "--batch-size", "3",
                             "--set", "valid_fraction=0", "--set", "warmup_steps=2", "--set", "augment.color=0")
    assert code == 0, err
    js = tmp_path / "ck.json"
    code, _, err = run_cli("eval", "--metric", "map", "--checkpoint", run, "--data", tiny, "--split", "test",
                           "--json-out", js)
    assert code == 0, err
    rep = json.loads(js.read_text())
    for k in ("map", "map50", "per_class_ap", "accuracy", "n_images", "latency_ms"):
        assert k in rep
    assert rep["n_images"] == 2 and rep["latency_ms"]["threads"] == 1
    assert rep["latency_ms"]["total_ms"] >= rep["latency_ms"]["backbone_ms"] > 0
    # the same detections, written as a COCO results file, score the same through --predictions
    _, model, depth = load_detector(ckpt.load(run))
    from surgkit.data.splits import image_split

    items = [("images", int(i)) for i in image_split(tiny, "test")["images"]]
    dets = detect(model, tiny, items, depth=depth)
    for d in dets:
        d.pop("episode")
    p = tmp_path / "dets.json"
    p.write_text(json.dumps(dets))
    js2 = tmp_path / "pr.json"
    code, _, err = run_cli("eval", "--metric", "map", "--predictions", p, "--data", tiny, "--split", "test",
                           "--json-out", js2)
    assert code == 0, err
    rep2 = json.loads(js2.read_text())
    for k in ("map", "map50", "accuracy", "n_dets"):
        assert rep[k] == rep2[k], k


def _one_error_line(args, *must):
    code, out, err = run_cli(*args)
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), (code, out, err)
    for m in must:
        assert m in lines[0], (m, lines[0])


def test_bad_checkpoints_and_channels(tiny, tmp_path):
    from surgkit.models import checkpoint as ckpt

    foreign = tmp_path / "dense" / "model.pt"
    foreign.parent.mkdir()
    ckpt.save(foreign, model_name="dense", config={}, state_dict={})
    _one_error_line(["eval", "--metric", "map", "--checkpoint", foreign.parent, "--data", tiny], "'dense'",
                    "writes no boxes")
    # a model that takes depth, on a file without depth maps
    run = tmp_path / "d4"
    deep = _tiny_file(tmp_path / "deep.h5", n=4, depth=True)
    code, _, err = run_cli("train", "detector", "--data", deep, "--out", run, "--epochs", "1", "--depth",
                           "--batch-size", "3", "--set", "valid_fraction=0")
    assert code == 0, err
    _one_error_line(["eval", "--metric", "map", "--checkpoint", run, "--data", tiny], "depth")
    _one_error_line(["train", "detector", "--data", tiny, "--out", tmp_path / "x", "--depth", "--epochs", "1"],
                    "no depth")
    _one_error_line(["train", "detector", "--data", tiny, "--out", tmp_path / "x", "--set", "epochs=many"],
                    "epochs")
    # --init-from a checkpoint of another kind
    _one_error_line(["train", "detector", "--data", tiny, "--out", tmp_path / "y", "--epochs", "1",
                     "--init-from", foreign.parent], "'dense'")


def test_detector_on_arrays_and_wrong_channels(tiny, tmp_path):
    """The in-memory detector (what sim conveyor calls) matches the file path and refuses bad images."""
    from surgkit.core.errors import SurgkitError
    from surgkit.data.surgfile import SurgFile
    from surgkit.models import checkpoint as ckpt
    from surgkit.systems.detection.predict import Detector, detect, load_detector

    run = tmp_path / "run"
    _train(tiny, run, epochs=2)
    det = Detector(run)
    assert det.class_names == CLASSES and not det.depth
    with SurgFile(tiny) as f:
        rgb = f.image("images", "main", 0)
    got = det(rgb)
    _, model, _ = load_detector(ckpt.load(run))
    ref = [d for d in detect(model, tiny, [("images", 0)], depth=False)]
    assert len(ref) == len(got["scores"])
    assert np.allclose(got["scores"], [d["score"] for d in ref], atol=1e-5)
    assert np.allclose(got["labels"], [d["category_id"] - 1 for d in ref])
    for bad in (rgb[..., 0], np.concatenate([rgb, rgb[..., :1]], 2)):  # grey and RGBA
        with pytest.raises(SurgkitError, match="channel|shape"):
            det(bad)
    foreign = tmp_path / "dense" / "model.pt"
    foreign.parent.mkdir()
    ckpt.save(foreign, model_name="dense", config={}, state_dict={})
    with pytest.raises(SurgkitError, match="'dense'"):
        Detector(foreign)


def test_mean_box_baseline_hand_worked(tmp_path):
    from surgkit.systems.detection.baseline import mean_box_results

    data = _tiny_file(tmp_path / "t.h5", n=4)
    from surgkit.data.splits import image_split
    from surgkit.data.surgfile import SurgFile

    tr = image_split(data, "train")["images"]
    with SurgFile(data) as f:
        a = f.annotations("images")
    rows = np.isin(a.boxes_frame, tr)
    want = np.asarray(a.boxes_xyxy_px, float)[rows].mean(0) / 96.0  # every image is 96 x 96
    rec = mean_box_results(data, "train", "test")
    assert np.allclose(rec["mean_box_rel"], want)
    te = image_split(data, "test")["images"]
    assert [r["image_id"] for r in rec["results"]] == list(te)
    x1, y1, x2, y2 = want * 96
    assert np.allclose(rec["results"][0]["bbox"], [x1, y1, x2 - x1, y2 - y1])
    assert rec["category_id"] in (1, 2)  # a tie of the two classes: the first most frequent (class 0 + 1)
    assert rec["category_id"] == 1
