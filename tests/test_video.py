"""Video ingest: the encoded stream into images/<camera>, the alignment rule, and bad input."""
import hashlib
import json

import h5py
import numpy as np
import pytest
from conftest import run_cli

from surgkit.data import Episode, write_file
from surgkit.data.readers.video import align_frames, alignment_summary, frame_times, jigsaws_video_files
from surgkit.data.video_store import VideoReader
from surgkit.core.errors import SurgkitError

cv2 = pytest.importorskip("cv2")

W, H = 64, 48


def make_video(path, n=40, fps=30.0, fourcc="MJPG", size=(W, H), first=0):
    """Frame i is dark with a bright red bar starting at column (first + i) so frames can be told apart."""
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, size)
    assert wr.isOpened()
    for i in range(n):
        f = np.full((size[1], size[0], 3), 20, np.uint8)
        c = (first + i) % (size[0] - 4)
        f[:, c:c + 4] = (0, 0, 255)  # BGR red
        wr.write(f)
    wr.release()
    return path


def make_h5(path, n=30, rate=30.0, eid="ep1", ecm=False):
    t = np.arange(n) / rate
    p1 = np.stack([np.sin(t), np.cos(t), 0.1 * t], 1) * 0.02
    streams = {"psm1_tip_m": p1, "psm2_tip_m": p1 + 0.03}
    if ecm:
        streams["ecm_tip_m"] = np.tile([0.015, -0.03, 0.05], (n, 1))
    ep = Episode(id=eid, time_s=t, streams=streams,
                 stream_attrs={"psm1_tip_m": {"unit": "m", "columns": ["x", "y", "z"]},
                               "psm2_tip_m": {"unit": "m", "columns": ["x", "y", "z"]}},
                 labels={"gesture": (np.arange(n) // 10).astype(np.int16)},
                 label_names={"gesture": ["G1", "G2", "G3"]},
                 attrs={"user": "A", "trial": "1", "source_file": "synthetic", "rate_hz": rate, "frame": "scene"})
    return write_file(path, [ep], "test")


def digest(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


def bar_column(rgb):
    """Column where the red bar starts (red channel high, blue low: checks RGB order too)."""
    red = np.clip(rgb[..., 0].astype(float) - rgb[..., 2].astype(float), 0, None).mean(0)
    assert red.max() > 100  # red is in channel 0, so frames are stored RGB
    centre = float((red * np.arange(len(red))).sum() / red.sum())
    return int(round(centre - 1.5))  # the bar is 4 px wide; JPEG chroma blur is symmetric


def test_alignment_rule_hand_worked():
    kin = np.array([0.0, 0.1, 0.2, 0.3])  # 10 Hz: half a period is 0.05 s
    ft = np.array([0.0, 0.04, 0.06, 0.31, 0.349, 0.36, -0.04, -0.06])
    assert align_frames(ft, kin).tolist() == [0, 0, 1, 3, 3, -1, 0, -1]
    assert np.allclose(frame_times(3, 20.0, 1.0, 0.5), [1.5, 1.55, 1.6])
    # JIGSAWS D001 left: 2,816 frames vs 2,800 rows, both 30 Hz -> 16 frames overhang
    s = alignment_summary(2816, 30.0, np.arange(2800) / 30.0, 0.0)
    assert s["mismatch_frames"] == 16 and s["mismatch_s"] == pytest.approx(16 / 30)
    assert s["kinematics_rows"] == 2800


def test_ingest_video_streams_frames_and_alignment(tmp_path):
    h5p = make_h5(tmp_path / "k.h5")
    vid = make_video(tmp_path / "v.avi", n=40)
    code, out, err = run_cli("ingest", "video", vid, "--into", h5p, "--episode", "ep1", "--camera", "left")
    assert code == 0, err
    assert "40 frames" in out and err == ""  # 10 frames of overhang are below the 1 s default tolerance
    with h5py.File(h5p) as f:
        ig = f["episodes/ep1/images/left"]
        # the AVI's bytes, not decoded frames
        assert "rgb" not in ig and ig["video"][()].tobytes() == vid.read_bytes()
        assert ig.attrs["kind"] == "video" and ig.attrs["stored_as"] == "source" and ig["video_pts"].shape == (40,)
        r = VideoReader(ig)
        assert r.n == 40 and r.frame(0).shape == (H, W, 3) and r.frame(0).dtype == np.uint8
        assert [bar_column(r.frame(i)) for i in (39, 0, 7)] == [39, 0, 7]
        assert ig["frame_index"][()].tolist() == list(range(30)) + [-1] * 10
        assert np.allclose(ig["time_s"][()], np.arange(40) / 30.0)
        assert ig["size_hw"][()].tolist() == [[H, W]] * 40
        a = dict(ig.attrs)
        assert a["video_frames"] == 40 and a["kinematics_rows"] == 30 and a["mismatch_frames"] == 10
        assert a["align_offset_s"] == 0.0 and a["video_frames_without_kinematics"] == 10
        assert "nearest kinematics row" in a["align_rule"] and not a["mismatch_warning"]
        assert "kinematics" not in f["episodes/ep1"]  # kinematics untouched
        assert f["episodes/ep1/streams/psm1_tip_m"].shape == (30, 3)


def test_stride_size_offset_and_warning(tmp_path):
    h5p = make_h5(tmp_path / "k.h5")
    vid = make_video(tmp_path / "v.avi", n=40)
    code, out, err = run_cli("ingest", "video", vid, "--into", h5p, "--episode", "ep1", "--camera", "right",
                             "--stride", "3", "--size", "32x24", "--offset", "0.2", "--max-mismatch", "0.1",
                             "--json-out", "-")
    assert code == 0, err
    s = json.loads(out)
    assert s["stored_frames"] == 14 and s["stored_size_hw"] == [24, 32] and s["video_frames"] == 40
    # 0.2 s offset + 40/30 s of video overhang 1.0 s of kinematics by 16 frames
    assert s["mismatch_frames"] == 16 and s["mismatch_warning"]
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning:") and "--max-mismatch" in lines[0]
    with h5py.File(h5p) as f:
        ig = f["episodes/ep1/images/right"]
        # --stride / --size change the frames, so the video is re-encoded (h264 by default)
        assert ig.attrs["reencoded"] and ig.attrs["codec"] == "h264" and s["stored_as"] == "reencode"
        assert VideoReader(ig).n == 14 and VideoReader(ig).frame(13).shape == (24, 32, 3)
        assert ig["size_hw"][()].tolist() == [[24, 32]] * 14
        src = np.arange(0, 40, 3)
        assert np.allclose(ig["time_s"][()], 0.2 + src / 30.0)
        # frame i sits at row i + 6 (0.2 s = 6 rows); rows stop at 29
        assert ig["frame_index"][()].tolist() == [i + 6 if i + 6 < 30 else -1 for i in src]


def test_several_files_are_one_recording(tmp_path):
    h5p = make_h5(tmp_path / "k.h5", n=60)
    a = make_video(tmp_path / "a.avi", n=20)
    b = make_video(tmp_path / "b.avi", n=25, first=20)
    code, out, err = run_cli("ingest", "video", a, b, "--into", h5p, "--episode", "ep1", "--stride", "2")
    assert code == 0, err
    with h5py.File(h5p) as f:
        ig = f["episodes/ep1/images/left"]
        src = np.arange(0, 45, 2)  # stride runs across the file boundary
        assert ig["video_pts"].shape[0] == len(src) and ig.attrs["stored_as"] == "reencode"
        assert np.allclose(ig["time_s"][()], src / 30.0)
        assert ig["frame_index"][()].tolist() == src.tolist()
        assert bar_column(VideoReader(ig).frame(11)) == 22  # source frame 22 = frame 2 of the second file
        assert json.loads(ig.attrs["video_file_frames"]) == [20, 25]


def test_force_replaces_a_camera(tmp_path):
    h5p = make_h5(tmp_path / "k.h5")
    vid = make_video(tmp_path / "v.avi", n=40)
    assert run_cli("ingest", "video", vid, "--into", h5p, "--episode", "ep1")[0] == 0
    before = digest(h5p)
    code, _, err = run_cli("ingest", "video", vid, "--into", h5p, "--episode", "ep1")
    assert code == 2 and "--force" in err and digest(h5p) == before
    code, _, err = run_cli("ingest", "video", vid, "--into", h5p, "--episode", "ep1", "--stride", "4", "--force")
    assert code == 0, err
    with h5py.File(h5p) as f:
        assert f["episodes/ep1/images/left/video_pts"].shape[0] == 10


def _bad_videos(tmp_path):
    good = make_video(tmp_path / "good.avi", n=40)
    text = tmp_path / "notes.avi"
    text.write_text("this is not a video\n" * 20)
    data = good.read_bytes()
    trunc = tmp_path / "trunc.avi"
    trunc.write_bytes(data[: len(data) // 2])
    empty = make_video(tmp_path / "empty.avi", n=0)
    mp4 = make_video(tmp_path / "clip.mp4", n=40, fourcc="mp4v")
    trunc_mp4 = tmp_path / "trunc.mp4"
    trunc_mp4.write_bytes(mp4.read_bytes()[:2000])
    return {"not a video": [text], "truncated avi": [trunc], "zero frames": [empty],
            "truncated mp4": [trunc_mp4], "missing file": [tmp_path / "nope.avi"],
            # a good segment then a bad one: fails only after frames were already written
            "bad second segment": [good, trunc]}


def test_bad_input_one_line_exit_2_file_unchanged(tmp_path):
    h5p = make_h5(tmp_path / "k.h5")
    assert run_cli("ingest", "video", make_video(tmp_path / "first.avi"), "--into", h5p, "--episode", "ep1")[0] == 0
    before = digest(h5p)
    cases = {k: ("--camera", "right", *v) for k, v in _bad_videos(tmp_path).items()}
    cases["missing episode"] = ("--episode", "nope", tmp_path / "good.avi")
    cases["bad size"] = ("--size", "64by48", tmp_path / "good.avi")
    for name, args in cases.items():
        argv = ["ingest", "video", *args[2:], "--into", h5p, *args[:2]]
        if "--episode" not in argv:
            argv += ["--episode", "ep1"]
        code, out, err = run_cli(*argv)
        assert code == 2, (name, err)
        assert len(err.strip().splitlines()) == 1 and err.startswith("error: "), (name, err)
        assert "Traceback" not in err
        assert digest(h5p) == before, name
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # no temp files left


def test_error_messages_name_the_problem(tmp_path):
    h5p = make_h5(tmp_path / "k.h5")
    bad = _bad_videos(tmp_path)
    expect = {"not a video": "not a readable video", "truncated avi": "truncated",
              "zero frames": "zero decodable frames", "missing file": "no such video file"}
    for name, needle in expect.items():
        code, _, err = run_cli("ingest", "video", *bad[name], "--into", h5p, "--episode", "ep1")
        assert code == 2 and needle in err and str(bad[name][0]) in err, (name, err)
    code, _, err = run_cli("ingest", "video", bad["bad second segment"][0], "--into", h5p, "--episode", "zz")
    assert code == 2 and "no episode 'zz'" in err and str(h5p) in err


def test_jigsaws_video_names(tmp_path):
    make_video(tmp_path / "Suturing_B001_capture1.avi", n=3)
    make_video(tmp_path / "Suturing_B001_capture2.avi", n=3)
    found = jigsaws_video_files(tmp_path, "Suturing_B001")
    assert {k: v.name for k, v in found.items()} == {"left": "Suturing_B001_capture1.avi",
                                                     "right": "Suturing_B001_capture2.avi"}
    assert jigsaws_video_files(tmp_path, "Suturing_C001") == {}
    with pytest.raises(SurgkitError, match="does not exist"):
        jigsaws_video_files(tmp_path / "nope", "Suturing_B001")


@pytest.mark.realdata
def test_real_jigsaws_d001_alignment(realdata, tmp_path):
    vdir = realdata / "jigsaws" / "Suturing" / "video"
    kin = realdata / "jigsaws" / "Suturing" / "kinematics" / "AllGestures" / "Suturing_D001.txt"
    rows = sum(1 for line in kin.read_text().splitlines() if line.strip())
    # the episode's clock is what matters for alignment: 30 Hz rows like the reader writes
    h5p = make_h5(tmp_path / "d001.h5", n=rows, eid="Suturing_D001")
    # the right capture only: make reproduce-video does both
    for cam, k, frames in (("right", 2, 2813),):
        code, out, err = run_cli("ingest", "video", vdir / f"Suturing_D001_capture{k}.avi", "--into", h5p,
                                 "--episode", "Suturing_D001", "--camera", cam, "--json-out", "-")
        assert code == 0, err
        s = json.loads(out)
        assert s["video_frames"] == frames and s["kinematics_rows"] == 2800
        assert s["mismatch_frames"] == frames - 2800 and s["video_frames_without_kinematics"] == frames - 2800
        assert s["video_bytes"] == s["source_bytes"] == 1728334 and s["stored_as"] == "source"
    with h5py.File(h5p) as f:
        fi = f["episodes/Suturing_D001/images/right/frame_index"][()]
        assert fi[:2800].tolist() == list(range(2800)) and (fi[2800:] == -1).all()


def test_level_and_threads_leave_the_source_bytes(tmp_path):
    from surgkit.data.readers.video import add_video

    vid = make_video(tmp_path / "v.avi", n=13)
    for i, (level, threads) in enumerate([(1, 1), (0, 3), (6, 2)]):
        h5p = make_h5(tmp_path / f"k{i}.h5")
        s = add_video(h5p, "ep1", [vid], level=level, threads=threads, warn=None)
        assert s["video_bytes"] == s["source_bytes"] == vid.stat().st_size
        with h5py.File(h5p) as f:
            assert f["episodes/ep1/images/left/video"][()].tobytes() == vid.read_bytes()


def test_reencode_options_on_the_command_line(tmp_path):
    h5p = make_h5(tmp_path / "k.h5")
    vid = make_video(tmp_path / "v.avi", n=40)
    code, out, err = run_cli("ingest", "video", vid, "--into", h5p, "--episode", "ep1", "--reencode", "h264",
                             "--crf", "28", "--gop", "10", "--json-out", "-")
    assert code == 0, err
    s = json.loads(out)
    assert s["codec"] == "h264" and s["container"] == "matroska" and s["reencoded"] and s["stored_frames"] == 40
    with h5py.File(h5p) as f:
        ig = f["episodes/ep1/images/left"]
        assert json.loads(ig.attrs["encode_options"])["crf"] == 28 and ig["video_key"][()].sum() >= 4
        r = VideoReader(ig)
        seq = list(r)
        assert np.array_equal(r.frame(33), seq[33]) and np.array_equal(r.frame(5), seq[5])
    # lossy, yet each stored frame is nearest to its own source frame (so none is dropped or repeated)
    av = pytest.importorskip("av")
    with av.open(str(vid)) as c:
        src = np.stack([x.to_ndarray(format="rgb24") for x in c.decode(c.streams.video[0])]).astype(np.int16)
    assert all(int(np.abs(src - seq[i]).mean(axis=(1, 2, 3)).argmin()) == i for i in range(40))
    code, _, err = run_cli("ingest", "video", vid, "--into", h5p, "--episode", "ep1", "--camera", "x", "--crf", "20")
    assert code == 2 and "--reencode" in err and len(err.strip().splitlines()) == 1


def _fake_jigsaws(root, trials=("B001", "B002"), n=30):
    """A flat folder of 76-column kinematics files (identity rotations) like other_tasks/."""
    block = np.r_[np.zeros(3), np.eye(3).ravel(), np.zeros(7)]  # xyz, R, v, w, gripper
    root.mkdir()
    for k, tr in enumerate(trials):
        rows = np.tile(np.tile(block, 4), (n, 1))
        rows[:, 38:41] = np.linspace(0, 0.01, n)[:, None] * (k + 1)  # slave left xyz moves
        np.savetxt(root / f"Suturing_{tr}.txt", rows, fmt="%.6f")
    return root


def test_jigsaws_video_option(tmp_path):
    root = _fake_jigsaws(tmp_path / "jig")
    vdir = tmp_path / "video"
    vdir.mkdir()
    make_video(vdir / "Suturing_B001_capture1.avi", n=40)
    make_video(vdir / "Suturing_B001_capture2.avi", n=33)
    out = tmp_path / "j.h5"
    code, msg, err = run_cli("ingest", "jigsaws", root, "--video", vdir, "-o", out, "--json")
    assert code == 0, err
    s = json.loads(msg)
    v = {e["id"]: e.get("video") for e in s["episodes"]}
    assert v["Suturing_B002"] == {}
    assert v["Suturing_B001"]["left"]["mismatch_frames"] == 10 and v["Suturing_B001"]["right"]["video_frames"] == 33
    warn = [line for line in err.splitlines() if "capture1/2" in line]
    assert len(warn) == 1 and "1 of 2 trials" in warn[0] and "Suturing_B002" in warn[0]
    with h5py.File(out) as f:
        g = f["episodes/Suturing_B001/images"]
        assert VideoReader(g["left"]).n == 40 and VideoReader(g["right"]).n == 33
        assert g["left/video"][()].tobytes() == (vdir / "Suturing_B001_capture1.avi").read_bytes()
        assert v["Suturing_B001"]["right"]["video_bytes"] == (vdir / "Suturing_B001_capture2.avi").stat().st_size
        assert g["right/frame_index"][()].tolist() == list(range(30)) + [-1] * 3
        assert "images" not in f["episodes/Suturing_B002"] or len(f["episodes/Suturing_B002/images"]) == 0
    # a broken capture aborts the whole ingest and writes nothing
    (vdir / "Suturing_B001_capture2.avi").write_bytes((vdir / "Suturing_B001_capture1.avi").read_bytes()[:3000])
    code, _, err = run_cli("ingest", "jigsaws", root, "--video", vdir, "-o", tmp_path / "k.h5")
    assert code == 2 and "capture2" in err and not (tmp_path / "k.h5").exists()
    code, _, err = run_cli("ingest", "jigsaws", root, "--video", tmp_path / "nope", "-o", tmp_path / "k.h5")
    assert code == 2 and "--video" in err


def test_bench_video_writes_json_and_keeps_an_existing_one(tmp_path):
    vid = make_video(tmp_path / "v.avi", n=40)
    out = tmp_path / "b.json"
    code, o, err = run_cli("bench", "video", vid, "--json-out", out, "--clip-frac", "0.25")
    assert code == 0, err
    d = json.loads(out.read_text())
    assert d["frames"] == 40 and d["ingest_fps"] > 0 and d["bare_decode_fps"] > 0
    assert d["stored_as"] == "source" and d["video_bytes"] == d["source_bytes"] == vid.stat().st_size
    assert d["frames_bit_equal"] == d["frames_compared"] == 40 and d["all_frames_bit_equal"]
    assert d["random_frames_equal_sequential"] == d["random_frames_checked"] == 40  # --samples 200 > 40 frames
    ra = d["random_access_ms"]
    assert 0 < ra["median"] <= ra["p95"] and ra["n"] == 40 and d["sequential_decode_fps"] > 0
    assert d["opencv_vs_pyav_mad_mean"] <= 1.0 and d["opencv_frames_compared"] == 40
    assert 1.0 <= d["h5_vs_source_bytes"] < 2.0 and d["rss"]["full"]["peak_rss_mb"] > 0
    out.write_text("keep")
    code, o, err = run_cli("bench", "video", vid, "--json-out", out)
    assert code == 2 and "--force" in err and out.read_text() == "keep"
    code, o, err = run_cli("bench", "video", vid, "--json-out", out, "--clip-frac", "0.25", "--force",
                           "--no-rss", "--samples", "5", "--reencode", "h264", "--gop", "8")
    assert code == 0, err
    d = json.loads(out.read_text())
    assert d["frames"] == 40 and d["rss"] == {} and d["random_access_ms"]["n"] == 5 and d["codec"] == "h264"
    assert d["random_frames_equal_sequential"] == 5 and d["frames_bit_equal"] < 40  # lossy re-encode
