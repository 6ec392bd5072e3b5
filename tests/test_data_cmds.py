"""surgkit data info / validate / split / merge, including bad input."""
import json
from collections import Counter

import h5py
import numpy as np
import pytest
from conftest import run_cli

from surgkit.data import Annotations, Episode, ImageStream, SurgFile, write_file
from surgkit.data.camera_model import CameraGeometry
from surgkit.data.info import info
from surgkit.data.splits import make_splits, parse_ratios
from surgkit.data.validate import validate_file
from surgkit.core.errors import SurgkitError

N = 40


def _ep(eid="ep0", user="1", n=N, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 30.0
    lab = rng.integers(-1, 2, n)
    return Episode(
        id=eid, time_s=t,
        streams={"psm1_tip_m": rng.normal(size=(n, 3)), "tool_distance_m": rng.random(n)},
        stream_attrs={"psm1_tip_m": {"unit": "m", "columns": ["x", "y", "z"]},
                      "tool_distance_m": {"unit": "m", "columns": ["distance"]}},
        labels={"gesture_right": lab}, label_names={"gesture_right": ["NH", "NP"]},
        attrs={"user": user, "trial": "1", "source_file": f"{eid}.csv", "rate_hz": 30.0},
        images={"main": ImageStream(rgb=np.zeros((3, 8, 10, 3), np.uint8), depth_m=np.ones((3, 8, 10)),
                                    frame_index=np.array([0, 5, 9]), size_hw=np.array([[8, 10], [6, 10], [8, 9]]),
                                    geometry=CameraGeometry.from_fovy(60.0, 10, 8))},
        annotations=Annotations(camera="main", boxes_xyxy_px=np.array([[1, 1, 4, 4], [0, 0, 10, 6]]),
                                boxes_frame=np.array([0, 1]), boxes_class=np.array([0, 0]), class_names=["tool"],
                                keypoints_px=np.full((3, 1, 2), 2.0), keypoints_visible=np.full((3, 1), 2)),
    )


@pytest.fixture
def good(tmp_path):
    eps = [_ep(f"u{u}_{k}", user=str(u), seed=10 * u + k) for u in (1, 2, 3) for k in (1, 2)]
    return write_file(tmp_path / "good.h5", eps, "test", splits={"train": ["u1_1"], "test": ["u2_1"]})


def _error_line(err, *needles):
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert str(n) in lines[0], (n, lines[0])


# -- validate -------------------------------------------------------------------------------------

def test_validate_ok(good):
    code, out, err = run_cli("data", "validate", good)
    assert code == 0, out + err
    assert "OK" in out and "6 episodes" in out and f"{6 * N} frames" in out
    rep = validate_file(good)
    assert rep.ok and rep.images == 18 and rep.boxes == 12 and rep.splits == 2


def _set(path, key, value):
    with h5py.File(path, "r+") as h:
        del h[key]
        h[key] = value


def _mut_time(p):
    with h5py.File(p, "r+") as h:
        h["episodes/u2_1/time_s"][7] = h["episodes/u2_1/time_s"][6]


def _mut_rate(p):
    with h5py.File(p, "r+") as h:
        h["episodes/u2_1"].attrs["rate_hz"] = 100.0


def _mut_gap(p):
    t = np.arange(N) / 30.0
    t[20:] += 0.2  # one dropped stretch: 1 of 39 steps is an outlier (> 1 %)
    _set(p, "episodes/u2_1/time_s", t)


def _mut_nan(p):
    with h5py.File(p, "r+") as h:
        d = h["episodes/u2_1/streams/psm1_tip_m"]
        a = d[()]
        a[11, 2] = np.nan
        d[...] = a


def _png(a):
    import cv2

    return np.frombuffer(cv2.imencode(".png", a)[1].tobytes(), np.uint8)


def _mut_depth(p):
    with h5py.File(p, "r+") as h:  # an 8-bit PNG where a 16-bit depth map belongs
        h["episodes/u2_1/images/main/depth"][2] = _png(np.zeros((8, 9), np.uint8))


def _mut_depth_unit(p):
    with h5py.File(p, "r+") as h:
        del h["episodes/u2_1/images/main/depth"].attrs["depth_unit_m"]


def _mut_encoded(p):
    with h5py.File(p, "r+") as h:
        h["episodes/u2_1/images/main/encoded"][1] = np.frombuffer(b"\x89PNG\r\n\x1a\n broken", np.uint8)


def _mut_image_size(p):
    with h5py.File(p, "r+") as h:  # 7 rows where size_hw says the image is 8 x 9 (HxW)
        h["episodes/u2_1/images/main/encoded"][2] = _png(np.zeros((7, 9, 3), np.uint8))


def _mut_encoding(p):
    with h5py.File(p, "r+") as h:
        h["episodes/u2_1/images/main/encoding"][0] = "webp"


def _mut_fx(p):
    with h5py.File(p, "r+") as h:
        h["episodes/u2_1/images/main/calibration/K"][0, 0] = -5.0


def _mut_principal_point(p):
    with h5py.File(p, "r+") as h:
        h["episodes/u2_1/images/main/calibration/K"][1, 2] = 8.5  # the calibrated image is 8 px high


def _mut_length(p):
    _set(p, "episodes/u2_1/streams/tool_distance_m", np.zeros(N - 3))


def _mut_label(p):
    with h5py.File(p, "r+") as h:
        d = h["episodes/u2_1/labels/gesture_right"]
        a = d[()]
        a[4] = 2  # names are NH, NP: code 2 is out of range
        d[...] = a


def _mut_box(p):
    with h5py.File(p, "r+") as h:
        # image 1 has a valid size of 6 x 10 (size_hw), so y2 = 7 is outside it
        h["episodes/u2_1/annotations/boxes_xyxy_px"][1] = [0, 0, 10, 7]


def _mut_frame_index(p):
    _set(p, "episodes/u2_1/images/main/frame_index", np.array([0, 5, N]))


def _mut_attr(p):
    with h5py.File(p, "r+") as h:
        del h["episodes/u2_1"].attrs["user"]


def _mut_version(p):
    with h5py.File(p, "r+") as h:
        h.attrs["format_version"] = 99


def _mut_split(p, ids=("u2_1", "nope")):
    with h5py.File(p, "r+") as h:
        del h["mask/test"]
        h["mask"].create_dataset("test", data=np.array(list(ids), dtype=object), dtype=h5py.string_dtype())


def _mut_straddle(p):
    _mut_split(p, ["u2_1", "u1_1"])  # u1_1 is also in train


def _mut_keypoint(p):
    with h5py.File(p, "r+") as h:
        h["episodes/u2_1/annotations/keypoints_px"][2, 0] = [9.5, 1]  # image 2 is 9 px wide


@pytest.mark.parametrize("mutate, episode, field", [
    (_mut_time, "u2_1", "time_s"),
    (_mut_rate, "u2_1", "rate_hz"),
    (_mut_gap, "u2_1", "time_s"),
    (_mut_nan, "u2_1", "streams/psm1_tip_m"),
    (_mut_depth, "u2_1", "images/main/depth"),
    (_mut_depth_unit, "u2_1", "images/main/depth.depth_unit_m"),
    (_mut_encoded, "u2_1", "images/main/encoded"),
    (_mut_image_size, "u2_1", "images/main/encoded"),
    (_mut_encoding, "u2_1", "images/main/encoding"),
    (_mut_fx, "u2_1", "images/main/calibration/K"),
    (_mut_principal_point, "u2_1", "images/main/calibration/K"),
    (_mut_length, "u2_1", "streams/tool_distance_m"),
    (_mut_label, "u2_1", "labels/gesture_right"),
    (_mut_box, "u2_1", "annotations/boxes_xyxy_px"),
    (_mut_frame_index, "u2_1", "images/main/frame_index"),
    (_mut_attr, "u2_1", "user"),
    (_mut_version, None, "format_version"),
    (_mut_split, None, "mask/test"),
    (_mut_straddle, None, "mask/train"),
    (_mut_keypoint, "u2_1", "annotations/keypoints_px"),
])
def test_validate_each_check_fails(good, mutate, episode, field):
    mutate(good)
    rep = validate_file(good)
    assert not rep.ok
    assert [(p.episode, p.field) for p in rep.problems] == [(episode, field)], rep.format()
    code, out, err = run_cli("data", "validate", good)
    assert code == 1
    assert field in out and "FAILED" in out
    _error_line(err, good, field)


def test_validate_version_1(good):
    from v1files import to_v1

    to_v1(good)
    rep = validate_file(good)
    assert rep.ok and rep.images == 18, rep.format()
    with h5py.File(good, "r+") as h:
        d = h["episodes/u2_1/images/main/depth_m"]
        a = d[()]
        a[2, 1, 1] = np.inf
        d[...] = a
    rep = validate_file(good)
    assert [(p.episode, p.field) for p in rep.problems] == [("u2_1", "images/main/depth_m")], rep.format()


def test_validate_rate_tolerance_is_an_option(good):
    with h5py.File(good, "r+") as h:
        h["episodes/u1_1"].attrs["rate_hz"] = 31.0  # 3.2 % off 30 Hz
    assert validate_file(good, rate_tol=0.05).ok
    assert not validate_file(good, rate_tol=0.01).ok
    assert run_cli("data", "validate", good, "--rate-tol", "0.01")[0] == 1


# -- unreadable input ---------------------------------------------------------------------------

def _bad_inputs(tmp_path, good):
    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"this is not HDF5\n" * 10)
    empty = tmp_path / "empty.h5"
    empty.write_bytes(b"")
    trunc = tmp_path / "trunc.h5"
    data = good.read_bytes()
    trunc.write_bytes(data[: len(data) // 2])
    plain = tmp_path / "plain.h5"
    with h5py.File(plain, "w") as h:
        h["x"] = 1
    return {"missing": (tmp_path / "nope.h5", "no such file"), "garbage": (garbage, "HDF5"),
            "empty": (empty, "empty"), "truncated": (trunc, "truncated"), "dir": (tmp_path, "directory"),
            "plain": (plain, "format_version")}


@pytest.mark.parametrize("cmd", [["data", "info"], ["data", "info", "--json"], ["data", "validate"],
                                 ["data", "split", "--by", "user"]])
def test_unreadable_input_exit_2(tmp_path, good, cmd):
    for name, (path, needle) in _bad_inputs(tmp_path, good).items():
        if cmd[1] == "validate" and name == "plain":
            continue  # an HDF5 file without format_version is a validation failure (below)
        before = sorted(x.name for x in tmp_path.iterdir())
        code, out, err = run_cli(*cmd[:2], path, *cmd[2:])
        assert code == 2, (name, out, err)
        _error_line(err, path, needle)
        assert sorted(x.name for x in tmp_path.iterdir()) == before  # nothing written


def test_validate_plain_hdf5_is_a_failure(tmp_path):
    p = tmp_path / "plain.h5"
    with h5py.File(p, "w") as h:
        h["x"] = 1
    code, out, err = run_cli("data", "validate", p)
    assert code == 1 and "format_version" in out and "episodes" in out


def test_corrupt_dataset_is_unreadable(tmp_path, good):
    # Overwrite the compressed chunk bytes of one stream: h5py fails while decoding it.
    with h5py.File(good, "r") as h:
        d = h["episodes/u1_1/streams/psm1_tip_m"]
        off = d.id.get_chunk_info(0).byte_offset
    raw = bytearray(good.read_bytes())
    raw[off: off + 64] = b"\xff" * 64
    good.write_bytes(bytes(raw))
    code, out, err = run_cli("data", "validate", good)
    assert code == 2
    _error_line(err, good, "episodes/u1_1/streams/psm1_tip_m")


# -- info -----------------------------------------------------------------------------------------

def test_info_json_counts(good):
    code, out, err = run_cli("data", "info", good, "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["format_version"] == 2 and d["n_episodes"] == 6
    assert d["images"] == 18 and d["boxes"] == 12 and d["keypoints"] == 18
    assert d["splits"] == {"test": ["u2_1"], "train": ["u1_1"]}
    with SurgFile(good) as f:
        for ep in d["episodes"]:
            eid = ep["id"]
            assert ep["frames"] == N and ep["rate_hz"] == 30.0
            assert ep["duration_s"] == pytest.approx((N - 1) / 30.0)
            assert ep["attrs"]["user"] == f.episode_attrs(eid)["user"]
            codes = f.labels(eid, "gesture_right")
            want = Counter({["NH", "NP"][c]: n for c, n in Counter(codes.tolist()).items() if c >= 0})
            assert ep["label_counts"]["gesture_right"] == dict(want)
            assert ep["unlabelled"]["gesture_right"] == int((codes == -1).sum())
            x = f.stream(eid, "psm1_tip_m")
            np.testing.assert_allclose(ep["streams"]["psm1_tip_m"]["min"], x.min(0))
            np.testing.assert_allclose(ep["streams"]["psm1_tip_m"]["max"], x.max(0))
            cam = ep["images"]["main"]
            sizes = {(s["h"], s["w"]): s["count"] for s in cam["sizes"]}
            assert sizes == {(8, 10): 1, (6, 10): 1, (8, 9): 1}
            assert cam["kind"] == "stills" and cam["encodings"] == {"png": 3} and cam["depth_unit_m"] == 1e-4
            fy = 4.0 / np.tan(np.radians(30.0))  # (H / 2) / tan(fovy / 2) with H = 8, fovy = 60 deg
            assert cam["geometry"]["fx"] == pytest.approx(fy) and cam["geometry"]["fy"] == pytest.approx(fy)
            assert (cam["geometry"]["cx"], cam["geometry"]["cy"]) == (4.5, 3.5)  # ((W - 1) / 2, (H - 1) / 2): the pixel-centre convention
    assert d["cameras"]["main"]["kind"] == "stills" and d["cameras"]["main"]["encodings"] == {"png": 18}
    total = sum(sum(ep["label_counts"]["gesture_right"].values()) for ep in d["episodes"])
    assert sum(d["label_counts"]["gesture_right"].values()) == total


def test_info_human_and_json_out(good, tmp_path):
    code, out, err = run_cli("data", "info", good, "--json-out", tmp_path / "i.json")
    assert code == 0, err
    assert "u3_2" in out and "psm1_tip_m" in out and "gesture_right" in out and "train: 1 episodes" in out
    assert json.loads((tmp_path / "i.json").read_text())["n_episodes"] == 6


# -- split ----------------------------------------------------------------------------------------

def _many(tmp_path, name="many.h5", users=5, per_user=4):
    eps = [_ep(f"s{u}_{k}", user=f"S{u}", n=12, seed=u * 7 + k) for u in range(users) for k in range(per_user)]
    for e in eps:
        e.images, e.annotations = {}, None
    return write_file(tmp_path / name, eps, "test")


def _read_splits(p):
    with SurgFile(p) as f:
        return {n: f.split(n) for n in f.splits()}


@pytest.mark.parametrize("by", ["user", "episode", "random"])
def test_split_partitions_and_is_deterministic(tmp_path, by):
    a, b = _many(tmp_path, "a.h5"), _many(tmp_path, "b.h5")
    for p in (a, b):
        code, out, err = run_cli("data", "split", p, "--by", by, "--ratios", "0.6,0.2,0.2", "--seed", "3")
        assert code == 0, err
    sa, sb = _read_splits(a), _read_splits(b)
    assert sa == sb  # same seed, same episodes -> same splits
    parts = [set(sa[k]) for k in ("train", "valid", "test")]
    assert all(parts) and sum(map(len, parts)) == 20 and set.union(*parts) == set(SurgFile(a).episode_ids())
    user_of = lambda e: e.split("_")[0]  # noqa: E731
    if by == "user":
        assert [len({user_of(e) for e in s}) for s in parts] == [3, 1, 1]
        users = [{user_of(e) for e in s} for s in parts]
        assert not (users[0] & users[1] or users[0] & users[2] or users[1] & users[2])
        with SurgFile(a) as f:
            for u in range(5):
                test = f.split(f"louo:S{u}/test")
                assert set(test) == {f"s{u}_{k}" for k in range(4)}
                assert set(f.split(f"louo:S{u}")) == set(f.episode_ids()) - set(test)
    elif by == "episode":
        # stratified: each user's 4 episodes spread over the splits
        for u in range(5):
            assert any(e.startswith(f"s{u}_") for e in sa["train"])
        assert [len(p) for p in parts] == [12, 4, 4]
    else:
        assert [len(p) for p in parts] == [12, 4, 4]
        assert not any(k.startswith("louo") for k in sa)
    assert validate_file(a).ok


def test_split_seed_changes_assignment():
    users = {f"e{i}": str(i % 4) for i in range(40)}
    runs = {tuple(make_splits(users, "random", (0.5, 0.5), seed)["train"]) for seed in range(5)}
    assert len(runs) > 1
    s = make_splits(users, "random", (0.5, 0.5), 0)
    assert set(s) == {"train", "test"} and len(s["train"]) == 20


def test_split_refuses_existing_and_prefix(tmp_path):
    p = _many(tmp_path)
    assert run_cli("data", "split", p, "--by", "user")[0] == 0
    code, out, err = run_cli("data", "split", p, "--by", "random")
    assert code == 2
    _error_line(err, p, "--force")
    assert run_cli("data", "split", p, "--by", "random", "--force", "--seed", "1")[0] == 0
    assert run_cli("data", "split", p, "--by", "episode", "--prefix", "strat")[0] == 0
    s = _read_splits(p)
    assert {"strat/train", "strat/valid", "strat/test", "louo/S0/test"} <= set(s)
    assert [x.name for x in tmp_path.iterdir()] == [p.name]  # no temp files left


@pytest.mark.parametrize("args, field", [
    (["--by", "surgeon"], "--by"),
    (["--by", "user", "--ratios", "0.7,0.2,0.2"], "--ratios"),
    (["--by", "user", "--ratios", "0.7,x,0.1"], "--ratios"),
    (["--by", "user", "--ratios", "1"], "--ratios"),
    (["--by", "user", "--ratios", "1.2,-0.2"], "--ratios"),
])
def test_split_bad_options(tmp_path, args, field):
    p = _many(tmp_path)
    before = p.read_bytes()
    code, out, err = run_cli("data", "split", p, *args)
    assert code == 2
    _error_line(err, field)
    assert p.read_bytes() == before and [x.name for x in tmp_path.iterdir()] == [p.name]


def test_split_by_user_needs_users(tmp_path):
    p = _many(tmp_path)
    with h5py.File(p, "r+") as h:
        del h["episodes/s1_2"].attrs["user"]
    code, out, err = run_cli("data", "split", p, "--by", "user")
    assert code == 2
    _error_line(err, "episodes/s1_2/user")
    assert run_cli("data", "split", p, "--by", "random")[0] == 0


def test_parse_ratios():
    assert parse_ratios("0.7, 0.2,0.1") == (0.7, 0.2, 0.1)
    with pytest.raises(SurgkitError, match="sum to 1"):
        parse_ratios("0.5,0.4")


# -- merge ----------------------------------------------------------------------------------------

def test_merge_clash_refused_then_prefixed(tmp_path, good):
    other = _many(tmp_path, "other.h5")
    with h5py.File(other, "r+") as h:  # make one id clash with good.h5
        h["episodes"].move("s0_0", "u1_1")
    out = tmp_path / "m.h5"
    code, o, err = run_cli("data", "merge", good, other, "-o", out)
    assert code == 2 and not out.exists()
    _error_line(err, "u1_1", "--on-clash")
    code, o, err = run_cli("data", "merge", good, other, "-o", out, "--on-clash", "prefix")
    assert code == 0, err
    assert "note" in err  # good.h5's splits do not cover other.h5
    with SurgFile(out) as f:
        ids = f.episode_ids()
        assert len(ids) == 26 and "good_u1_1" in ids and "other_u1_1" in ids and "u1_1" not in ids
        assert f.episode_attrs("other_u1_1")["original_id"] == "u1_1"
        assert f.split("train") == ["good_u1_1"] and f.split("test") == ["u2_1"]
        src = json.loads(f.attrs["merged_sources"])
        assert [s["episodes"] for s in src] == [6, 20]
        np.testing.assert_array_equal(f.stream("u3_2", "psm1_tip_m"), SurgFile(good).stream("u3_2", "psm1_tip_m"))
    assert validate_file(out).ok
    code, o, err = run_cli("data", "merge", good, other, "-o", out, "--on-clash", "prefix")
    assert code == 2 and "--force" in err


def test_merge_keeps_splits_and_bad_inputs(tmp_path):
    a, b = _many(tmp_path, "a.h5", users=2), _many(tmp_path, "b.h5", users=2)
    with h5py.File(b, "r+") as h:
        for e in list(h["episodes"]):
            h["episodes"].move(e, "b" + e)
            h[f"episodes/b{e}"].attrs["user"] = "B" + h[f"episodes/b{e}"].attrs["user"]
    for p in (a, b):
        assert run_cli("data", "split", p, "--by", "user", "--ratios", "0.5,0.5")[0] == 0
    out = tmp_path / "m.h5"
    code, o, err = run_cli("data", "merge", a, b, "-o", out)
    assert code == 0 and "note" not in err
    s = _read_splits(out)
    assert len(s["train"]) + len(s["test"]) == 16
    assert set(s["louo/S0/test"]) == {f"s0_{k}" for k in range(4)}
    assert set(s["louo/S0/train"]) == set(SurgFile(out).episode_ids()) - set(s["louo/S0/test"])  # folds rebuilt
    assert len([k for k in s if k.startswith("louo/")]) == 8
    for bad in (tmp_path / "nope.h5", tmp_path):
        code, o, err = run_cli("data", "merge", a, bad, "-o", tmp_path / "x.h5")
        assert code == 2 and not (tmp_path / "x.h5").exists()
        _error_line(err, bad)
    code, o, err = run_cli("data", "merge", a, a, "-o", tmp_path / "x.h5")
    assert code == 2 and "twice" in err
    code, o, err = run_cli("data", "merge", a, b, "-o", tmp_path / "y.h5", "--on-clash", "skip")
    assert code == 2 and "--on-clash" in err


def test_fast_attribute_writes_match_h5py(tmp_path):
    from surgkit.data.format import _set_attr

    values = {"s": "m", "u": "Ünïcode ✓", "empty": "", "i": 3, "neg": -1, "big": 2 ** 70, "f": 30.0,
              "b": True, "j": json.dumps(["x", "y"]), "arr": np.arange(3)}
    with h5py.File(tmp_path / "a.h5", "w") as h:
        a, b = h.create_group("a"), h.create_group("b")
        for k, v in values.items():
            if k == "big":
                continue  # h5py itself cannot store it; _set_attr falls back and raises the same way
            a.attrs[k] = v
            _set_attr(b, k, v)
        _set_attr(b, "s", "replaced")
        a.attrs["s"] = "replaced"
        for k in a.attrs:
            va, vb = a.attrs[k], b.attrs[k]
            assert type(va) is type(vb) and np.array_equal(va, vb), k
            assert a.attrs.get_id(k).dtype == b.attrs.get_id(k).dtype, k
