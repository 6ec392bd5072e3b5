"""Version-1 files read through the same SurgFile methods, and `surgkit data upgrade` converts them."""
from __future__ import annotations

import h5py
import numpy as np
import pytest
from conftest import run_cli
from v1files import to_v1

from surgkit.data import Annotations, Episode, ImageStream, SurgFile, write_file
from surgkit.data.validate import validate_file

SIZES = [(12, 16), (9, 16), (12, 11)]


def _v1_file(tmp_path):
    rng = np.random.default_rng(3)
    rgbs = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in SIZES]
    depth = [rng.uniform(0.01, 0.3, (h, w)).astype(np.float32) for h, w in SIZES]
    depth[0][0, 0] = 0.0  # "no depth" survives
    ep = Episode(id="ep", time_s=np.arange(10) / 10.0,
                 streams={"psm1_tip_m": rng.normal(size=(10, 3))},
                 stream_attrs={"psm1_tip_m": {"unit": "m", "columns": ["x", "y", "z"]}},
                 attrs={"user": "1", "trial": "1", "source_file": "x", "rate_hz": 10.0},
                 images={"left": ImageStream(rgb=rgbs, depth_m=depth, frame_index=np.array([0, 4, 9]),
                                             time_s=np.array([0.0, 0.4, 0.9]), files=["a.png", "b.png", "c.png"],
                                             attrs={"color": "RGB"})},
                 annotations=Annotations(camera="left", boxes_xyxy_px=np.array([[1, 1, 5, 5]]),
                                         boxes_frame=np.array([2]), boxes_class=np.array([0]), class_names=["tool"]))
    p = write_file(tmp_path / "v1.h5", [ep], "test", splits={"train": ["ep"]})
    images = to_v1(p)[("ep", "left")]
    with h5py.File(p) as h:
        assert h.attrs["format_version"] == 1 and h["episodes/ep/images/left/rgb"].shape == (3, 12, 16, 3)
    return p, images, depth


def test_v1_reads_through_surgfile(tmp_path):
    p, images, depth = _v1_file(tmp_path)
    f = SurgFile(p)
    assert f.format_version == 1 and f.cameras("ep") == ["left"] and f.camera_kind("ep", "left") == "dense"
    assert f.n_images("ep", "left") == 3 and f.image_sizes("ep", "left").tolist() == [list(s) for s in SIZES]
    for i in range(3):
        np.testing.assert_array_equal(f.image("ep", "left", i), images[i])  # cropped to size_hw
        d = f.depth("ep", "left", i)
        assert d.shape == SIZES[i]
        np.testing.assert_allclose(d, depth[i], atol=0.5e-4)  # v1 here was made from 0.1 mm PNGs
    assert f.camera_geometry("ep", "left") is None
    assert f.annotations("ep").boxes_frame.tolist() == [2]
    ep = f.load_episode("ep")
    np.testing.assert_array_equal(ep.images["left"].rgb[1], images[1])


def test_upgrade(tmp_path):
    p, images, _ = _v1_file(tmp_path)
    out = tmp_path / "v2.h5"
    code, stdout, stderr = run_cli("data", "upgrade", p, "-o", out)
    assert code == 0, stderr
    assert "3 images" in stdout
    f, old = SurgFile(out), SurgFile(p)
    assert f.format_version == 2 and f.camera_kind("ep", "left") == "stills"
    for i in range(3):
        np.testing.assert_array_equal(f.image("ep", "left", i), images[i])  # lossless
        assert f.image_bytes("ep", "left", i)[1] == "png"
        np.testing.assert_allclose(f.depth("ep", "left", i), old.depth("ep", "left", i), atol=0.5e-4)
    assert f.depth("ep", "left", 0)[0, 0] == 0.0
    np.testing.assert_array_equal(f.stream("ep", "psm1_tip_m"), old.stream("ep", "psm1_tip_m"))
    ig = f.camera_group("ep", "left")
    assert ig["frame_index"][()].tolist() == [0, 4, 9] and ig.attrs["layout"] == "native"
    assert [x.decode() for x in ig["files"][()]] == ["a.png", "b.png", "c.png"]
    assert f.split("train") == ["ep"] and f.annotations("ep").class_names == ["tool"]
    assert validate_file(out).ok
    # refuses to overwrite, and refuses a file that is already version 2
    code, _, stderr = run_cli("data", "upgrade", p, "-o", out)
    assert code == 2 and "--force" in stderr
    assert run_cli("data", "upgrade", p, "-o", out, "--force")[0] == 0
    code, _, stderr = run_cli("data", "upgrade", out, "-o", tmp_path / "v3.h5")
    assert code == 2 and "already format version 2" in stderr and not (tmp_path / "v3.h5").exists()


def test_upgrade_refuses_depth_beyond_16_bits(tmp_path):
    p, _, _ = _v1_file(tmp_path)
    with h5py.File(p, "r+") as h:
        h["episodes/ep/images/left/depth_m"][1, 2, 3] = 7.0  # > 6.5535 m
    code, _, stderr = run_cli("data", "upgrade", p, "-o", tmp_path / "o.h5")
    assert code == 2 and "7 m" in stderr and "images/left[1]" in stderr and "pixel (2, 3)" in stderr
    assert not (tmp_path / "o.h5").exists() and not list(tmp_path.glob(".o.h5.*"))


def test_camera_geometry_from_fovy_projects_like_mujoco():
    from surgkit.core.geometry import CameraModel
    from surgkit.data.camera_model import CameraGeometry, box_centre_px

    g = CameraGeometry.from_fovy(60.0, 640, 480)
    # the camera simulator's pinhole counts pixel edges (its centre is W / 2); K counts pixel centres
    ref = CameraModel(640, 480, 60.0)
    np.testing.assert_allclose(g.K[:2, :2], ref.K[:2, :2])
    assert (g.cx, g.cy) == (319.5, 239.5)
    assert g.fy == pytest.approx(240.0 / np.tan(np.radians(30.0)))
    pts = np.array([[0.01, -0.02, 0.1], [0.0, 0.0, 0.5]])
    uv = g.project(pts)
    uv_ref, _ = ref.project(pts, np.zeros(3), np.eye(3))
    np.testing.assert_allclose(uv, uv_ref - 0.5)
    np.testing.assert_allclose(g.backproject(uv[:, 0], uv[:, 1], pts[:, 2]), pts, atol=1e-12)
    # a box around pixel (row 10, column 20) alone, in COCO's edges, is centred on that pixel in K's terms
    np.testing.assert_allclose(box_centre_px(np.array([20.0, 10.0, 21.0, 11.0])), [20.0, 10.0])


def test_camera_geometry_distortion_matches_opencv():
    import cv2

    from surgkit.data.camera_model import CameraGeometry

    K = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])
    dist = np.array([-0.2, 0.05, 0.001, -0.002, 0.01])
    g = CameraGeometry(640, 480, K, dist)
    pts = np.array([[0.02, -0.03, 0.2], [-0.05, 0.04, 0.3]])
    ref = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)
    np.testing.assert_allclose(g.project(pts), ref, atol=1e-9)
    np.testing.assert_allclose(g.backproject(ref[:, 0], ref[:, 1], pts[:, 2]), pts, atol=1e-6)
    assert g.problems() == []
    assert CameraGeometry(640, 480, [[500, 0, 700], [0, 500, 240], [0, 0, 1]]).problems()[0][0] == "K"


def test_upgrade_a_merge_of_both_versions(tmp_path):
    p1, images, _ = _v1_file(tmp_path)
    rng = np.random.default_rng(9)
    v2 = write_file(tmp_path / "v2in.h5", [Episode(
        id="new", time_s=np.arange(3) / 10.0, attrs={"user": "2", "trial": "1", "source_file": "y", "rate_hz": 10.0},
        images={"left": ImageStream(rgb=rng.integers(0, 256, (1, 5, 6, 3), dtype=np.uint8))})], "test")
    merged = tmp_path / "m.h5"
    assert run_cli("data", "merge", p1, v2, "-o", merged)[0] == 0
    f = SurgFile(merged)
    assert f.camera_kind("ep", "left") == "dense" and f.camera_kind("new", "left") == "stills"
    np.testing.assert_array_equal(f.image("ep", "left", 2), images[2])  # read by layout, not by version
    out = tmp_path / "m2.h5"
    assert run_cli("data", "upgrade", merged, "-o", out)[0] == 0
    g = SurgFile(out)
    assert g.camera_kind("ep", "left") == "stills" and g.camera_kind("new", "left") == "stills"
    np.testing.assert_array_equal(g.image("ep", "left", 2), images[2])
    assert g.image_bytes("new", "left", 0) == f.image_bytes("new", "left", 0)
