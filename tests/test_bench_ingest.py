"""surgkit bench ingest on a tiny generated JIGSAWS-like folder (no timings asserted)."""
import json

import numpy as np
from conftest import run_cli

from surgkit.bench.ingest import run


def _fake_jigsaws(root, trials=("B001", "C001"), n=80):
    kin = root / "Suturing" / "kinematics" / "AllGestures"
    tr = root / "Suturing" / "transcriptions"
    kin.mkdir(parents=True)
    tr.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for t in trials:
        x = rng.normal(size=(n, 76)) * 0.1
        a = np.linspace(0, 1, n)
        rz = np.stack([np.cos(a), -np.sin(a), 0 * a, np.sin(a), np.cos(a), 0 * a, 0 * a, 0 * a, 1 + 0 * a], 1)
        for base in (0, 19, 38, 57):  # each arm's 3x3 rotation must be a rotation
            x[:, base + 3: base + 12] = rz
        np.savetxt(kin / f"Suturing_{t}.txt", x, fmt="%.6f")
        (tr / f"Suturing_{t}.txt").write_text(f"1 30 G1\n31 {n} G2\n")
    return root


def test_bench_run_small(tmp_path):
    root = _fake_jigsaws(tmp_path / "jig")
    res = run(root, repeats=1, windows=30, window=10, profile=True)
    assert res["files"] == 2 and res["episodes"] == 2 and res["frames"] == 160 and res["rows"] == 160
    assert res["ingest"]["mb_per_s"] > 0 and res["bare_read_csv"]["mb_per_s"] > 0
    assert res["ingest_over_bare"] > 0 and isinstance(res["within_goal"], bool)
    w = res["windows"]
    assert w["n"] == 30 and w["window"] == 10 and w["columns"] == 28
    for k in ("h5py", "window_dataset", "window_dataset_warm"):
        assert w[k]["slowdown_vs_numpy"] > 0
    assert any("read_csv" in r["function"] for r in res["profile"]["top"])
    assert list(tmp_path.iterdir()) == [tmp_path / "jig"]  # the ingested file was temporary


def test_bench_cli_json_and_bad_dir(tmp_path):
    root = _fake_jigsaws(tmp_path / "jig", trials=("D001",), n=60)
    out = tmp_path / "b.json"
    code, o, err = run_cli("bench", "ingest", "--data-dir", root, "--repeats", "1", "--windows", "10",
                           "--window", "5", "--no-profile", "--json-out", out)
    assert code == 0, err
    d = json.loads(out.read_text())
    assert d["frames"] == 60 and "profile" not in d and "MB/s" in o
    # an existing result is kept unless --force, and refused before the benchmark runs
    out.write_text("keep")
    code, o, err = run_cli("bench", "ingest", "--data-dir", root, "--repeats", "1", "--windows", "10",
                           "--window", "5", "--no-profile", "--json-out", out)
    assert code == 2 and "--force" in err and out.read_text() == "keep" and "MB/s" not in o
    code, o, err = run_cli("bench", "ingest", "--data-dir", root, "--repeats", "1", "--windows", "10",
                           "--window", "5", "--no-profile", "--json-out", out, "--force")
    assert code == 0, err
    assert json.loads(out.read_text())["frames"] == 60
    code, o, err = run_cli("bench", "ingest", "--data-dir", tmp_path / "nope")
    assert code == 2 and "--data-dir" in err and "Traceback" not in err
