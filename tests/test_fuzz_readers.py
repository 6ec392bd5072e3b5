"""Every reader, fuzzed through the real CLI (short deterministic profile; `make fuzz` runs 10,000 per reader).

The only allowed outcomes are a clean result or the one-line error with exit 2 (docs/SAFETY.md,
"Fuzzing"); a traceback, a hang, a leftover file or a changed input fails the test.
"""
from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("hypothesis")

from surgkit.bench import fuzz as F  # noqa: E402
from surgkit.bench import fuzz_inputs as FI  # noqa: E402

EXAMPLES = 40


@pytest.mark.parametrize("reader", list(F.READERS))
def test_reader_survives_fuzzing(reader):
    r = F.fuzz_reader(reader, EXAMPLES, derandomize=True)
    assert r["inputs"] == EXAMPLES
    assert r["failures"] == 0, r["first_failures"]
    # the profile reaches both sides of the rule: some inputs are read, some refused
    assert r["outcomes"].get("error", 0) > 0, r["outcomes"]
    assert r["outcomes"].get("ok", 0) > 0, r["outcomes"]


def _grace_csv(path: Path, n: int = 3) -> Path:
    from surgkit.data.readers.grace import KINEMATIC_COLUMNS, LABELLED_COLUMNS

    rows = [",".join(LABELLED_COLUMNS)]
    for i in range(n):
        rows.append(",".join(["NH", "NP", str(100 + i)] + ["0.5"] * len(KINEMATIC_COLUMNS) + ["0.0"]))
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.fixture
def case_dirs(tmp_path):
    d, tmp = tmp_path / "in", tmp_path / "tmp"
    d.mkdir()
    tmp.mkdir()
    return d, tmp


def test_outcome_rule(case_dirs, monkeypatch):
    """The classifier tells the outcomes apart on hand-made cases, through the real CLI."""
    import os

    from surgkit.core.errors import SurgkitError
    from surgkit.data.readers import grace

    d, tmp = case_dirs
    good = _grace_csv(d / "user1_1.csv")
    (d / "bad.csv").write_text("x\n1\n")
    out = d / "o.h5"
    outcome, _ = F.run_case(FI.Case(["ingest", "grace", str(good), "-o", str(out)], out=out), d, tmp)
    assert outcome == "ok" and out.exists()
    outcome, detail = F.run_case(FI.Case(["ingest", "grace", str(d / "bad.csv"), "-o", str(d / "o3.h5")]), d, tmp)
    assert outcome == "error" and detail.startswith("error: ") and "bad.csv" in detail

    def boom(*a, **k):
        raise ValueError("a bug")

    monkeypatch.setattr(grace, "ingest_grace", boom)
    outcome, detail = F.run_case(FI.Case(["ingest", "grace", str(good), "-o", str(d / "o4.h5")]), d, tmp)
    assert outcome == "crash" and "ValueError: a bug" in detail

    def noisy(*a, **k):  # a C library's line on fd 2 next to the one-line error
        os.write(2, b"libpng error: IDAT: incorrect data check\n")
        raise SurgkitError("refused", path=good)

    monkeypatch.setattr(grace, "ingest_grace", noisy)
    outcome, detail = F.run_case(FI.Case(["ingest", "grace", str(good), "-o", str(d / "o5.h5")]), d, tmp)
    assert outcome == "crash" and "libpng error" in detail


def test_leftover_modified_and_timeout_are_failures(case_dirs, monkeypatch):
    import time

    from surgkit.data.readers import grace

    d, tmp = case_dirs
    good = _grace_csv(d / "user1_1.csv")
    case = FI.Case(["ingest", "grace", str(good), "-o", str(d / "o.h5")], out=d / "o.h5")

    monkeypatch.setattr(grace, "ingest_grace", lambda *a, **k: time.sleep(5))
    assert F.run_case(case, d, tmp, timeout_s=0.2) == ("timeout", "ran past 0.2 s")

    def litter(paths, out, **k):
        Path(out).with_suffix(".tmp").write_text("x")
        raise grace.SurgkitError("refused", path=out)

    monkeypatch.setattr(grace, "ingest_grace", litter)
    outcome, detail = F.run_case(case, d, tmp)
    assert outcome == "leftover" and "o.tmp" in detail
    (d / "o.tmp").unlink()

    def touch_input(paths, out, **k):
        Path(paths[0]).write_text("changed")
        raise grace.SurgkitError("refused", path=out)

    monkeypatch.setattr(grace, "ingest_grace", touch_input)
    outcome, detail = F.run_case(case, d, tmp)
    assert outcome == "modified" and "user1_1.csv" in detail
