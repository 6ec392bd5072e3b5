"""surgkit data frames: decoded frames as lossless PNG, named by index, default camera, bad input."""
import json

import h5py
import numpy as np
import pytest
from conftest import run_cli

from test_video import make_h5
from test_video_store import direct_decode, write_av
from surgkit.data.video_store import store_video

cv2 = pytest.importorskip("cv2")


def two_cameras(tmp_path):
    a = write_av(tmp_path / "a.avi", n=30, gop=7)
    b = write_av(tmp_path / "b.avi", n=20, first=9)
    h5p = make_h5(tmp_path / "v.h5", eid="ep")
    with h5py.File(h5p, "r+") as f:
        ep = f["episodes/ep"]
        store_video(ep, "right", a)  # stored first: the default camera
        store_video(ep, "left", b)
    return h5p, a, b


def test_frames_are_the_decoded_pixels_named_by_index(tmp_path):
    h5p, a, b = two_cameras(tmp_path)
    ref = direct_decode(a)
    out = tmp_path / "png"
    code, msg, err = run_cli("data", "frames", h5p, "--episode", "ep", "--index", "29,0,13,-1", "-o", out,
                             "--json-out", "-")
    assert code == 0, err
    r = json.loads(msg)
    assert r["camera"] == "right" and r["kind"] == "video" and r["frames"] == [0, 13, 29]
    assert sorted(p.name for p in out.iterdir()) == ["000000.png", "000013.png", "000029.png"]
    for i in (0, 13, 29):
        png = cv2.imread(str(out / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)[..., ::-1]  # lossless, BGR on disk
        assert np.array_equal(png, ref[i]), i


def test_camera_option_ranges_and_force(tmp_path):
    h5p, a, b = two_cameras(tmp_path)
    ref = direct_decode(b)
    out = tmp_path / "png"
    code, _, err = run_cli("data", "frames", h5p, "--episode", "ep", "--camera", "left", "--index", "15:20:2",
                           "-o", out)
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == ["000015.png", "000017.png", "000019.png"]
    assert np.array_equal(cv2.imread(str(out / "000017.png"))[..., ::-1], ref[17])
    before = (out / "000017.png").read_bytes()
    code, _, err = run_cli("data", "frames", h5p, "--episode", "ep", "--camera", "left", "--index", "17",
                           "-o", out)
    assert code == 2 and "--force" in err and (out / "000017.png").read_bytes() == before
    code, _, err = run_cli("data", "frames", h5p, "--episode", "ep", "--camera", "left", "--index", "17",
                           "-o", out, "--force")
    assert code == 0, err


@pytest.mark.parametrize("args,needle", [(("--index", "30"), "out of range"), (("--index", "a,b"), "integers"),
                                         (("--index", "1", "--camera", "top"), "no camera 'top'"),
                                         (("--index", "1", "--episode", "zz"), "no episode 'zz'")])
def test_bad_input_is_one_line_exit_2(tmp_path, args, needle):
    h5p, _, _ = two_cameras(tmp_path)
    argv = ["data", "frames", h5p, "-o", tmp_path / "png", *args]
    if "--episode" not in args:
        argv += ["--episode", "ep"]
    code, _, err = run_cli(*argv)
    assert code == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "png").exists() or not any((tmp_path / "png").iterdir())
