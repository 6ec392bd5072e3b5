"""Generic CSV ingest with a TOML map: units, time, labels, attrs, and bad maps / bad CSVs."""
import math

import numpy as np
import pytest
from conftest import run_cli

from surgkit.data import open_file
from surgkit.data.readers.csvmap import load_map
from surgkit.core.errors import SurgkitError

MAP = """
[time]
column = "t_ms"
unit = "ms"

[episode]
frame = "scene"
name_pattern = 'op(?P<user>[A-Z])_(?P<trial>\\d+)'
[episode.attrs]
task = "peg transfer"
operator = "{user}"

[streams.psm1_tip_m]
columns = ["x_mm", "y_mm", "z_mm"]
unit = "mm"

[streams.psm1_jaw_rad]
column = "jaw_deg"
unit = "deg"

[streams.force]
columns = [7]
scale = 0.5
si_unit = "N"

[labels.phase]
column = "phase"
unlabelled = ["-"]
aliases = { grab = "grasp" }

[labels.gesture_right]
column = "code"
values = "codes"
names = ["NH", "NP", "TB"]
"""


def write_csv(path, n=12, seed=0, phases=None, codes=None):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)) * 10
    jaw = rng.uniform(0, 60, n)
    force = rng.normal(size=n)
    phases = phases or [["reach", "grasp", "-", "grab"][i % 4] for i in range(n)]
    codes = codes or [str([0, 1, 2, -1][i % 4]) for i in range(n)]
    rows = ["t_ms,x_mm,y_mm,z_mm,jaw_deg,phase,force_raw,code"]
    for i in range(n):
        x, y, z = (float(v) for v in xyz[i])
        rows.append(f"{100 + 10 * i},{x!r},{y!r},{z!r},{float(jaw[i])!r},{phases[i]},{float(force[i])!r},{codes[i]}")
    path.write_text("\n".join(rows) + "\n")
    return xyz, jaw, force


def test_map_units_time_labels_attrs(tmp_path):
    (tmp_path / "map.toml").write_text(MAP)
    xyz, jaw, force = write_csv(tmp_path / "opA_3.csv")
    write_csv(tmp_path / "opB_1.csv", seed=1, phases=["reach", "release"] * 6)
    out = tmp_path / "c.h5"
    code, stdout, err = run_cli("ingest", "csv", tmp_path / "opA_3.csv", tmp_path / "opB_1.csv",
                                "--map", tmp_path / "map.toml", "-o", out)
    assert code == 0, err
    f = open_file(out)
    assert f.episode_ids() == ["opA_3", "opB_1"]
    ep = f.load_episode("opA_3")
    assert ep.attrs["user"] == "A" and ep.attrs["trial"] == "3" and ep.attrs["operator"] == "A"
    assert ep.attrs["frame"] == "scene" and ep.attrs["task"] == "peg transfer"
    np.testing.assert_allclose(ep.time_s, np.arange(12) * 0.01)
    assert ep.attrs["rate_hz"] == pytest.approx(100.0)
    np.testing.assert_allclose(ep.streams["psm1_tip_m"], xyz / 1000)
    np.testing.assert_allclose(ep.streams["psm1_jaw_rad"], np.deg2rad(jaw))
    np.testing.assert_allclose(ep.streams["force"][:, 0], force * 0.5)
    assert ep.stream_attrs["psm1_tip_m"]["unit"] == "m" and ep.stream_attrs["force"]["unit"] == "N"
    # discovered names are shared by both files: sorted union, aliases applied, "-" unlabelled
    assert ep.label_names["phase"] == ["grasp", "reach", "release"]
    names = ep.label_names["phase"]
    got = [names[c] if c >= 0 else "-" for c in ep.labels["phase"]]
    assert got == [["reach", "grasp", "-", "grasp"][i % 4] for i in range(12)]
    np.testing.assert_array_equal(ep.labels["gesture_right"], [[0, 1, 2, -1][i % 4] for i in range(12)])
    assert f.label_names("opB_1", "phase") == names

    from surgkit.data.validate import validate_file

    assert validate_file(out).ok


def test_headerless_whitespace_with_fixed_rate(tmp_path):
    (tmp_path / "m.toml").write_text("""
[read]
sep = "whitespace"
header = false
[time]
rate_hz = 50
[episode]
id = "run_{stem}"
[streams.ecm_tip_m]
columns = [1, 2, 3]
unit = "m"
[labels.state]
column = 4
names = ["idle", "move"]
""")
    (tmp_path / "a.txt").write_text("  0.1 0.2 0.3 idle\n  0.4 0.5 0.6   move\n0.7 0.8 0.9 move\n")
    code, _, err = run_cli("ingest", "csv", tmp_path / "a.txt", "--map", tmp_path / "m.toml", "-o", tmp_path / "o.h5")
    assert code == 0, err
    ep = open_file(tmp_path / "o.h5").load_episode("run_a")
    np.testing.assert_allclose(ep.time_s, [0, 0.02, 0.04])
    np.testing.assert_allclose(ep.streams["ecm_tip_m"][2], [0.7, 0.8, 0.9])
    np.testing.assert_array_equal(ep.labels["state"], [0, 1, 1])


@pytest.mark.parametrize("body,where,what", [
    ("[time]\nrate_hz = 10\n[streams.a_m]\ncolums = ['x']\n", "streams.a_m.colums", "unknown key"),
    ("[time]\nrate_hz = 10\n[streams.a_m]\ncolumns = ['x']\nunit = 'furlong'\n", "streams.a_m.unit", "unknown unit"),
    ("[time]\nrate_hz = 10\n[streams.a_m]\ncolumns = ['x']\nunit = 'deg'\n", "streams.a_m.unit", "ends in _m"),
    ("[time]\nrate_hz = 10\n", "streams", "at least one"),
    ("[streams.a_m]\ncolumns = ['x']\nunit = 'm'\n", "time", "exactly one"),
    ("[time\nrate_hz = 10\n", "map.toml", "not valid TOML"),
    ("[time]\nrate_hz = 10\n[streams.a_m]\ncolumns = ['x']\nunit = 'm'\n[labels.g]\ncolumn = 'l'\nvalues = 'codes'\n",
     "labels.g.names", "give `names`"),
])
def test_bad_map_names_key(tmp_path, body, where, what):
    (tmp_path / "map.toml").write_text(body)
    with pytest.raises(SurgkitError) as e:
        load_map(tmp_path / "map.toml")
    assert "map.toml" in str(e.value) and where in str(e.value) and what in str(e.value)


# ----------------------------------------------------------------------------- bad CSVs

def _fails(tmp_path, csv, *extra):
    if not (tmp_path / "map.toml").exists():
        (tmp_path / "map.toml").write_text(MAP)
    out = tmp_path / "bad.h5"
    code, _, err = run_cli("ingest", "csv", csv, "--map", tmp_path / "map.toml", "-o", out, *extra)
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err and not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    return lines[0]


def test_nonexistent_csv_and_map(tmp_path):
    assert "no such file" in _fails(tmp_path, tmp_path / "nope.csv")
    write_csv(tmp_path / "opA_1.csv")
    code, _, err = run_cli("ingest", "csv", tmp_path / "opA_1.csv", "--map", tmp_path / "none.toml",
                           "-o", tmp_path / "o.h5")
    assert code == 2 and "none.toml: no such file" in err


def test_empty_csv(tmp_path):
    (tmp_path / "opA_1.csv").write_text("")
    assert "empty" in _fails(tmp_path, tmp_path / "opA_1.csv")


def test_truncated_csv(tmp_path):
    p = tmp_path / "opA_1.csv"
    write_csv(p, n=6)
    text = p.read_text().rstrip("\n")
    p.write_text(text[: text.rfind(",", 0, text.rfind(",") - 1)] + "\n")
    line = _fails(tmp_path, p)
    assert "opA_1.csv" in line and "line 7 (row 6)" in line and "truncated" in line


def test_missing_column_in_csv(tmp_path):
    p = tmp_path / "opA_1.csv"
    write_csv(p)
    p.write_text(p.read_text().replace("jaw_deg", "jaw_degrees", 1))
    line = _fails(tmp_path, p)
    assert "opA_1.csv" in line and "'jaw_deg'" in line and "missing column" in line


def test_non_numeric_and_nan_cells(tmp_path):
    p = tmp_path / "opA_1.csv"
    write_csv(p)
    rows = [r.split(",") for r in p.read_text().splitlines()]
    rows[3][2] = "n/a?"
    p.write_text("\n".join(",".join(r) for r in rows) + "\n")
    line = _fails(tmp_path, p)
    assert "line 4 (row 3), column 'y_mm'" in line and "not a number" in line
    rows[3][2] = ""
    p.write_text("\n".join(",".join(r) for r in rows) + "\n")
    assert "--allow-nan" in _fails(tmp_path, p)
    code, _, err = run_cli("ingest", "csv", p, "--map", tmp_path / "map.toml", "-o", tmp_path / "ok.h5", "--allow-nan")
    assert code == 0, err
    assert math.isnan(open_file(tmp_path / "ok.h5").stream("opA_1", "psm1_tip_m")[2, 1])


def test_bad_label_code(tmp_path):
    p = tmp_path / "opA_1.csv"
    write_csv(p, codes=["0", "1", "7"] + ["0"] * 9)
    line = _fails(tmp_path, p)
    assert "line 4 (row 3), column 'code'" in line and "'7'" in line


def test_time_column_not_increasing(tmp_path):
    p = tmp_path / "opA_1.csv"
    write_csv(p)
    p.write_text(p.read_text().replace("\n130,", "\n110,", 1))
    line = _fails(tmp_path, p)
    assert "line 5 (row 4), column 't_ms'" in line and "does not increase" in line


def test_name_pattern_mismatch(tmp_path):
    p = tmp_path / "other.csv"
    write_csv(p)
    assert "does not match name_pattern" in _fails(tmp_path, p)
