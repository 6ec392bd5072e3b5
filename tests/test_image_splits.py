"""data split --by image: image index lists per episode in image_mask/, read by image_split()."""
from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from conftest import run_cli

from surgkit.data.episode import Annotations, Episode, ImageStream
from surgkit.data.format import SurgFile, write_file
from surgkit.data.splits import image_split, make_image_splits


def image_episode(eid: str, m: int) -> Episode:
    boxes = np.array([[1, 1, 5, 5]] * m, np.float32)
    return Episode(id=eid, time_s=np.arange(m, dtype=float),
                   images={"main": ImageStream(rgb=np.zeros((m, 8, 8, 3), np.uint8))},
                   annotations=Annotations(camera="main", boxes_xyxy_px=boxes, boxes_frame=np.arange(m),
                                           boxes_class=np.zeros(m, np.int64), class_names=["x"]))


def test_make_image_splits_counts_and_determinism():
    s = make_image_splits({"a": 10, "b": 7}, (0.9, 0.1), seed=3)
    assert sorted(s) == ["test", "train"]
    for eid, m in (("a", 10), ("b", 7)):
        tr, te = s["train"][eid], s["test"][eid]
        assert np.intersect1d(tr, te).size == 0 and sorted(np.concatenate([tr, te]).tolist()) == list(range(m))
        assert (np.diff(tr) > 0).all()
    assert len(s["train"]["a"]) == 9 and len(s["test"]["a"]) == 1
    assert len(s["test"]["b"]) == 1  # every split with a ratio > 0 gets an image
    again = make_image_splits({"a": 10}, (0.9, 0.1), seed=3)  # another episode does not move "a"
    np.testing.assert_array_equal(again["test"]["a"], s["test"]["a"])
    others = {tuple(make_image_splits({"a": 10}, (0.5, 0.5), seed=k)["test"]["a"]) for k in range(6)}
    assert len(others) > 1  # the seed matters


def test_split_by_image_cli(tmp_path):
    data = tmp_path / "d.h5"
    write_file(data, [image_episode("images", 10)], "test")
    code, out, err = run_cli("data", "split", data, "--by", "image", "--ratios", "0.9,0.1", "--seed", "1")
    assert code == 0, err
    assert "train: 9 images" in out and "test: 1 images" in out
    with h5py.File(data, "r") as h5:
        d = h5["image_mask/test/images"]
        assert d.dtype == np.int64 and d.shape == (1,)
        assert h5["image_mask/test"].attrs["by"] == "image"
    with SurgFile(data) as f:
        tr, te = image_split(f, "train"), image_split(f, "test")
    assert set(tr) == {"images"} and len(tr["images"]) == 9
    assert sorted(tr["images"].tolist() + te["images"].tolist()) == list(range(10))
    # refused without --force; the file is unchanged
    code, _, err = run_cli("data", "split", data, "--by", "image", "--ratios", "0.5,0.5")
    assert code == 2 and "--force" in err
    np.testing.assert_array_equal(image_split(data, "train")["images"], tr["images"])
    assert run_cli("data", "split", data, "--by", "image", "--ratios", "0.5,0.5", "--force")[0] == 0
    assert len(image_split(data, "train")["images"]) == 5
    # with a prefix
    assert run_cli("data", "split", data, "--by", "image", "--ratios", "0.7,0.2,0.1", "--prefix", "f1")[0] == 0
    assert {k: len(v["images"]) for k, v in ((n, image_split(data, f"f1/{n}")) for n in ("train", "valid", "test"))} \
        == {"train": 7, "valid": 2, "test": 1}
    with pytest.raises(Exception, match="no image split 'nope'"):
        image_split(data, "nope")


def test_eval_on_an_image_split(tmp_path):
    """A 90/10 split of one folder: eval --split test scores the one test image only."""
    data = tmp_path / "d.h5"
    write_file(data, [image_episode("images", 10)], "test")
    assert run_cli("data", "split", data, "--by", "image", "--ratios", "0.9,0.1")[0] == 0
    test_img = int(image_split(data, "test")["images"][0])
    preds = tmp_path / "p.json"
    # perfect on the test image, wrong on every other one (which the split leaves out)
    preds.write_text(json.dumps([{"image_id": i, "category_id": 1, "bbox": [1, 1, 4, 4] if i == test_img else [6, 6, 1, 1],
                                  "score": 0.95} for i in range(10)]))
    code, out, err = run_cli("eval", "--metric", "map", "--predictions", preds, "--data", data, "--split", "test")
    assert code == 0, err
    r = json.loads(out)
    assert r["n_images"] == 1 and r["map"] == pytest.approx(1.0, abs=1e-12) and r["n_dets_outside_split"] == 9
    code, out, _ = run_cli("eval", "--metric", "map", "--predictions", preds, "--data", data)
    assert json.loads(out)["map"] < 0.2


def test_split_by_image_needs_images(tmp_path):
    data = tmp_path / "k.h5"
    write_file(data, [Episode(id="e", time_s=np.arange(3.0), streams={"x": np.zeros(3)})], "test")
    code, _, err = run_cli("data", "split", data, "--by", "image")
    assert code == 2 and "no image episode" in err
