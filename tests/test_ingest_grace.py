"""GRACE ingest: synthetic CSVs written here, bad-input cases, and every real file when present."""
import json

import numpy as np
import pytest
from conftest import run_cli

from surgkit.data import open_file
from surgkit.data.readers.grace import KINEMATIC_COLUMNS, LABELLED_COLUMNS, RAW_COLUMNS, read_grace
from surgkit.core.errors import SurgkitError


def write_grace(path, n=40, *, ts0=1000, seed=0, sx=None, dx=None):
    """A GRACE-layout CSV with known values; returns the numeric table used."""
    rng = np.random.default_rng(seed)
    kin = rng.normal(size=(n, len(KINEMATIC_COLUMNS)))
    p1, p2 = kin[:, 0:3], kin[:, 7:10]
    dist = np.linalg.norm(p1 - p2, axis=1)
    sx = sx if sx is not None else ["NH" if i % 4 < 2 else "ST" for i in range(n)]
    dx = dx if dx is not None else [["NH", "NP", "TB"][i % 3] for i in range(n)]
    lines = [",".join(LABELLED_COLUMNS)]
    for i in range(n):
        vals = [sx[i], dx[i], str(ts0 + i)] + [repr(float(v)) for v in kin[i]] + [repr(float(dist[i]))]
        lines.append(",".join(vals))
    path.write_text("\n".join(lines) + "\n")
    return kin, dist, sx, dx


def _no_leftovers(folder):
    return [p.name for p in folder.iterdir() if p.name.endswith(".tmp") or p.suffix == ".h5"]


def test_ingest_two_files_streams_labels_attrs(tmp_path):
    kin, dist, sx, dx = write_grace(tmp_path / "user2_3.csv", n=30, ts0=500)
    write_grace(tmp_path / "user4_1.csv", n=25, seed=1)
    out = tmp_path / "out" / "g.h5"
    code, stdout, err = run_cli("ingest", "grace", tmp_path / "user2_3.csv", tmp_path / "user4_1.csv", "-o", out)
    assert code == 0, err
    assert "2 episodes, 55 frames" in stdout
    f = open_file(out)
    assert f.episode_ids() == ["user2_3", "user4_1"]
    ep = f.load_episode("user2_3")
    assert ep.attrs["user"] == "2" and ep.attrs["trial"] == "3"
    assert ep.attrs["frame"] == "cart" and ep.attrs["rate_hz"] == 30.0 and ep.attrs["task"] == "suturing"
    assert ep.attrs["source_file"] == "user2_3.csv"
    np.testing.assert_allclose(ep.time_s, np.arange(30) / 30.0)
    col = {c: i for i, c in enumerate(KINEMATIC_COLUMNS)}
    # PSM1 is the right arm (DX) and owns jaw1; PSM2 the left (SX) and owns jaw2.
    np.testing.assert_array_equal(ep.streams["psm1_tip_m"], kin[:, [col["PSM1x"], col["PSM1y"], col["PSM1z"]]])
    np.testing.assert_array_equal(ep.streams["psm2_quat_xyzw"],
                                  kin[:, [col[f"PSM2_quat_{a}"] for a in "xyzw"]])
    np.testing.assert_array_equal(ep.streams["psm1_jaw_rad"], kin[:, col["jaw1_position"]])
    np.testing.assert_array_equal(ep.streams["psm2_jaw_effort"], kin[:, col["jaw2_effort"]])
    np.testing.assert_array_equal(ep.streams["psm2_angvel_radps"],
                                  kin[:, [col[f"PSM2_angularv_{a}"] for a in "xyz"]])
    np.testing.assert_array_equal(ep.streams["tool_distance_m"], dist)
    assert ep.stream_attrs["psm1_linvel_mps"]["unit"] == "m/s"
    assert ep.label_names["gesture_left"] == ["NH", "ST"]
    assert ep.label_names["gesture_right"] == ["NH", "NP", "TB"]
    names_l = np.array(ep.label_names["gesture_left"])[ep.labels["gesture_left"]]
    names_r = np.array(ep.label_names["gesture_right"])[ep.labels["gesture_right"]]
    assert list(names_l) == sx and list(names_r) == dx

    from surgkit.data.validate import validate_file

    assert validate_file(out).ok


def test_folder_input_json_summary_and_rn_alias(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    write_grace(src / "user1_1.csv", n=12, dx=["RN"] * 6 + ["NP"] * 6)
    code, stdout, err = run_cli("ingest", "grace", src, "-o", tmp_path / "g.h5", "--json")
    assert code == 0, err
    s = json.loads(stdout)
    assert s["episodes"][0]["label_counts"]["gesture_right"] == {"NH": 6, "NP": 6, "TB": 0}


def test_raw_unlabelled_export_with_ns_timestamps(tmp_path):
    rng = np.random.default_rng(3)
    n = 20
    stamps = 1_650_150_519_807_577_798 + np.cumsum(rng.integers(30_000_000, 36_000_000, n))
    kin = rng.normal(size=(n, len(KINEMATIC_COLUMNS)))
    lines = [",".join(RAW_COLUMNS)] + [",".join([str(s)] + [repr(float(v)) for v in row])
                                       for s, row in zip(stamps, kin)]
    p = tmp_path / "raw_unlabelled_abc_suture_2.csv"
    p.write_text("\n".join(lines) + "\n")
    ep = read_grace(p)
    assert ep.labels == {} and "tool_distance_m" not in ep.streams
    np.testing.assert_allclose(ep.time_s, (stamps - stamps[0]) * 1e-9, atol=1e-12)
    assert ep.attrs["user"] == "abc" and ep.attrs["trial"] == "2" and ep.attrs["frame"] == "psm_base"
    assert ep.attrs["rate_hz"] == pytest.approx(1e9 / np.median(np.diff(stamps)), rel=1e-3)


# ----------------------------------------------------------------------------- bad input

def _err_line(err):
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines[0]


def _fails(tmp_path, src, *extra):
    out = tmp_path / "bad.h5"
    code, _, err = run_cli("ingest", "grace", src, "-o", out, *extra)
    assert code == 2, err
    assert not out.exists() and not _no_leftovers(tmp_path)
    return _err_line(err)


def test_nonexistent_path(tmp_path):
    line = _fails(tmp_path, tmp_path / "nope.csv")
    assert "nope.csv" in line and "no such file" in line


def test_empty_file(tmp_path):
    (tmp_path / "user1_1.csv").write_text("")
    line = _fails(tmp_path, tmp_path / "user1_1.csv")
    assert "user1_1.csv" in line and "empty" in line


def test_header_only(tmp_path):
    (tmp_path / "user1_1.csv").write_text(",".join(LABELLED_COLUMNS) + "\n")
    assert "no data rows" in _fails(tmp_path, tmp_path / "user1_1.csv")


def test_truncated_last_row(tmp_path):
    p = tmp_path / "user1_1.csv"
    write_grace(p, n=10)
    text = p.read_text().rstrip("\n")
    p.write_text(text[: text.rfind(",", 0, len(text) - 200)] + "\n")  # cut the last row mid-way
    line = _fails(tmp_path, p)
    assert "user1_1.csv" in line and "line 11 (row 10)" in line and "truncated" in line
    # --allow-nan must not hide a short row
    assert "truncated" in _fails(tmp_path, p, "--allow-nan")


def test_missing_column(tmp_path):
    p = tmp_path / "user1_1.csv"
    write_grace(p, n=5)
    lines = p.read_text().splitlines()
    rows = [ln.split(",") for ln in lines]
    j = rows[0].index("jaw2_velocity")
    p.write_text("\n".join(",".join(r[:j] + r[j + 1:]) for r in rows) + "\n")
    line = _fails(tmp_path, p)
    assert "user1_1.csv" in line and "'jaw2_velocity'" in line and "missing column" in line


def test_non_numeric_cell_names_line_and_column(tmp_path):
    p = tmp_path / "user1_1.csv"
    write_grace(p, n=8)
    rows = [ln.split(",") for ln in p.read_text().splitlines()]
    rows[5][rows[0].index("PSM2y")] = "oops"
    p.write_text("\n".join(",".join(r) for r in rows) + "\n")
    line = _fails(tmp_path, p)
    assert "user1_1.csv" in line and "line 6 (row 5)" in line and "'PSM2y'" in line and "'oops'" in line


def test_nan_rejected_unless_allow_nan(tmp_path):
    p = tmp_path / "user1_1.csv"
    write_grace(p, n=8)
    rows = [ln.split(",") for ln in p.read_text().splitlines()]
    rows[3][rows[0].index("PSM1_linearv_z")] = ""
    p.write_text("\n".join(",".join(r) for r in rows) + "\n")
    line = _fails(tmp_path, p)
    assert "line 4 (row 3)" in line and "'PSM1_linearv_z'" in line and "--allow-nan" in line
    out = tmp_path / "ok.h5"
    code, _, err = run_cli("ingest", "grace", p, "-o", out, "--allow-nan")
    assert code == 0, err
    assert np.isnan(open_file(out).stream("user1_1", "psm1_linvel_mps")[2, 2])


def test_unknown_label_names_row_and_column(tmp_path):
    p = tmp_path / "user1_1.csv"
    write_grace(p, n=6, sx=["NH", "NH", "XX", "ST", "ST", "NH"])
    line = _fails(tmp_path, p)
    assert "line 4 (row 3)" in line and "'SX Gesture'" in line and "'XX'" in line


def test_extra_field_in_a_row(tmp_path):
    p = tmp_path / "user1_1.csv"
    write_grace(p, n=6)
    lines = p.read_text().splitlines()
    lines[2] += ",1.0"
    p.write_text("\n".join(lines) + "\n")
    line = _fails(tmp_path, p)
    assert "line 3" in line and "37 fields, expected 36" in line


def test_time_not_increasing(tmp_path):
    p = tmp_path / "user1_1.csv"
    write_grace(p, n=6)
    rows = [ln.split(",") for ln in p.read_text().splitlines()]
    rows[4][2] = rows[3][2]
    p.write_text("\n".join(",".join(r) for r in rows) + "\n")
    line = _fails(tmp_path, p)
    assert "line 5 (row 4)" in line and "'Timestamps'" in line and "does not increase" in line


def test_existing_output_refused_without_force(tmp_path):
    p = tmp_path / "user1_1.csv"
    write_grace(p, n=5)
    out = tmp_path / "g.h5"
    out.write_bytes(b"keep me")
    code, _, err = run_cli("ingest", "grace", p, "-o", out)
    assert code == 2 and "--force" in _err_line(err)
    assert out.read_bytes() == b"keep me"
    code, _, err = run_cli("ingest", "grace", p, "-o", out, "--force")
    assert code == 0, err
    assert open_file(out).n_frames("user1_1") == 5


def test_duplicate_episode_ids_refused(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    write_grace(a / "user1_1.csv", n=4)
    write_grace(b / "user1_1.csv", n=4)
    with pytest.raises(SurgkitError, match="also comes from"):
        from surgkit.data.readers.grace import ingest_grace

        ingest_grace([a, b], tmp_path / "g.h5")


# ----------------------------------------------------------------------------- real data

@pytest.mark.realdata
def test_every_real_grace_file(realdata, tmp_path):
    import pandas as pd

    from surgkit.data.validate import validate_file

    files = sorted((realdata / "grace").glob("*.csv"))
    assert files
    out = tmp_path / "grace.h5"
    code, stdout, err = run_cli("ingest", "grace", realdata / "grace", "-o", out, "--json")
    assert code == 0, err
    f = open_file(out)
    assert len(f.episode_ids()) == len(files)
    for path in files:
        df = pd.read_csv(path)  # independent read of the same file
        ep = f.load_episode(path.stem)
        assert ep.n == len(df)
        if "SX Gesture" not in df:
            assert ep.labels == {}
            continue
        for stream, column in (("gesture_left", "SX Gesture"), ("gesture_right", "DX Gesture")):
            names = np.array(ep.label_names[stream])
            got = pd.Series(names[ep.labels[stream]]).value_counts().to_dict()
            assert got == df[column].value_counts().to_dict(), (path.name, stream)
        np.testing.assert_allclose(ep.streams["tool_distance_m"], df["Distance"].to_numpy())
    report = validate_file(out)
    assert report.ok, report.format()
    code, stdout, err = run_cli("data", "info", out, "--json")
    assert code == 0, err
    info = {e["id"]: e for e in json.loads(stdout)["episodes"]}
    for path in files:
        df = pd.read_csv(path)
        assert info[path.stem]["frames"] == len(df)
        if "SX Gesture" in df:
            counts = info[path.stem]["label_counts"]
            assert counts["gesture_left"] == df["SX Gesture"].value_counts().to_dict()
            assert counts["gesture_right"] == df["DX Gesture"].value_counts().to_dict()
