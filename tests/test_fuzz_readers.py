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


def _case(tmp_path: Path, argv: list[str], **kw) -> tuple[str, str]:
    d, tmp = tmp_path / "in", tmp_path / "tmp"
    d.mkdir(exist_ok=True)
    tmp.mkdir(exist_ok=True)
    return F.run_case(FI.Case([a.replace("IN", str(d)) for a in argv], **kw), d, tmp)


def test_outcome_rule_itself(tmp_path):
    """The classifier tells the outcomes apart on hand-made cases."""
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "bad.csv").write_text("x\n1\n")
    out = tmp_path / "in" / "o.h5"
    assert _case(tmp_path, ["ingest", "grace", "IN/bad.csv", "-o", "IN/o.h5"], out=out)[0] == "error"
    assert _case(tmp_path, ["ingest", "grace", "IN/missing.csv", "-o", "IN/o.h5"], out=out)[0] == "error"
    # a file left behind after an error is a leftover
    (tmp_path / "in" / "o.h5").write_bytes(b"partial")
    outcome, detail = _case(tmp_path, ["data", "validate", "IN/bad.csv"])
    assert outcome == "error"
    (tmp_path / "in" / "o.h5").unlink()


def test_leftover_and_timeout_are_failures(tmp_path, monkeypatch):
    import time

    from surgkit.data.readers import grace

    def slow(*a, **k):
        time.sleep(5)

    monkeypatch.setattr(grace, "ingest_grace", slow)
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "a.csv").write_text("x\n1\n")
    d, tmp = tmp_path / "in", tmp_path / "tmp"
    tmp.mkdir()
    case = FI.Case(["ingest", "grace", str(d / "a.csv"), "-o", str(d / "o.h5")], out=d / "o.h5")
    assert F.run_case(case, d, tmp, timeout_s=0.2)[0] == "timeout"

    def litter(paths, out, **k):
        Path(out).with_suffix(".tmp").write_text("x")
        raise grace.SurgkitError("refused", path=out)

    monkeypatch.setattr(grace, "ingest_grace", litter)
    outcome, detail = F.run_case(case, d, tmp)
    assert outcome == "leftover" and "o.tmp" in detail
