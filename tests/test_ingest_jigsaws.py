"""JIGSAWS ingest: a synthetic JIGSAWS tree written here, bad input, and the real Suturing trials."""
import json
import re

import numpy as np
import pytest
from conftest import run_cli
from scipy.spatial.transform import Rotation

from surgkit.data import open_file
from surgkit.data.readers.jigsaws import orthonormalise, rotmat_to_quat
from surgkit.core.errors import SurgkitError


def kinematics(n, seed=0, noise=1e-4):
    """(n, 76) JIGSAWS-layout rows: each arm's R is a perturbed rotation (as recorded data is)."""
    rng = np.random.default_rng(seed)
    k = rng.normal(scale=0.05, size=(n, 76))
    for base in (0, 19, 38, 57):
        rots = Rotation.from_rotvec(np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0)).as_matrix()
        k[:, base + 3: base + 12] = rots.reshape(n, 9) + rng.normal(scale=noise, size=(n, 9))
    return k


def write_kin(path, k):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join("".join(f"{v:14.6f}" for v in row) + " \n" for row in k))


def make_tree(root, trials=(("B", "001", 60), ("C", "002", 45)), task="Suturing"):
    """``<root>/<task>/{kinematics/AllGestures, transcriptions, meta_file_<task>.txt}``."""
    t = root / task
    data = {}
    meta = []
    for i, (u, tr, n) in enumerate(trials):
        k = kinematics(n, seed=i)
        write_kin(t / "kinematics" / "AllGestures" / f"{task}_{u}{tr}.txt", k)
        segs = [(3, 20, "G1"), (21, 40, "G5"), (41, n - 2, "G11")]
        (t / "transcriptions").mkdir(parents=True, exist_ok=True)
        (t / "transcriptions" / f"{task}_{u}{tr}.txt").write_text("".join(f"{a} {b} {g} \n" for a, b, g in segs))
        meta.append(f"{task}_{u}{tr}\t\tN\t{13 + i}\t\t3\t2\t1\t2\t2\t3")
        data[f"{task}_{u}{tr}"] = (k, segs)
    (t / f"meta_file_{task}.txt").write_text("\r\n".join(meta) + "\r\n\r\n")
    return data


def test_tree_streams_labels_meta(tmp_path):
    data = make_tree(tmp_path / "jig")
    out = tmp_path / "j.h5"
    code, stdout, err = run_cli("ingest", "jigsaws", tmp_path / "jig", "-o", out, "--json")
    assert code == 0, err
    summary = json.loads(stdout)
    assert [e["id"] for e in summary["episodes"]] == ["Suturing_B001", "Suturing_C002"]
    f = open_file(out)
    ep = f.load_episode("Suturing_B001")
    k, segs = data["Suturing_B001"]
    assert ep.n == 60 and ep.attrs["user"] == "B" and ep.attrs["trial"] == "001"
    assert ep.attrs["frame"] == "jigsaws" and ep.attrs["rate_hz"] == 30.0 and ep.attrs["task"] == "Suturing"
    assert ep.attrs["skill_level"] == "N" and ep.attrs["grs"] == 13 and ep.attrs["grs_time_and_motion"] == 1
    np.testing.assert_allclose(ep.time_s, np.arange(60) / 30)
    # slave right (columns 58-76) -> psm1, slave left (39-57) -> psm2, masters -> mtml/mtmr
    np.testing.assert_allclose(ep.streams["psm1_tip_m"], k[:, 57:60], atol=1e-6)
    np.testing.assert_allclose(ep.streams["psm2_rotmat"], k[:, 41:50], atol=1e-6)
    np.testing.assert_allclose(ep.streams["mtmr_linvel_mps"], k[:, 31:34], atol=1e-6)
    np.testing.assert_allclose(ep.streams["mtml_angvel_radps"], k[:, 15:18], atol=1e-6)
    np.testing.assert_allclose(ep.streams["psm2_jaw_rad"], k[:, 56], atol=1e-6)
    assert ep.streams["psm1_jaw_rad"].shape == (60,)
    # quaternions: scipy's conversion of the same matrices, up to the sign of q
    ref = Rotation.from_matrix(ep.streams["psm1_rotmat"].reshape(-1, 3, 3)).as_quat()
    q = ep.streams["psm1_quat_xyzw"]
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", q, ref)), 1.0, atol=1e-9)
    assert (np.einsum("ij,ij->i", q[1:], q[:-1]) > 0).all()  # sign-continuous
    # labels: 1-based inclusive segments, -1 elsewhere
    codes = ep.labels["gesture"]
    assert ep.label_names["gesture"] == [f"G{i}" for i in range(1, 16)]
    expect = np.full(60, -1)
    for a, b, g in segs:
        expect[a - 1:b] = int(g[1:]) - 1
    np.testing.assert_array_equal(codes, expect)
    assert summary["episodes"][0]["label_counts"]["gesture"]["G5"] == 20

    from surgkit.data.validate import validate_file

    assert validate_file(out).ok


def test_task_folder_flat_other_tasks_and_trial_filter(tmp_path):
    flat = tmp_path / "other_tasks"
    write_kin(flat / "Knot_Tying_D003.txt", kinematics(30, seed=5))
    write_kin(flat / "Knot_Tying_E001.txt", kinematics(25, seed=6))
    (flat / "meta_file_Knot_Tying.txt").write_text("Knot_Tying_D003\t\tE\t20\t\t3\t3\t4\t4\t3\t3\r\n")
    out = tmp_path / "k.h5"
    code, stdout, err = run_cli("ingest", "jigsaws", tmp_path, "--task", "Knot_Tying", "-o", out,
                                "--trial", "D003")
    assert code == 0, err
    f = open_file(out)
    assert f.episode_ids() == ["Knot_Tying_D003"]
    ep = f.load_episode("Knot_Tying_D003")
    assert ep.labels == {} and ep.attrs["task"] == "Knot_Tying" and ep.attrs["grs"] == 20
    # A task folder given directly works too, and a trial without a meta line only warns.
    code, _, err = run_cli("ingest", "jigsaws", flat, "--task", "Knot_Tying", "-o", tmp_path / "k2.h5")
    assert code == 0 and "Knot_Tying_E001: not in the meta file" in err


def test_missing_transcription_is_unlabelled_or_skipped(tmp_path):
    make_tree(tmp_path / "jig")
    (tmp_path / "jig" / "Suturing" / "transcriptions" / "Suturing_C002.txt").unlink()
    code, stdout, err = run_cli("ingest", "jigsaws", tmp_path / "jig", "-o", tmp_path / "a.h5")
    assert code == 0 and "no transcription" in err
    assert (open_file(tmp_path / "a.h5").labels("Suturing_C002", "gesture") == -1).all()
    code, _, err = run_cli("ingest", "jigsaws", tmp_path / "jig", "-o", tmp_path / "b.h5", "--labelled-only")
    assert code == 0 and open_file(tmp_path / "b.h5").episode_ids() == ["Suturing_B001"]


def test_irregular_whitespace_parses_the_same(tmp_path):
    """Tabs, runs of blanks and blank lines take the careful parser; values must not change."""
    from surgkit.data.readers.jigsaws import _parse_fast, read_kinematics

    k = np.round(kinematics(20, seed=9), 6)
    regular, messy = tmp_path / "regular" / "a.txt", tmp_path / "messy.txt"
    write_kin(regular, k)
    lines = []
    for i, row in enumerate(k):
        sep = "\t" if i % 3 == 0 else "   "
        lines.append(("\t" if i % 2 else "") + sep.join(f"{v:.6f}" for v in row) + (" " if i % 4 == 0 else ""))
        if i == 10:
            lines.append("")
    messy.write_text("\n".join(lines) + "\n")
    assert _parse_fast(regular) is not None and _parse_fast(messy) is None
    np.testing.assert_array_equal(read_kinematics(messy), read_kinematics(regular))
    np.testing.assert_array_equal(read_kinematics(regular), k)


def test_orthonormalise_matches_svd_and_quaternions_match_scipy():
    rng = np.random.default_rng(1)
    m = Rotation.random(200, random_state=2).as_matrix().reshape(-1, 9) + rng.normal(scale=2e-3, size=(200, 9))
    u, _, vt = np.linalg.svd(m.reshape(-1, 3, 3))
    np.testing.assert_allclose(orthonormalise(m).reshape(-1, 3, 3), u @ vt, atol=1e-12)
    q = rotmat_to_quat(m)
    ref = Rotation.from_matrix(m.reshape(-1, 3, 3)).as_quat()
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", q, ref)), 1.0, atol=1e-12)
    refl = np.diag([1.0, 1.0, -1.0]).reshape(1, 9)
    with pytest.raises(ValueError, match="determinant"):
        orthonormalise(refl)


# ----------------------------------------------------------------------------- bad input

def _fails(tmp_path, *args):
    out = tmp_path / "bad.h5"
    code, _, err = run_cli("ingest", "jigsaws", *args, "-o", out)
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err and not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    return lines[0]


def test_nonexistent_folder(tmp_path):
    assert "no such folder" in _fails(tmp_path, tmp_path / "nope")


def test_no_kinematics_for_task(tmp_path):
    make_tree(tmp_path / "jig")
    line = _fails(tmp_path, tmp_path / "jig", "--task", "Needle_Passing")
    assert "--task" in line and "Needle_Passing" in line


def test_transcription_outside_frame_range(tmp_path):
    make_tree(tmp_path / "jig")
    tr = tmp_path / "jig" / "Suturing" / "transcriptions" / "Suturing_C002.txt"
    tr.write_text("1 10 G1\n11 46 G2\n")  # the trial has 45 frames
    line = _fails(tmp_path, tmp_path / "jig")
    assert "Suturing_C002.txt" in line and "line 2" in line and "outside the kinematics frame range 1-45" in line


def test_malformed_transcription_line(tmp_path):
    make_tree(tmp_path / "jig")
    tr = tmp_path / "jig" / "Suturing" / "transcriptions" / "Suturing_B001.txt"
    tr.write_text("1 10 G1\n11 x G2\n")
    assert "line 2" in _fails(tmp_path, tmp_path / "jig")
    tr.write_text("1 10 G1\n11 20 G16\n")
    assert "unknown gesture 'G16'" in _fails(tmp_path, tmp_path / "jig")


def _kin_file(tmp_path):
    make_tree(tmp_path / "jig")
    return tmp_path / "jig" / "Suturing" / "kinematics" / "AllGestures" / "Suturing_B001.txt"


def test_empty_kinematics(tmp_path):
    p = _kin_file(tmp_path)
    p.write_text("")
    line = _fails(tmp_path, tmp_path / "jig")
    assert "Suturing_B001.txt" in line and "empty" in line


def test_truncated_kinematics(tmp_path):
    p = _kin_file(tmp_path)
    text = p.read_text()
    p.write_text(text[: len(text) - 300])  # the last row loses its last ~21 values
    line = _fails(tmp_path, tmp_path / "jig")
    assert "Suturing_B001.txt" in line and "line 60 (row 60)" in line and "truncated" in line


def test_non_numeric_kinematics(tmp_path):
    p = _kin_file(tmp_path)
    lines = p.read_text().splitlines()
    fields = lines[9].split()
    fields[40] = "abc"
    lines[9] = " ".join(fields)
    p.write_text("\n".join(lines) + "\n")
    line = _fails(tmp_path, tmp_path / "jig")
    assert "Suturing_B001.txt" in line and "line 10 (row 10), column 41" in line and "'abc'" in line


def test_nan_kinematics_rejected_unless_allow_nan(tmp_path):
    p = _kin_file(tmp_path)
    lines = p.read_text().splitlines()
    fields = lines[4].split()
    fields[2] = "nan"
    lines[4] = " ".join(fields)
    p.write_text("\n".join(lines) + "\n")
    line = _fails(tmp_path, tmp_path / "jig")
    assert "line 5 (row 5), column 3" in line and "--allow-nan" in line
    code, _, err = run_cli("ingest", "jigsaws", tmp_path / "jig", "-o", tmp_path / "ok.h5", "--allow-nan")
    assert code == 0, err
    assert np.isnan(open_file(tmp_path / "ok.h5").stream("Suturing_B001", "mtml_tip_m")[4, 2])


def test_non_rotation_matrix(tmp_path):
    p = _kin_file(tmp_path)
    k = np.loadtxt(p)
    k[7, 41:50] = 0.0  # slave left R of line 8: singular
    write_kin(p, k)
    line = _fails(tmp_path, tmp_path / "jig")
    assert "line 8 (row 8), columns 42-50" in line and "determinant" in line


def test_existing_output_refused(tmp_path):
    make_tree(tmp_path / "jig")
    out = tmp_path / "j.h5"
    out.write_text("x")
    code, _, err = run_cli("ingest", "jigsaws", tmp_path / "jig", "-o", out)
    assert code == 2 and "--force" in err and out.read_text() == "x"


def test_video_dir_must_exist(tmp_path):
    make_tree(tmp_path / "jig")
    with pytest.raises(SurgkitError, match="video"):
        from surgkit.data.readers.jigsaws import ingest_jigsaws

        ingest_jigsaws(tmp_path / "jig", tmp_path / "v.h5", video_dir=tmp_path / "novideo")


# ----------------------------------------------------------------------------- real data

@pytest.fixture(scope="module")
def real_suturing(realdata, tmp_path_factory):
    """Ingest every real Suturing trial once for this module."""
    out = tmp_path_factory.mktemp("jigsaws") / "suturing.h5"
    code, stdout, err = run_cli("ingest", "jigsaws", realdata / "jigsaws", "-o", out, "--json")
    assert code == 0, err
    return out, json.loads(stdout), realdata / "jigsaws" / "Suturing"


@pytest.mark.realdata
def test_real_suturing_frames_and_gesture_counts(real_suturing):
    out, summary, root = real_suturing
    f = open_file(out)
    kin_files = sorted((root / "kinematics" / "AllGestures").glob("Suturing_*.txt"))
    assert len(kin_files) == 23 and len(f.episode_ids()) == 23
    for kf in kin_files:
        eid = kf.stem
        n_lines = sum(1 for ln in kf.read_text().splitlines() if ln.strip())
        assert f.n_frames(eid) == n_lines
        # expected per-gesture frames straight from the transcription text
        expect: dict[str, int] = {}
        for ln in (root / "transcriptions" / kf.name).read_text().splitlines():
            if ln.strip():
                a, b, g = ln.split()
                expect[g] = expect.get(g, 0) + int(b) - int(a) + 1
        codes = f.labels(eid, "gesture")
        names = f.label_names(eid, "gesture")
        got = {names[c]: int((codes == c).sum()) for c in np.unique(codes[codes >= 0])}
        assert got == expect, eid
        assert int((codes == -1).sum()) == n_lines - sum(expect.values())


@pytest.mark.realdata
def test_real_suturing_meta_and_validate(real_suturing):
    out, summary, root = real_suturing
    f = open_file(out)
    meta = {}
    for ln in (root / "meta_file_Suturing.txt").read_text().splitlines():
        parts = ln.split()
        if parts:
            meta[parts[0]] = parts
    for eid in f.episode_ids():
        a = f.episode_attrs(eid)
        assert a["skill_level"] == meta[eid][1] and a["grs"] == int(meta[eid][2])
        assert a["user"] == re.match(r"Suturing_([A-Z])", eid).group(1)
    from surgkit.data.validate import validate_file

    report = validate_file(out)
    assert report.ok, report.format()
    code, stdout, err = run_cli("data", "info", out, "--json")
    assert code == 0, err
    info = json.loads(stdout)
    assert len(info["episodes"]) == 23
    assert sum(e["frames"] for e in info["episodes"]) == sum(e["frames"] for e in summary["episodes"])
