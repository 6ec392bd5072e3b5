"""surgkit data preview: stills and clips, with video or a synthetic view, and bad input."""
import hashlib

import numpy as np
import pytest
from conftest import run_cli
from test_video import H, W, make_h5, make_video

cv2 = pytest.importorskip("cv2")


@pytest.fixture()
def with_video(tmp_path):
    h5p = make_h5(tmp_path / "k.h5")
    assert run_cli("ingest", "video", make_video(tmp_path / "v.avi", n=40), "--into", h5p, "--episode", "ep1")[0] == 0
    return h5p


def read_clip(path):
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    return frames


def test_still_shows_the_video_with_an_overlay(with_video, tmp_path):
    out = tmp_path / "p.png"
    code, msg, err = run_cli("data", "preview", with_video, "--episode", "ep1", "-o", out, "--frame", "7")
    assert code == 0, err
    img = cv2.imread(str(out))
    assert img.shape == (480, 640, 3)  # small videos are scaled up so the overlay stays legible
    # the middle band of the picture is the video frame: its red bar spans columns 7..10 of 64 (x10)
    mid = img[200:260]
    red = np.clip(mid[..., 2].astype(float) - mid[..., 0].astype(float), 0, None).mean(0)
    assert 65 <= int(np.argmax(red)) <= 115
    # white overlay text in the top band; the video itself has no white pixels
    white = img.min(-1) > 200
    assert white[:45].sum() > 50 and white[150:300, :400].sum() == 0
    # the inset plot (bottom right) shows the psm1 tip as a red dot and psm2 as a blue one
    inset = img[270:465, 440:640].astype(int)
    assert ((inset[..., 2] - inset[..., 0]) > 100).sum() > 10
    assert ((inset[..., 0] - inset[..., 2]) > 100).sum() > 10
    assert "gesture" in msg and "left" in msg


def test_overlay_text_changes_with_the_label(with_video, tmp_path):
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    # rows 5 and 15 carry G1 and G2; rows 35+ have no kinematics
    assert run_cli("data", "preview", with_video, "--episode", "ep1", "-o", a, "--frame", "5")[0] == 0
    assert run_cli("data", "preview", with_video, "--episode", "ep1", "-o", b, "--frame", "35")[0] == 0
    ia, ib = cv2.imread(str(a)), cv2.imread(str(b))
    assert not np.array_equal(ia[:45], ib[:45])


def test_clip_of_video_episode(with_video, tmp_path):
    out = tmp_path / "p.mp4"
    code, msg, err = run_cli("data", "preview", with_video, "--episode", "ep1", "-o", out, "--frame", "10",
                             "--seconds", "0.5")
    assert code == 0, err
    frames = read_clip(out)
    assert len(frames) == 15 and frames[0].shape == (480, 640, 3)
    code, _, err = run_cli("data", "preview", with_video, "--episode", "ep1", "-o", out, "--force")
    assert code == 0 and len(read_clip(out)) == 40


def test_synthetic_view_without_video(tmp_path):
    h5p = make_h5(tmp_path / "k.h5", n=60)
    png, mp4 = tmp_path / "s.png", tmp_path / "s.mp4"
    code, msg, err = run_cli("data", "preview", h5p, "--episode", "ep1", "-o", png)
    assert code == 0 and "synthetic" in msg, err
    img = cv2.imread(str(png))
    assert img.shape == (480, 640, 3)
    # tool-tip paths are drawn in colour on a dark canvas
    assert (img[60:440, :, 2].astype(int) - img[60:440, :, 0] > 80).any()  # red psm1
    assert (img[60:440, :, 0].astype(int) - img[60:440, :, 2] > 80).any()  # blue psm2
    code, msg, err = run_cli("data", "preview", h5p, "--episode", "ep1", "-o", mp4, "--seconds", "1")
    assert code == 0, err
    assert len(read_clip(mp4)) == 30


def test_bad_input(with_video, tmp_path):
    before = hashlib.sha256(with_video.read_bytes()).hexdigest()
    existing = tmp_path / "old.png"
    existing.write_bytes(b"keep me")
    cases = {
        "missing episode": (["--episode", "nope", "-o", tmp_path / "x.png"], "no episode"),
        "bad suffix": (["--episode", "ep1", "-o", tmp_path / "x.gif"], ".png"),
        "frame out of range": (["--episode", "ep1", "-o", tmp_path / "x.png", "--frame", "40"], "outside"),
        "unknown camera": (["--episode", "ep1", "-o", tmp_path / "x.png", "--camera", "top"], "no camera"),
        "no overwrite": (["--episode", "ep1", "-o", existing], "--force"),
        "bad seconds": (["--episode", "ep1", "-o", tmp_path / "x.mp4", "--seconds", "0"], "--seconds"),
    }
    for name, (args, needle) in cases.items():
        code, _, err = run_cli("data", "preview", with_video, *args)
        assert code == 2 and err.startswith("error: ") and needle in err, (name, err)
        assert len(err.strip().splitlines()) == 1, name
    code, _, err = run_cli("data", "preview", tmp_path / "nofile.h5", "--episode", "ep1", "-o", tmp_path / "y.png")
    assert code == 2 and "no such file" in err
    assert existing.read_bytes() == b"keep me"
    assert hashlib.sha256(with_video.read_bytes()).hexdigest() == before
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == ["k.h5", "old.png", "v.avi"]  # nothing half-written, no temp files


def test_ecm_is_drawn_and_bare_video_works(tmp_path):
    h5p = make_h5(tmp_path / "k.h5", ecm=True)
    png = tmp_path / "e.png"
    assert run_cli("data", "preview", h5p, "--episode", "ep1", "-o", png, "--frame", "3")[0] == 0
    img = cv2.imread(str(png)).astype(int)
    green = (img[..., 1] - img[..., 0] > 80) & (img[..., 1] - img[..., 2] > 80)
    assert green[60:440].sum() > 10  # the ECM marker (no gesture colour is drawn there)
    # an episode with video but no labels and no tip streams still previews
    from surgkit.data import Episode, write_file

    bare = write_file(tmp_path / "b.h5", [Episode(id="e", time_s=np.arange(30) / 30.0,
                                                   attrs={"rate_hz": 30.0, "source_file": "x"})], "test")
    assert run_cli("ingest", "video", make_video(tmp_path / "v.avi"), "--into", bare, "--episode", "e")[0] == 0
    code, msg, err = run_cli("data", "preview", bare, "--episode", "e", "-o", tmp_path / "b.png")
    assert code == 0, err
    assert cv2.imread(str(tmp_path / "b.png")).shape == (480, 640, 3)
    # without video and without tips there is nothing to show: a clear error
    empty = write_file(tmp_path / "n.h5", [Episode(id="e", time_s=np.arange(5) / 30.0)], "test")
    code, _, err = run_cli("data", "preview", empty, "--episode", "e", "-o", tmp_path / "n.png")
    assert code == 2 and "neither video nor tip streams" in err
