"""surgkit ingest dvrk-bag / dvrk-csv: generated ROS1/ROS2 bags and CSVs, bad input, real recordings."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli

from surgkit.data.format import open_file

RATE = 100.0
T0_NS = 1_700_000_000_123_456_789  # a Unix time with nanoseconds, like a real recording
N_MSG = 60


# ---------------------------------------------------------------- a known trajectory

def pos_at(tau):
    """Tool tip (m) as a linear function of time: linear interpolation is exact on it."""
    tau = np.asarray(tau, dtype=np.float64)
    return np.stack([0.1 + 0.02 * tau, -0.05 + 0.01 * tau, 0.12 - 0.005 * tau], -1)


def quat_at(tau):
    """Rotation about z at a constant 0.5 rad/s (x, y, z, w): SLERP is exact on it."""
    a = 0.5 * np.asarray(tau, dtype=np.float64)
    z = np.zeros_like(a)
    return np.stack([z, z, np.sin(a / 2), np.cos(a / 2)], -1)


def joints_at(tau):
    tau = np.asarray(tau, dtype=np.float64)
    return np.stack([0.1 * tau, -0.2 * tau + 0.3, 0.1 + 0.01 * tau], -1)


JOINT_NAMES = ["outer_yaw", "outer_pitch", "outer_insertion"]


def topic_times(seed: int, offset_ns: int, n: int = N_MSG) -> np.ndarray:
    """Header stamps in ns: a 10 ms period with up to +-2 ms jitter."""
    rng = np.random.default_rng(seed)
    k = np.arange(n, dtype=np.int64)
    return T0_NS + offset_ns + k * 10_000_000 + rng.integers(-2_000_000, 2_000_000, n)


# topic -> (msgtype, times); /dvrk_psm2/joint_states has zero header stamps (bag time must be used)
TOPICS = {
    "/PSM1/measured_cp": ("geometry_msgs/msg/PoseStamped", topic_times(1, 0)),
    "/PSM1/setpoint_cp": ("geometry_msgs/msg/TransformStamped", topic_times(2, 1_500_000)),
    "/PSM1/measured_cv": ("geometry_msgs/msg/TwistStamped", topic_times(3, 700_000)),
    "/PSM1/measured_js": ("sensor_msgs/msg/JointState", topic_times(4, 2_900_000)),
    "/dvrk_psm2/joint_states": ("sensor_msgs/msg/JointState", topic_times(5, 300_000)),
}
BAG_LATENCY_NS = 1_000_000  # bag receive time = stamp + 1 ms, so using the wrong clock shows


def _msg(ts, msgtype: str, stamp_ns: int, tau: float, ros1: bool, zero_stamp: bool = False):
    T = ts.types
    st = 0 if zero_stamp else stamp_ns
    time = T["builtin_interfaces/msg/Time"](sec=st // 1_000_000_000, nanosec=st % 1_000_000_000)
    hdr = (T["std_msgs/msg/Header"](seq=0, stamp=time, frame_id="Cart") if ros1
           else T["std_msgs/msg/Header"](stamp=time, frame_id="Cart"))
    p, q = pos_at(tau), quat_at(tau)
    if msgtype.endswith("PoseStamped"):
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
        return T[msgtype](header=hdr, pose=pose)
    if msgtype.endswith("TransformStamped"):
        tr = T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
            rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
        return T[msgtype](header=hdr, child_frame_id="tool", transform=tr)
    if msgtype.endswith("TwistStamped"):
        V = T["geometry_msgs/msg/Vector3"]
        tw = T["geometry_msgs/msg/Twist"](linear=V(x=0.02, y=0.01, z=-0.005), angular=V(x=0.0, y=0.0, z=0.5))
        return T[msgtype](header=hdr, twist=tw)
    j = joints_at(tau)
    return T[msgtype](header=hdr, name=list(JOINT_NAMES), position=j, velocity=np.array([0.1, -0.2, 0.01]),
                      effort=np.array([0.5, 0.25, -1.0]))


def write_bag(path: Path, ros2: bool = False, topics=None, extra_string_topic: bool = True) -> Path:
    """Write the known trajectory as a ROS1 .bag (or ROS2 folder) with rosbags' writer."""
    from rosbags.typesys import Stores, get_typestore

    topics = TOPICS if topics is None else topics
    ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    if ros2:
        from rosbags.rosbag2 import Writer
        w = Writer(path, version=9)
        ser = ts.serialize_cdr
    else:
        from rosbags.rosbag1 import Writer
        w = Writer(path)
        ser = ts.serialize_ros1
    events = []
    with w:
        for topic, (mt, times) in topics.items():
            conn = w.add_connection(topic, mt, typestore=ts)
            zero = topic.startswith("/dvrk_")
            for stamp in times:
                tau = (int(stamp) - T0_NS) / 1e9
                bag_ns = int(stamp) if zero else int(stamp) + BAG_LATENCY_NS
                events.append((bag_ns, conn, ser(_msg(ts, mt, int(stamp), tau, not ros2, zero), mt)))
        if extra_string_topic:
            conn = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
            for k in range(3):
                events.append((T0_NS + k * 1000, conn, ser(ts.types["std_msgs/msg/String"](data="hi"),
                                                            "std_msgs/msg/String")))
        for bag_ns, conn, raw in sorted(events, key=lambda e: e[0]):
            w.write(conn, bag_ns, raw)
    return path


def expected_frames(topics=None) -> tuple[int, float]:
    """Frames and first tick (s after T0) over the common span, computed from the stamps."""
    topics = TOPICS if topics is None else topics
    start = max(int(t[0]) for _, t in topics.values())
    end = min(int(t[-1]) for _, t in topics.values())
    return int(math.floor((end - start) / 1e9 * RATE + 1e-6)) + 1, (start - T0_NS) / 1e9


def _jattrs(attrs: dict) -> dict:
    """Episode attributes with JSON-encoded values (dicts, lists) decoded."""
    out = {}
    for k, v in attrs.items():
        if isinstance(v, str) and v[:1] in ("[", "{"):
            v = json.loads(v)
        out[k] = v
    return out


def _same_rotation(a, b, tol):
    return np.all(np.abs(np.abs(np.sum(a * b, axis=-1)) - 1.0) < tol)


def _check_episode(f, eid: str, topics=None):
    topics = TOPICS if topics is None else topics
    n, start = expected_frames(topics)
    ep = f.load_episode(eid)
    assert ep.n == n
    np.testing.assert_allclose(np.diff(ep.time_s), 1 / RATE, atol=1e-12)
    tau = start + ep.time_s
    np.testing.assert_allclose(ep.streams["psm1_measured_cp_pos_m"], pos_at(tau), atol=1e-9)
    np.testing.assert_allclose(ep.streams["psm1_tip_m"], ep.streams["psm1_measured_cp_pos_m"])
    q = ep.streams["psm1_measured_cp_quat_xyzw"]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(q, quat_at(tau), atol=1e-7)  # same sign convention as the source
    assert ep.stream_attrs["psm1_measured_cp_quat_xyzw"]["resample"] == "slerp"
    assert ep.stream_attrs["psm1_measured_cp_pos_m"]["resample"] == "linear"
    np.testing.assert_allclose(ep.streams["psm1_setpoint_cp_pos_m"], pos_at(tau), atol=1e-9)  # TransformStamped
    js = ep.streams["psm1_measured_js_pos"]
    assert js.shape == (n, 3) and ep.stream_attrs["psm1_measured_js_pos"]["columns"] == JOINT_NAMES
    np.testing.assert_allclose(js, joints_at(tau), atol=1e-9)
    np.testing.assert_allclose(ep.streams["psm1_measured_js_effort"], np.tile([0.5, 0.25, -1.0], (n, 1)))
    np.testing.assert_allclose(ep.streams["psm1_measured_cv_angvel_radps"][:, 2], 0.5)
    # old-style topic with zero header stamps: bag time is used, and it maps onto measured_js
    np.testing.assert_allclose(ep.streams["psm2_measured_js_pos"], joints_at(tau), atol=1e-9)
    a = _jattrs(ep.attrs)
    assert a["topics"]["/dvrk_psm2/joint_states"]["time_source"] == "bag"
    assert a["topics"]["/PSM1/measured_cp"]["time_source"] == "header"
    assert a["message_counts"] == {t: N_MSG for t in topics}
    for t, (_, times) in topics.items():
        assert a["median_step_s"][t] == pytest.approx(np.median(np.diff(times)) / 1e9, abs=1e-9)
    assert "slerp" in a["resample_method"].lower() and "linear" in a["resample_method"].lower()
    assert a["rate_hz"] == RATE and a["arm"] == "psm1,psm2" and a["frame"] == "Cart"
    assert a["start_time_unix_s"] == pytest.approx(T0_NS / 1e9 + start, abs=1e-6)
    return ep


def test_ros1_bag_cli(tmp_path):
    bag = write_bag(tmp_path / "trial_07.bag")
    out = tmp_path / "out.h5"
    code, stdout, stderr = run_cli("ingest", "dvrk-bag", bag, "--rate", "100", "-o", out)
    assert code == 0, stderr
    assert "trial_07" in stdout
    f = open_file(out)
    assert f.episode_ids() == ["trial_07"] and f.attrs["source_kind"] == "dvrk-bag"
    ep = _check_episode(f, "trial_07")
    assert ep.attrs["source_file"] == str(bag)
    assert "/chatter" in _jattrs(ep.attrs)["skipped_topics"]


def test_ros2_bag(tmp_path):
    from surgkit.data.readers.dvrk_bag import read_bag

    bag = write_bag(tmp_path / "ros2_run", ros2=True)
    ep = read_bag(bag, RATE)
    assert ep.id == "ros2_run"
    out = tmp_path / "r2.h5"
    code, _, stderr = run_cli("ingest", "dvrk-bag", bag, "-o", out)
    assert code == 0, stderr
    _check_episode(open_file(out), "ros2_run")


def test_topics_option_selects(tmp_path):
    bag = write_bag(tmp_path / "sel.bag")
    out = tmp_path / "sel.h5"
    code, _, stderr = run_cli("ingest", "dvrk-bag", bag, "--topics", "/PSM1/measured_cp,PSM1/measured_js", "-o", out)
    assert code == 0, stderr
    f = open_file(out)
    names = set(f.stream_names("sel"))
    assert {"psm1_measured_cp_pos_m", "psm1_tip_m", "psm1_measured_js_pos"} <= names
    assert not any(n.startswith("psm2_") or "setpoint" in n or "measured_cv" in n for n in names)
    sub = {t: TOPICS[t] for t in ("/PSM1/measured_cp", "/PSM1/measured_js")}
    assert f.n_frames("sel") == expected_frames(sub)[0]  # span of the chosen topics only


def _refused(args, out: Path, *must):
    code, stdout, stderr = run_cli(*args)
    assert code == 2, (stdout, stderr)
    lines = [ln for ln in stderr.strip().splitlines() if ln]
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    assert "Traceback" not in stderr
    for m in must:
        assert m in lines[0], (m, lines[0])
    assert not out.exists()
    assert not list(out.parent.glob(f".{out.name}.*")), "temporary file left behind"
    return lines[0]


def test_topic_not_in_bag(tmp_path):
    bag = write_bag(tmp_path / "b.bag")
    out = tmp_path / "o.h5"
    _refused(["ingest", "dvrk-bag", bag, "--topics", "/PSM3/measured_cp", "-o", out], out,
             str(bag), "/PSM3/measured_cp", "not in the bag")
    _refused(["ingest", "dvrk-bag", bag, "--topics", "/chatter", "-o", out], out, "/chatter", "String")


def test_no_usable_topic(tmp_path):
    bag = write_bag(tmp_path / "chat.bag", topics={})
    out = tmp_path / "o.h5"
    _refused(["ingest", "dvrk-bag", bag, "-o", out], out, str(bag), "no usable topic", "/chatter")


def test_bad_bags(tmp_path):
    out = tmp_path / "o.h5"
    _refused(["ingest", "dvrk-bag", tmp_path / "missing.bag", "-o", out], out, "missing.bag", "no such")
    empty = tmp_path / "empty.bag"
    empty.write_bytes(b"")
    _refused(["ingest", "dvrk-bag", empty, "-o", out], out, "empty.bag", "empty")
    garbage = tmp_path / "garbage.bag"
    garbage.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    _refused(["ingest", "dvrk-bag", garbage, "-o", out], out, "garbage.bag", "corrupt")
    good = write_bag(tmp_path / "good.bag")
    data = good.read_bytes()
    for frac in (0.5, 0.97):
        cut = tmp_path / f"cut{int(frac * 100)}.bag"
        cut.write_bytes(data[: int(len(data) * frac)])
        _refused(["ingest", "dvrk-bag", cut, "-o", out], out, cut.name, "corrupt")
    _refused(["ingest", "dvrk-bag", good, "--rate", "0", "-o", out], out, "--rate", "positive")
    # a good bag listed after a bad one: still nothing written
    _refused(["ingest", "dvrk-bag", good, garbage, "-o", out], out, "garbage.bag")


def test_existing_output_needs_force(tmp_path):
    bag = write_bag(tmp_path / "f.bag")
    out = tmp_path / "o.h5"
    out.write_bytes(b"keep me")
    code, _, stderr = run_cli("ingest", "dvrk-bag", bag, "-o", out)
    assert code == 2 and "--force" in stderr and out.read_bytes() == b"keep me"
    code, _, stderr = run_cli("ingest", "dvrk-bag", bag, "-o", out, "--force")
    assert code == 0, stderr
    assert open_file(out).episode_ids() == ["f"]


# ---------------------------------------------------------------- resampling primitives

def test_slerp_and_clock():
    from surgkit.data.readers.resample import slerp_quat, uniform_clock

    t = np.array([0.0, 1.0])
    q = np.array([[0, 0, 0, 1.0], [0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)]])  # 0 and 90 deg about z
    mid = slerp_quat(t, q, np.array([0.5]))[0]
    np.testing.assert_allclose(mid, [0, 0, math.sin(math.pi / 8), math.cos(math.pi / 8)], atol=1e-12)
    # sign follows the source even when the source keeps w < 0
    np.testing.assert_allclose(slerp_quat(t, -q, np.array([0.5]))[0], -mid, atol=1e-12)
    assert len(uniform_clock(0.0, 1.0, 100.0)) == 101
    assert len(uniform_clock(0.0, 0.999, 100.0)) == 100


# ---------------------------------------------------------------- CSV exports

def write_csvs(folder: Path, rec: str) -> list[Path]:
    """The generated trajectory exported the way the real CSVs are (one file per topic)."""
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    for topic, (mt, times) in TOPICS.items():
        if topic.startswith("/dvrk_"):
            continue
        name = folder / f"{rec}__{topic.strip('/').replace('/', '_')}.csv"
        tau = (times - T0_NS) / 1e9
        stamp = [f"{t // 10**9}.{t % 10**9:09d}" for t in times.tolist()]
        bag = [f"{(t + BAG_LATENCY_NS) // 10**9}.{(t + BAG_LATENCY_NS) % 10**9:09d}" for t in times.tolist()]
        if mt.endswith("TwistStamped"):
            head, rows = "vx,vy,vz,wx,wy,wz", [[0.02, 0.01, -0.005, 0.0, 0.0, 0.5]] * len(times)
        elif mt.endswith("JointState"):
            head = ",".join([f"pos{j}" for j in range(3)] + [f"vel{j}" for j in range(3)] + [f"eff{j}" for j in range(3)])
            rows = [list(j) + [0.1, -0.2, 0.01, 0.5, 0.25, -1.0] for j in joints_at(tau)]
        else:
            head = "x,y,z,qx,qy,qz,qw"
            rows = [list(p) + list(q) for p, q in zip(pos_at(tau), quat_at(tau))]
        lines = [f"bag_time_s,stamp_s,{head}"]
        lines += [",".join([b, s] + [repr(float(v)) for v in r]) for b, s, r in zip(bag, stamp, rows)]
        name.write_text("\n".join(lines) + "\n")
        files.append(name)
    return files


def test_csv_matches_bag(tmp_path):
    files = write_csvs(tmp_path / "csv", "rec1")
    bag = write_bag(tmp_path / "rec1.bag", topics={t: v for t, v in TOPICS.items() if not t.startswith("/dvrk_")})
    out_c, out_b = tmp_path / "c.h5", tmp_path / "b.h5"
    code, stdout, stderr = run_cli("ingest", "dvrk-csv", *files, "-o", out_c)
    assert code == 0, stderr
    assert run_cli("ingest", "dvrk-bag", bag, "-o", out_b)[0] == 0
    fc, fb = open_file(out_c), open_file(out_b)
    assert fc.episode_ids() == ["rec1"] and fc.attrs["source_kind"] == "dvrk-csv"
    ec, eb = fc.load_episode("rec1"), fb.load_episode("rec1")
    assert ec.n == eb.n
    np.testing.assert_allclose(ec.time_s, eb.time_s)
    assert _jattrs(ec.attrs)["message_counts"] == _jattrs(eb.attrs)["message_counts"]
    for name in ("psm1_tip_m", "psm1_measured_cp_quat_xyzw", "psm1_setpoint_cp_pos_m", "psm1_measured_js_pos",
                 "psm1_measured_js_vel", "psm1_measured_cv_linvel_mps"):
        np.testing.assert_allclose(ec.streams[name], eb.streams[name], atol=1e-9, err_msg=name)
    # a whole folder works too, and groups by recording
    code, _, stderr = run_cli("ingest", "dvrk-csv", tmp_path / "csv", "-o", tmp_path / "d.h5")
    assert code == 0, stderr


def _edit(path: Path, row: int, column: str, value: str) -> None:
    lines = path.read_text().splitlines()
    head = lines[0].split(",")
    cells = lines[row].split(",")
    cells[head.index(column)] = value
    lines[row] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


def test_csv_bad_input(tmp_path):
    out = tmp_path / "o.h5"
    files = write_csvs(tmp_path / "a", "r")
    cp = next(f for f in files if f.name.endswith("measured_cp.csv"))
    _edit(cp, 5, "qy", "abc")
    _refused(["ingest", "dvrk-csv", *files, "-o", out], out, cp.name, "row 5", "'qy'", "not a number")
    files = write_csvs(tmp_path / "b", "r")
    js = next(f for f in files if f.name.endswith("measured_js.csv"))
    _edit(js, 7, "pos1", "")
    _refused(["ingest", "dvrk-csv", *files, "-o", out], out, js.name, "row 7", "'pos1'", "--allow-nan")
    code, _, stderr = run_cli("ingest", "dvrk-csv", *files, "-o", out, "--allow-nan")
    assert code == 0, stderr
    ep = open_file(out).load_episode("r")
    a = _jattrs(ep.attrs)
    assert a["topics"]["/PSM1/measured_js"]["nan_messages_dropped"] == 1
    assert a["message_counts"]["/PSM1/measured_js"] == N_MSG - 1
    assert np.isfinite(ep.streams["psm1_measured_js_pos"]).all()
    out.unlink()
    files = write_csvs(tmp_path / "c", "r")
    cp = next(f for f in files if f.name.endswith("measured_cp.csv"))
    text = cp.read_text().splitlines()
    cp.write_text("\n".join(line.rsplit(",", 1)[0] for line in text) + "\n")  # drop qw
    _refused(["ingest", "dvrk-csv", *files, "-o", out], out, cp.name, "'qw'", "missing column")
    empty = tmp_path / "e__PSM1_measured_cp.csv"
    empty.write_text("")
    _refused(["ingest", "dvrk-csv", empty, "-o", out], out, empty.name, "empty")
    _refused(["ingest", "dvrk-csv", tmp_path / "nope__PSM1_measured_cp.csv", "-o", out], out, "nope", "no such")


# ---------------------------------------------------------------- real recordings (skip when absent)

@pytest.fixture(scope="module")
def real_bag_file(realdata, tmp_path_factory):
    bag = realdata / "dvrk" / "bags" / "pitch_exp_traj_01_test_cropped.bag"
    if not bag.exists():
        pytest.skip("dVRK bag not present")
    out = tmp_path_factory.mktemp("real") / "bag.h5"
    code, stdout, stderr = run_cli("ingest", "dvrk-bag", bag, "--rate", "100", "-o", out)
    assert code == 0, stderr
    return out


def _validate_ok(path: Path) -> None:
    validate = pytest.importorskip("surgkit.data.validate")
    report = validate.validate_file(path)
    assert report.ok, report.format()


def test_real_bag(real_bag_file):
    f = open_file(real_bag_file)
    eid = "pitch_exp_traj_01_test_cropped"
    assert f.episode_ids() == [eid]
    t = f.time(eid)
    assert 3300 <= len(t) <= 3500 and 33.5 <= t[-1] <= 35.0
    a = _jattrs(f.episode_attrs(eid))
    counts = a["message_counts"]
    assert set(counts) == {f"/PSM2/{k}" for k in ("measured_cp", "measured_cv", "measured_js",
                                                  "setpoint_cp", "setpoint_js")}
    assert all(3300 <= c <= 3500 for c in counts.values())
    steps = a["median_step_s"]
    assert all(abs(s - 0.01007) < 2e-4 for s in steps.values())
    tip = f.stream(eid, "psm2_tip_m")
    assert tip.shape == (len(t), 3) and np.isfinite(tip).all()
    assert f.stream(eid, "psm2_measured_js_pos").shape == (len(t), 6)
    # independent read of the raw messages: counts match, and linear interpolation never
    # leaves the range of the raw measured_cp positions
    from rosbags.highlevel import AnyReader

    bag = Path(a["source_file"])
    raw_counts: dict[str, int] = {}
    raw_pos = []
    with AnyReader([bag]) as r:
        for c, _, data in r.messages():
            raw_counts[c.topic] = raw_counts.get(c.topic, 0) + 1
            if c.topic == "/PSM2/measured_cp":
                p = r.deserialize(data, c.msgtype).pose.position
                raw_pos.append((p.x, p.y, p.z))
    assert raw_counts == counts
    raw_pos = np.asarray(raw_pos)
    assert (tip >= raw_pos.min(0) - 1e-12).all() and (tip <= raw_pos.max(0) + 1e-12).all()
    _validate_ok(real_bag_file)


def test_real_csv_agrees_with_bag(realdata, real_bag_file, tmp_path):
    files = sorted((realdata / "dvrk" / "csv").glob("pitch_exp_traj_01_*.csv"))
    if not files:
        pytest.skip("dVRK CSV exports not present")
    out = tmp_path / "csv.h5"
    code, _, stderr = run_cli("ingest", "dvrk-csv", *files, "--rate", "100", "-o", out)
    assert code == 0, stderr
    eid = "pitch_exp_traj_01_test_cropped"
    fc, fb = open_file(out), open_file(real_bag_file)
    assert fc.n_frames(eid) == fb.n_frames(eid)
    for name in ("psm2_tip_m", "psm2_setpoint_cp_pos_m"):
        np.testing.assert_allclose(fc.stream(eid, name), fb.stream(eid, name), atol=1e-6, err_msg=name)
    qc, qb = fc.stream(eid, "psm2_quat_xyzw"), fb.stream(eid, "psm2_quat_xyzw")
    assert _same_rotation(qc, qb, 1e-6)
    np.testing.assert_allclose(fc.stream(eid, "psm2_joint_pos"), fb.stream(eid, "psm2_joint_pos"), atol=1e-5)
    _validate_ok(out)


def test_real_careslab_joint_states(realdata, tmp_path):
    bag = realdata / "dvrk" / "bags" / "careslab_psm1_joint_states_2016.bag"
    if not bag.exists():
        pytest.skip("careslab bag not present")
    out = tmp_path / "c.h5"
    code, _, stderr = run_cli("ingest", "dvrk-bag", bag, "--rate", "200", "-o", out)
    assert code == 0, stderr
    f = open_file(out)
    eid = "careslab_psm1_joint_states_2016"
    n = f.n_frames(eid)
    assert 3700 <= n <= 3900  # 19 s at 200 Hz
    js = f.stream(eid, "psm1_measured_js_pos")
    names = f.load_episode(eid, images=False).stream_attrs["psm1_measured_js_pos"]["columns"]
    assert js.shape[1] == len(names) and "outer_insertion" in names
    _validate_ok(out)
