"""Encoded video in the file: stored bytes, frame-accurate random access, remux, re-encode, fork safety."""
import hashlib
import multiprocessing as mp

import h5py
import numpy as np
import pytest

from surgkit.core.errors import SurgkitError
from surgkit.data import video_store
from surgkit.data.video_store import VideoReader, store_video

av = pytest.importorskip("av")

W, H = 64, 48


def write_av(path, n=30, codec="mpeg4", fmt=None, gop=10, bframes=2, fps=30, first=0, size=(W, H)):
    """A noisy clip with a red bar at column 2*(first+i) (frames differ, B-frames and several GOPs)."""
    rng = np.random.default_rng(first)
    with av.open(str(path), "w", format=fmt) as c:
        s = c.add_stream(codec, rate=fps)
        s.width, s.height = size
        s.pix_fmt = "yuvj420p" if codec == "mjpeg" else "yuv420p"
        s.codec_context.gop_size = gop
        s.codec_context.max_b_frames = bframes
        for i in range(n):
            img = rng.integers(0, 60, (size[1], size[0], 3)).astype(np.uint8)
            c0 = (2 * (first + i)) % (size[0] - 4)
            img[:, c0:c0 + 4] = (255, 0, 0)
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


def direct_decode(path, fmt="rgb24"):
    """Every frame of ``path`` from a plain PyAV decode of the file on disk (the reference)."""
    with av.open(str(path)) as c:
        return [f.to_ndarray(format=fmt) for f in c.decode(c.streams.video[0])]


def episode(f, n=30, rate=30.0):
    ep = f.create_group("episodes/ep")
    ep["time_s"] = np.arange(n) / rate
    return ep


def store(tmp_path, src, name="v.h5", **kw):
    h5p = tmp_path / name
    with h5py.File(h5p, "w") as f:
        store_video(episode(f), "left", src, **kw)
    return h5p


def random_order(n, seed=0):
    """Every frame once, shuffled, then a descending sweep (each read must seek backwards)."""
    return list(np.random.default_rng(seed).permutation(n)) + list(range(n - 1, -1, -1))


@pytest.mark.parametrize("codec,fmt,suffix", [("mpeg4", None, "avi"), ("mpeg4", "mp4", "mp4"),
                                              ("mjpeg", None, "avi"), ("libx264", "matroska", "mkv")])
def test_source_bytes_kept_and_random_access_equals_sequential(tmp_path, codec, fmt, suffix):
    src = write_av(tmp_path / f"v.{suffix}", codec=codec, fmt=fmt, bframes=0 if codec == "mjpeg" else 2)
    ref = direct_decode(src)
    h5p = store(tmp_path, src)
    with h5py.File(h5p) as f:
        ig = f["episodes/ep/images/left"]
        assert ig["video"].dtype == np.uint8 and ig["video"][()].tobytes() == src.read_bytes()
        assert ig.attrs["kind"] == "video" and ig.attrs["stored_as"] == "source" and not ig.attrs["reencoded"]
        assert ig.attrs["sha256"] == hashlib.sha256(src.read_bytes()).hexdigest()
        assert "rgb" not in ig and ig["video_pts"].shape == (30,) and ig["video_key"][0]
        assert ig["size_hw"][()].tolist() == [[H, W]] * 30
        assert ig["frame_index"][()].tolist() == list(range(30))
        r = VideoReader(ig)
        assert r.n == 30
        seq = list(r)
        assert all(np.array_equal(a, b) for a, b in zip(seq, ref)) and len(seq) == 30
        for i in random_order(30):
            assert np.array_equal(VideoReader(ig).frame(i), ref[i]), i
        assert np.array_equal(r.frame(-1), ref[-1])
        with pytest.raises(SurgkitError, match="out of range"):
            r.frame(30)


def test_native_planes_bit_equal_and_pts_match_the_source(tmp_path):
    src = write_av(tmp_path / "v.avi", gop=7)
    with av.open(str(src)) as c:
        frames = list(c.decode(c.streams.video[0]))
        pts, key = [f.pts for f in frames], [f.key_frame for f in frames]
        native = [f.to_ndarray() for f in frames]
    with h5py.File(store(tmp_path, src)) as f:
        ig = f["episodes/ep/images/left"]
        assert ig["video_pts"][()].tolist() == pts and ig["video_key"][()].tolist() == key
        assert ig.attrs["keyframes"] == sum(key) >= 3
        r = VideoReader(ig)
        for i in random_order(30, seed=3):
            assert np.array_equal(r.frame(i, format=None), native[i])


def test_segments_remux_into_one_matroska(tmp_path):
    a = write_av(tmp_path / "a.avi", n=20)
    b = write_av(tmp_path / "b.avi", n=15, first=20)
    ref = direct_decode(a) + direct_decode(b)
    with h5py.File(tmp_path / "v.h5", "w") as f:
        ig = store_video(episode(f, n=40), "left", [a, b])
        assert ig.attrs["stored_as"] == "remux" and ig.attrs["container"] == "matroska"
        assert ig.attrs["source_file_frames"] == "[20, 15]" and ig["video_pts"].shape == (35,)
        r = VideoReader(ig)
        for i in random_order(35):
            assert np.array_equal(r.frame(i), ref[i]), i
        assert np.allclose(ig["time_s"][()], np.arange(35) / 30.0)


def test_segments_with_different_streams_need_a_reencode(tmp_path):
    a = write_av(tmp_path / "a.avi", n=10)
    b = write_av(tmp_path / "b.avi", n=10, size=(32, 24))
    with h5py.File(tmp_path / "v.h5", "w") as f:
        with pytest.raises(SurgkitError, match="--reencode"):
            store_video(episode(f), "left", [a, b])
        ig = store_video(episode(f.create_group("x")), "left", [a, b], reencode="h264", size_wh=(32, 24))
        assert ig.attrs["reencoded"] and VideoReader(ig).n == 20


def test_reencode_h264_states_codec_quality_and_is_frame_accurate(tmp_path):
    src = write_av(tmp_path / "v.avi", n=30)
    sizes = {}
    for crf in (10, 40):
        with h5py.File(tmp_path / f"c{crf}.h5", "w") as f:
            ig = store_video(episode(f), "left", src, reencode="h264", crf=crf, gop=8)
            opts = __import__("json").loads(ig.attrs["encode_options"])
            assert opts["encoder"] == "libx264" and opts["crf"] == crf and opts["gop"] == 8
            assert ig.attrs["codec"] == "h264" and ig.attrs["container"] == "matroska" and ig.attrs["reencoded"]
            sizes[crf] = ig["video"].shape[0]
            r = VideoReader(ig)
            seq = list(r)
            assert len(seq) == 30 and ig["video_key"][()].sum() >= 30 // 8
            for i in random_order(30):
                assert np.array_equal(r.frame(i), seq[i]), (crf, i)
            # lossy, but close to the source at a low crf
            if crf == 10:
                err = np.mean([np.abs(a.astype(int) - b).mean() for a, b in zip(seq, direct_decode(src))])
                assert err < 3
    assert sizes[40] < sizes[10]


def test_ffv1_is_lossless_in_yuv(tmp_path):
    src = write_av(tmp_path / "v.avi", n=12)
    with h5py.File(store(tmp_path, src, reencode="ffv1")) as f:
        r = VideoReader(f["episodes/ep/images/left"])
        native = direct_decode(src, fmt=None)
        assert all(np.array_equal(r.frame(i, format=None), native[i]) for i in (11, 0, 5, 6))


def test_stride_and_size_reencode_and_keep_the_source_clock(tmp_path):
    src = write_av(tmp_path / "v.avi", n=30)
    with h5py.File(store(tmp_path, src, stride=4, size_wh=(32, 24), offset_s=0.1)) as f:
        ig = f["episodes/ep/images/left"]
        assert ig.attrs["reencoded"] and ig.attrs["codec"] == "h264"
        assert ig["source_frame"][()].tolist() == list(range(0, 30, 4))
        assert np.allclose(ig["time_s"][()], 0.1 + np.arange(0, 30, 4) / 30.0)
        assert ig["frame_index"][()].tolist() == [i + 3 if i + 3 < 30 else -1 for i in range(0, 30, 4)]
        assert VideoReader(ig).frame(7).shape == (24, 32, 3)


def test_bad_options(tmp_path):
    src = write_av(tmp_path / "v.avi", n=5)
    with h5py.File(tmp_path / "v.h5", "w") as f:
        ep = episode(f)
        for kw, needle in (({"crf": 20}, "--reencode"), ({"reencode": "divx"}, "unknown codec"),
                           ({"reencode": "ffv1", "crf": 3}, "lossless"), ({"size_wh": (40000, 10)}, "bomb")):
            with pytest.raises(SurgkitError, match=needle):
                store_video(ep, "left", src, **kw)
        store_video(ep, "left", src)
        with pytest.raises(SurgkitError, match="--force"):
            store_video(ep, "left", src)


def test_declared_size_beyond_the_limit_is_refused(tmp_path, monkeypatch):
    from surgkit.data import video_codec

    src = write_av(tmp_path / "v.avi", n=5)
    monkeypatch.setattr(video_codec, "MAX_PIXELS", W * H - 1)  # this clip is then "too large"
    with h5py.File(tmp_path / "v.h5", "w") as f:
        with pytest.raises(SurgkitError, match="pixel limit") as e:
            store_video(episode(f), "left", src)
        assert str(W * H - 1) in str(e.value) and len(e.value.args[0].splitlines()) == 1
        assert "images" not in f["episodes/ep"] or not len(f["episodes/ep/images"])


def test_large_containers_read_through_the_dataset(tmp_path, monkeypatch):
    src = write_av(tmp_path / "v.avi", n=30)
    ref = direct_decode(src)
    h5p = store(tmp_path, src)
    video_store.clear_cache()
    monkeypatch.setattr(video_store, "IN_MEMORY_MAX_BYTES", 0)
    with h5py.File(h5p) as f:
        r = VideoReader(f["episodes/ep/images/left"])
        assert not isinstance(r._e.open_src(), __import__("io").BytesIO)
        assert all(np.array_equal(r.frame(i), ref[i]) for i in random_order(30)[:40])
    video_store.clear_cache()


def _child_frames(h5p, idx):
    with h5py.File(h5p) as f:
        r = VideoReader(f["episodes/ep/images/left"])
        return [hashlib.sha1(r.frame(i).tobytes()).hexdigest() for i in idx]


def test_fork_safe(tmp_path):
    if "fork" not in mp.get_all_start_methods():
        pytest.skip("no fork on this platform")
    src = write_av(tmp_path / "v.avi", n=30)
    h5p = store(tmp_path, src)
    idx = [17, 3, 29, 4]
    with h5py.File(h5p) as f:
        r = VideoReader(f["episodes/ep/images/left"])
        r.frame(12)  # the parent now holds an open decoder mid-stream
        want = [hashlib.sha1(r.frame(i).tobytes()).hexdigest() for i in idx]
    with mp.get_context("fork").Pool(2) as pool:
        got = pool.starmap(_child_frames, [(h5p, idx), (h5p, idx[::-1])])
    assert got[0] == want and got[1] == want[::-1]


def _child_inherited(idx):
    return [hashlib.sha1(_INHERITED_READER.frame(i).tobytes()).hexdigest() for i in idx]


def test_a_reader_made_before_fork_reopens_in_the_child(tmp_path):
    global _INHERITED_READER
    if "fork" not in mp.get_all_start_methods():
        pytest.skip("no fork on this platform")
    src = write_av(tmp_path / "v.avi", n=30)
    with h5py.File(store(tmp_path, src)) as f:
        _INHERITED_READER = VideoReader(f["episodes/ep/images/left"])
        _INHERITED_READER.frame(20)
        want = [hashlib.sha1(_INHERITED_READER.frame(i).tobytes()).hexdigest() for i in (21, 2)]
        with mp.get_context("fork").Pool(1) as pool:
            assert pool.apply(_child_inherited, ([21, 2],)) == want
        assert _INHERITED_READER._pid == __import__("os").getpid()


def test_cache_tracks_the_file_content(tmp_path):
    a = write_av(tmp_path / "a.avi", n=10)
    b = write_av(tmp_path / "b.avi", n=12, first=5)
    h5p = store(tmp_path, a)
    with h5py.File(h5p) as f:
        assert VideoReader(f["episodes/ep/images/left"]).n == 10
    store(tmp_path, b)  # the same file name and group, other content
    with h5py.File(h5p) as f:
        r = VideoReader(f["episodes/ep/images/left"])
        assert r.n == 12 and np.array_equal(r.frame(3), direct_decode(b)[3])


@pytest.mark.realdata
def test_real_d001_capture_is_stored_as_is_and_frame_accurate(realdata, tmp_path):
    src = realdata / "jigsaws" / "Suturing" / "video" / "Suturing_D001_capture2.avi"
    h5p = store(tmp_path, src, name="d.h5")
    with av.open(str(src)) as c:
        want = {i: None for i in (0, 1, 299, 300, 301, 1234, 2699, 2812)}
        for i, fr in enumerate(c.decode(c.streams.video[0])):
            if i in want:
                want[i] = fr.to_ndarray(format="rgb24")
    with h5py.File(h5p) as f:
        ig = f["episodes/ep/images/left"]
        assert ig.attrs["stored_as"] == "source" and ig["video"].shape[0] == src.stat().st_size
        assert ig["video_pts"].shape == (2813,) and ig.attrs["codec"] == "mpeg4"
        r = VideoReader(ig)
        for i in sorted(want, reverse=True):
            assert np.array_equal(r.frame(i), want[i]), i
