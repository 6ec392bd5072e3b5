"""Fuzz inputs, one builder per reader: a small valid file of the format, then mutated.

Each builder writes its input into a fresh folder ``d`` and returns a :class:`Case`: the
``surgkit`` command line that reads it and the output that command may write.  The valid
starting points are made the way the readers' own tests make theirs (``tests/test_ingest_*``);
the mutations come from :mod:`fuzzing.fuzz_mutate`.  Image, video, bag and HDF5
starting files are built once per process and cached as bytes.
"""
from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from hypothesis import strategies as st

from fuzzing import fuzz_mutate as M


@dataclass
class Case:
    """One fuzz input: ``argv`` for ``surgkit``; ``out`` the file it may create; ``edits`` a file it edits in place."""

    argv: list[str]
    out: Path | None = None
    edits: Path | None = None
    out_dir: Path | None = None  # a folder of outputs (data frames)


def _rows(a: np.ndarray) -> list[list[str]]:
    return [[repr(float(v)) for v in r] for r in a]


def _opt(data, name: str, values: list) -> list[str]:
    """Sometimes an option with a drawn (often odd) value."""
    if data.draw(st.integers(0, 5), label=f"{name}?") != 0:
        return []
    v = data.draw(st.one_of(st.sampled_from(values), st.builds(str, st.floats(allow_nan=True, allow_infinity=True))),
                  label=name)
    return [name, str(v)]


# ------------------------------------------------------------------------------------ tables

def grace(data, d: Path) -> Case:
    from surgkit.data.readers.grace import KINEMATIC_COLUMNS, LABELLED_COLUMNS, RAW_COLUMNS

    n = data.draw(st.integers(1, 8), label="rows")
    rng = np.random.default_rng(data.draw(st.integers(0, 3), label="seed"))
    kin = rng.normal(size=(n, len(KINEMATIC_COLUMNS)))
    if data.draw(st.integers(0, 3), label="raw export") == 0:
        ts0 = 1_644_257_420_000_000_000
        rows = [list(RAW_COLUMNS)] + [[str(ts0 + 10_000_000 * i)] + r for i, r in enumerate(_rows(kin))]
    else:
        dist = np.linalg.norm(kin[:, 0:3] - kin[:, 7:10], axis=1)
        rows = [list(LABELLED_COLUMNS)] + [[["NH", "ST"][i % 2], ["NH", "NP", "TB"][i % 3], str(1000 + i)] + r
                                           + [repr(float(dist[i]))] for i, r in enumerate(_rows(kin))]
    f = d / data.draw(st.sampled_from(["user2_3.csv", "user10_1.csv", "raw_unlabelled_nic_suture_1.csv", "x.csv"]),
                      label="name")
    f.write_bytes(M.table_file(data, rows))
    out = d / "out.h5"
    return Case(["ingest", "grace", str(f), "-o", str(out)] + (["--allow-nan"] if data.draw(st.booleans()) else []),
                out=out)


def _rotations(n: int, seed: int) -> np.ndarray:
    a = 0.1 * np.arange(n) + seed
    c, s, z, o = np.cos(a), np.sin(a), np.zeros(n), np.ones(n)
    return np.stack([c, -s, z, s, c, z, z, z, o], 1)  # rotation about z, row-major


def jigsaws(data, d: Path) -> Case:
    n = data.draw(st.integers(1, 12), label="rows")
    k = np.random.default_rng(0).normal(scale=0.05, size=(n, 76))
    for i, base in enumerate((0, 19, 38, 57)):
        k[:, base + 3: base + 12] = _rotations(n, i)
    t = d / "jig" / "Suturing"
    (t / "kinematics" / "AllGestures").mkdir(parents=True)
    (t / "transcriptions").mkdir()
    kin = [[f"{v:.6f}" for v in r] + [""] for r in k]
    segs = [["1", str(max(1, n // 2)), "G1"], [str(n // 2 + 1), str(n), "G5"]] if n > 1 else [["1", "1", "G2"]]
    meta = [["Suturing_B001", "", "N", "13", "", "3", "2", "1", "2", "2", "3"]]
    which = data.draw(st.sampled_from(["kin", "kin", "tr", "meta"]), label="file")
    kb = M.table_file(data, kin, " ") if which == "kin" else M.encode(data, "\n".join(" ".join(r) for r in kin) + "\n")
    tb = M.table_file(data, segs, " ") if which == "tr" else b"".join(f"{a} {b} {g} \n".encode() for a, b, g in segs)
    mb = M.table_file(data, meta, "\t") if which == "meta" else ("\t".join(meta[0]) + "\r\n").encode()
    (t / "kinematics" / "AllGestures" / "Suturing_B001.txt").write_bytes(kb)
    (t / "transcriptions" / "Suturing_B001.txt").write_bytes(tb)
    (t / "meta_file_Suturing.txt").write_bytes(mb)
    out = d / "out.h5"
    return Case(["ingest", "jigsaws", str(d / "jig"), "-o", str(out)]
                + (["--allow-nan"] if data.draw(st.booleans()) else []), out=out)


CSV_MAP = {
    "time": {"column": "t_ms", "unit": "ms"},
    "episode": {"frame": "scene", "name_pattern": "op(?P<user>[A-Z])_(?P<trial>\\d+)",
                "attrs": {"task": "peg transfer", "operator": "{user}"}},
    "streams": {"psm1_tip_m": {"columns": ["x_mm", "y_mm", "z_mm"], "unit": "mm"},
                "psm1_jaw_rad": {"column": "jaw_deg", "unit": "deg"},
                "force": {"columns": [7], "scale": 0.5, "si_unit": "N"}},
    "labels": {"phase": {"column": "phase", "unlabelled": ["-"], "aliases": {"grab": "grasp"}},
               "gesture_right": {"column": "code", "values": "codes", "names": ["NH", "NP", "TB"]}},
}


def csv_map(data, d: Path) -> Case:
    n = data.draw(st.integers(1, 8), label="rows")
    rng = np.random.default_rng(0)
    rows = [["t_ms", "x_mm", "y_mm", "z_mm", "jaw_deg", "phase", "force_raw", "code"]]
    for i in range(n):
        rows.append([str(100 + 10 * i)] + [repr(float(v)) for v in rng.normal(size=4)]
                    + [["reach", "grasp", "-", "grab"][i % 4], repr(float(rng.normal())), str([0, 1, 2, -1][i % 4])])
    which = data.draw(st.sampled_from(["csv", "map", "map", "both"]), label="file")
    f = d / "opA_1.csv"
    mp = d / "map.toml"
    f.write_bytes(M.table_file(data, rows) if which in ("csv", "both") else
                  ("\n".join(",".join(r) for r in rows) + "\n").encode())
    doc = M.mutate_doc(data, CSV_MAP, value=M.toml_value) if which != "csv" else CSV_MAP
    text = M.to_toml(doc)
    mp.write_bytes(M.maybe_raw(data, M.encode(data, text), 2) if which != "csv" else text.encode())
    out = d / "out.h5"
    return Case(["ingest", "csv", str(f), "--map", str(mp), "-o", str(out)], out=out)


# ------------------------------------------------------------------------------------ dVRK

T0_NS = 1_700_000_000_123_456_789


def _stamps(n: int, off: int) -> list[int]:
    return [T0_NS + off + 10_000_000 * i + (i * 7919 % 3000) * 1000 for i in range(n)]


def dvrk_csv(data, d: Path) -> Case:
    n = data.draw(st.integers(1, 20), label="rows")
    files = {}
    for topic, off in (("PSM1_measured_cp", 0), ("PSM1_measured_js", 2_900_000)):
        ts = _stamps(n, off)
        if topic.endswith("cp"):
            head = ["x", "y", "z", "qx", "qy", "qz", "qw"]
            vals = [[0.1 + 0.002 * i, -0.05, 0.12, 0.0, 0.0, math.sin(0.01 * i), math.cos(0.01 * i)] for i in range(n)]
        else:
            head = [f"{p}{j}" for p in ("pos", "vel", "eff") for j in range(3)]
            vals = [[0.1 * i, 0.3, 0.1, 0.1, -0.2, 0.01, 0.5, 0.25, -1.0] for i in range(n)]
        rows = [["bag_time_s", "stamp_s"] + head]
        rows += [[f"{(t + 10**6) // 10**9}.{(t + 10**6) % 10**9:09d}", f"{t // 10**9}.{t % 10**9:09d}"]
                 + [repr(float(v)) for v in r] for t, r in zip(ts, vals)]
        files[f"rec1__{topic}.csv"] = rows
    which = data.draw(st.sampled_from(sorted(files)), label="file")
    paths = []
    for name, rows in files.items():
        if name == which and data.draw(st.integers(0, 9), label="rename") == 0:
            name = data.draw(st.sampled_from(["rec1__PSM1_measured_cv.csv", "rec1__joint_states.csv", "rec1.csv",
                                              "rec1__PSM1_measured_cp.csv", "__.csv", "rec1__dvrk_psm9_x.csv"]))
        p = d / name
        p.write_bytes(M.table_file(data, rows) if name == which else
                      ("\n".join(",".join(r) for r in rows) + "\n").encode())
        paths.append(str(p))
    out = d / "out.h5"
    extra = _opt(data, "--rate", ["0", "-1", "nan", "1e9", "1e-9", "100", "3"]) + \
        _opt(data, "--max-gap", ["0", "-1", "nan", "0.001", "1e9"]) + (["--allow-nan"] if data.draw(st.booleans()) else [])
    return Case(["ingest", "dvrk-csv", *sorted(set(paths)), "-o", str(out)] + extra, out=out)


def _bag_value(data, v: float) -> float:
    """A message field: mostly the valid value, sometimes NaN, an infinity or a huge number."""
    if data.draw(st.integers(0, 30), label="field odd") != 0:
        return v
    return float(M.number(data))


def bag(data, d: Path) -> Case:
    """A ROS1 bag (or ROS2 folder) written with rosbags from drawn messages, then maybe byte-edited."""
    ros2 = data.draw(st.integers(0, 4), label="ros2") == 0
    ts = _typestore(ros2)
    T = ts.types
    n = data.draw(st.integers(0, 12), label="messages")
    path = d / ("bag2" if ros2 else "rec.bag")
    if ros2:
        from rosbags.rosbag2 import Writer
        w, ser = Writer(path, version=9), ts.serialize_cdr
    else:
        from rosbags.rosbag1 import Writer
        w, ser = Writer(path), ts.serialize_ros1
    stamp_mode = data.draw(st.sampled_from(["ok"] * 6 + ["zero", "reverse", "huge", "same", "jump"]), label="stamps")
    with w:
        for topic, mt in (("/PSM1/measured_cp", "geometry_msgs/msg/PoseStamped"),
                          ("/PSM1/measured_js", "sensor_msgs/msg/JointState"), ("/chatter", "std_msgs/msg/String")):
            if data.draw(st.integers(0, 9), label=f"drop {topic}") == 0:
                continue
            conn = w.add_connection(topic, mt, typestore=ts)
            stamps = _stamps(n, 1_000_000)
            if stamp_mode == "zero":
                stamps = [0] * n
            elif stamp_mode == "reverse":
                stamps = stamps[::-1]
            elif stamp_mode == "huge" and n:
                stamps[-1] = 2 ** 63 - 1 - 10 ** 9
            elif stamp_mode == "same":
                stamps = [T0_NS] * n
            elif stamp_mode == "jump" and n:
                stamps[-1] += 86_400 * 10 ** 9
            for i, st_ns in enumerate(stamps):
                sec, nsec = divmod(max(st_ns, 0), 10 ** 9)
                sec = min(sec, 2 ** 31 - 1)
                time = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
                hdr = T["std_msgs/msg/Header"](**({} if ros2 else {"seq": i}), stamp=time, frame_id="Cart")
                if mt.endswith("String"):
                    msg = T[mt](data="hi")
                elif mt.endswith("PoseStamped"):
                    P, Q = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
                    a = 0.01 * i
                    msg = T[mt](header=hdr, pose=T["geometry_msgs/msg/Pose"](
                        position=P(x=_bag_value(data, 0.1 + 0.002 * i), y=-0.05, z=0.12),
                        orientation=Q(x=0.0, y=0.0, z=_bag_value(data, math.sin(a)), w=_bag_value(data, math.cos(a)))))
                else:
                    k = 3 if data.draw(st.integers(0, 20), label="joints odd") else data.draw(st.integers(0, 4))
                    names = ["a", "b", "c"][:k] if data.draw(st.integers(0, 20), label="names odd") else ["x"]
                    msg = T[mt](header=hdr, name=names, position=np.array([_bag_value(data, 0.1 * i)] * k),
                                velocity=np.zeros(data.draw(st.sampled_from([k, k, k, 0, 1]), label="nvel")),
                                effort=np.zeros(0))
                bag_ns = max(T0_NS + 10_000_000 * i + 2_000_000, 1)
                w.write(conn, bag_ns, ser(msg, mt))
    if data.draw(st.integers(0, 2), label="bytes") == 0:
        target = path / "metadata.yaml" if ros2 and data.draw(st.booleans()) else \
            (next(path.glob("*.db3"), None) if ros2 else path)
        if target is not None and target.is_file():
            target.write_bytes(M.maybe_raw(data, target.read_bytes(), 3))
    out = d / "out.h5"
    extra = _opt(data, "--rate", ["0", "-1", "nan", "1e9", "100"]) + \
        _opt(data, "--topics", ["/PSM1/measured_cp", "/nope", ",", "/chatter", "PSM1/measured_js"]) + \
        (["--allow-nan"] if data.draw(st.booleans()) else [])
    return Case(["ingest", "dvrk-bag", str(path), "-o", str(out)] + extra, out=out)


@functools.lru_cache(maxsize=2)
def _typestore(ros2: bool):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
