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


def test_image_writer_streams_encodings_depth_and_geometry(tmp_path):
    import cv2

    from surgkit.data.camera_model import CameraGeometry
    from surgkit.data.format import FileWriter
    from surgkit.data.image_codec import encode_image
    from surgkit.data.image_store import ImageWriter

    rng = np.random.default_rng(1)
    a = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    b = rng.integers(0, 256, (11, 7, 3), dtype=np.uint8)
    jpeg = cv2.imencode(".jpg", a[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()
    depth = np.full((20, 30), 0.123456, np.float32)
    depth[0, 0] = 0.0
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.3]
    geom = CameraGeometry.from_fovy(45.0, 30, 20, T_frame_camera=T, frame="psm_base")
    with FileWriter(tmp_path / "w.h5", "test") as w:
        g = w.add_episode(Episode(id="e", time_s=np.arange(3) / 10.0,
                                  attrs={"user": "", "trial": "", "source_file": "x", "rate_hz": 10.0}))
        iw = ImageWriter(g, "cam", encoding="jpeg", quality=70, geometry=geom, chunk=2)
        iw.add(rgb=a, depth_m=depth, frame_index=0)                 # encoded as JPEG q70
        iw.add(data=jpeg, depth_m=depth, frame_index=1)              # stored as given
        iw.add(data=encode_image(b), depth_m=np.zeros((11, 7)), frame_index=2)  # PNG bytes
        iw.finish()
    f = SurgFile(tmp_path / "w.h5")
    assert f.image_sizes("e", "cam").tolist() == [[20, 30], [20, 30], [11, 7]]
    assert [f.image_bytes("e", "cam", i)[1] for i in range(3)] == ["jpeg", "jpeg", "png"]
    assert f.image_bytes("e", "cam", 1)[0] == jpeg
    ig = f.camera_group("e", "cam")
    assert ig["encoded"].shape == (3,) and ig.attrs["jpeg_quality"] == 70
    q70 = cv2.imencode(".jpg", a[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 70])[1].tobytes()
    assert f.image_bytes("e", "cam", 0)[0] == q70
    np.testing.assert_array_equal(f.image("e", "cam", 2), b)
    d = f.depth("e", "cam", 0)
    assert d.dtype == np.float32 and d[0, 0] == 0.0 and abs(float(d[1, 1]) - 0.1235) < 1e-7  # nearest 0.1 mm
    g2 = f.camera_geometry("e", "cam")
    np.testing.assert_allclose(g2.K, geom.K)
    np.testing.assert_allclose(g2.T_frame_camera, T)
    assert g2.frame == "psm_base" and g2.source == "mujoco fovy" and g2.depth_unit_m == 1e-4
    with pytest.raises(SurgkitError, match=r"outside \[0, 3\)"):
        f.image("e", "cam", 3)
    with pytest.raises(SurgkitError, match="no camera 'nope'"):
        f.n_images("e", "nope")


def test_depth_encoding_refuses_rather_than_clips():
    from surgkit.data.image_codec import decode_depth, encode_depth

    d = np.array([[0.0, 1e-6, 6.5535], [0.5, 0.00005, 0.00026]])
    back = decode_depth(encode_depth(d), 1e-4)
    np.testing.assert_allclose(back, [[0.0, 1e-4, 6.5535], [0.5, 1e-4, 3e-4]], rtol=1e-6)  # tiny > 0 stays > 0
    for bad, msg in ((6.5536, "above the 6.5535 m"), (np.nan, "non-finite"), (-0.1, "negative")):
        x = d.copy()
        x[1, 2] = bad
        with pytest.raises(SurgkitError, match=msg) as e:
            encode_depth(x, where="img.png")
        assert "img.png" in str(e.value) and "pixel (1, 2)" in str(e.value)


def test_write_images_crops_padded_arrays_to_size_hw(tmp_path):
    rgb = np.random.default_rng(2).integers(0, 256, (2, 9, 12, 3), dtype=np.uint8)
    ep = _episode()
    ep.images = {"main": ImageStream(rgb=rgb, size_hw=np.array([[9, 12], [5, 4]]), image_encoding="png")}
    f = SurgFile(write_file(tmp_path / "a.h5", [ep], "test"))
    np.testing.assert_array_equal(f.image("ep0", "main", 1), rgb[1, :5, :4])
    assert f.image_sizes("ep0", "main").tolist() == [[9, 12], [5, 4]]
    # an episode read back is written again with the same bytes (nothing re-encoded)
    f2 = SurgFile(write_file(tmp_path / "b.h5", [f.load_episode("ep0")], "test"))
    assert [f2.image_bytes("ep0", "main", i) for i in range(2)] == [f.image_bytes("ep0", "main", i) for i in range(2)]
