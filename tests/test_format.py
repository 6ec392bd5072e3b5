import multiprocessing as mp

import h5py
import numpy as np
import pytest

from surgkit.data import Annotations, Episode, ImageStream, SurgFile, open_file, write_file
from surgkit.data.dataset import WindowDataset
from surgkit.core.errors import SurgkitError


def _episode(eid="ep0", n=20, user="1"):
    t = np.arange(n) / 30.0
    return Episode(
        id=eid, time_s=t,
        streams={"psm1_tip_m": np.random.default_rng(0).normal(size=(n, 3))},
        stream_attrs={"psm1_tip_m": {"unit": "m", "columns": ["x", "y", "z"]}},
        labels={"gesture_right": np.r_[np.zeros(n // 2), -np.ones(n - n // 2)].astype(int)},
        label_names={"gesture_right": ["NH", "NP"]},
        attrs={"user": user, "trial": "1", "source_file": "x.csv", "rate_hz": 30.0},
        images={"main": ImageStream(rgb=np.zeros((2, 8, 6, 3), np.uint8), depth_m=np.ones((2, 8, 6)))},
        annotations=Annotations(camera="main", boxes_xyxy_px=np.array([[1, 1, 4, 4]]), boxes_frame=np.array([0]),
                                boxes_class=np.array([0]), class_names=["tool"]),
    )


def test_roundtrip(tmp_path):
    p = write_file(tmp_path / "a.h5", [_episode(), _episode("ep1", user="2")], "test",
                   splits={"train": ["ep0"], "louo/1/train": ["ep1"], "louo/1/test": ["ep0"]})
    f = open_file(p)
    assert f.format_version == 2 and f.attrs["source_kind"] == "test"
    assert f.episode_ids() == ["ep0", "ep1"]
    ep = f.load_episode("ep0")
    assert ep.n == 20 and ep.stream_attrs["psm1_tip_m"]["unit"] == "m"
    assert ep.label_names["gesture_right"] == ["NH", "NP"]
    assert (ep.labels["gesture_right"] == -1).sum() == 10
    im = ep.images["main"]
    assert len(im.rgb) == 2 and im.rgb[1].shape == (8, 6, 3) and im.kind == "stills"
    np.testing.assert_array_equal(im.depth_m[0], np.ones((8, 6), np.float32))
    assert ep.annotations.class_names == ["tool"]
    assert f.split("train") == ["ep0"]
    assert f.split("louo:1") == ["ep1"] and f.split("louo:1/test") == ["ep0"]
    with pytest.raises(SurgkitError, match="no split"):
        f.split("nope")


def test_refuses_overwrite_and_leaves_nothing_on_failure(tmp_path):
    p = tmp_path / "a.h5"
    write_file(p, [_episode()], "test")
    with pytest.raises(SurgkitError, match="--force"):
        write_file(p, [_episode()], "test")
    bad = _episode("bad")
    bad.streams["psm1_tip_m"] = bad.streams["psm1_tip_m"][:5]
    with pytest.raises(SurgkitError, match="rows"):
        write_file(tmp_path / "b.h5", [_episode(), bad], "test")
    assert not (tmp_path / "b.h5").exists()
    assert [x.name for x in tmp_path.iterdir()] == ["a.h5"]


def test_not_a_surgkit_file(tmp_path):
    p = tmp_path / "x.h5"
    with h5py.File(p, "w") as h:
        h["a"] = 1
    with pytest.raises(SurgkitError, match="not a surgkit file"):
        open_file(p)
    (tmp_path / "y.h5").write_bytes(b"garbage")
    with pytest.raises(SurgkitError, match="HDF5"):
        open_file(tmp_path / "y.h5")


def _worker_read(ds, q):
    q.put(float(np.asarray(ds[3][0]).sum()))


def test_window_dataset_fork_safe(tmp_path):
    p = write_file(tmp_path / "a.h5", [_episode()], "test")
    ds = WindowDataset(p, ["ep0"], ["psm1_tip_m"], window=5, label="gesture_right")
    assert len(ds) == 16
    assert ds.file._h5 is None  # nothing open before fork
    w, y = ds[0]
    assert w.shape == (5, 3) and y == 0
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    pr = ctx.Process(target=_worker_read, args=(ds, q))
    pr.start()
    pr.join(30)
    assert abs(q.get(timeout=5) - float(ds[3][0].sum())) < 1e-6
