"""Every reader, fuzzed through the real CLI (short deterministic profile; `make fuzz` runs 10,000 per reader).

The only allowed outcomes are a clean result or the one-line error with exit 2 (docs/SAFETY.md,
"Fuzzing"); a traceback, a hang, a leftover file or a changed input fails the test.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

import pytest

pytest.importorskip("hypothesis")

from fuzzing import fuzz as F  # noqa: E402
from fuzzing import fuzz_inputs as FI  # noqa: E402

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


# -- inputs the fuzzer found, each now one line and exit 2 ------------------------------------

def _images(d: Path) -> Path:
    from fuzzing.fuzz_media import IMAGES, _image_bytes

    folder = d / "images"
    folder.mkdir()
    for stem, b in _image_bytes().items():
        (folder / f"{stem}{IMAGES[stem][2]}").write_bytes(b)
    return folder


def _coco(d: Path, doc: str) -> list[str]:
    (d / "a.json").write_text(doc)
    return ["ingest", "images", str(_images(d)), "--labels", "coco", "--ann", str(d / "a.json"), "-o", str(d / "o.h5")]


def _voc(d: Path, xml: str) -> list[str]:
    folder = _images(d)
    (d / "ann").mkdir()
    (d / "ann" / "a_small.xml").write_bytes(xml.encode())
    return ["ingest", "images", str(folder), "--labels", "voc", "--ann", str(d / "ann"), "-o", str(d / "o.h5")]


def _csv_map(d: Path, toml: str) -> list[str]:
    (d / "opA_1.csv").write_text("t,x\n0,1\n1,2\n")
    (d / "m.toml").write_text(toml)
    return ["ingest", "csv", str(d / "opA_1.csv"), "--map", str(d / "m.toml"), "-o", str(d / "o.h5")]


def _dvrk(d: Path, stamp: str) -> list[str]:
    p = d / "rec__PSM1_measured_cp.csv"
    p.write_text("stamp_s,x,y,z,qx,qy,qz,qw\n" + "".join(f"{stamp},0,0,0,0,0,0,1\n" for _ in range(3)))
    return ["ingest", "dvrk-csv", str(p), "-o", str(d / "o.h5")]


FOUND = {
    "coco entry not an object": lambda d: _coco(d, '{"images": [], "annotations": [], "categories": [true]}'),
    "coco bbox of lists": lambda d: _coco(d, '{"images": [{"id": 1, "file_name": "a_small.png"}], "categories": '
                                             '[{"id": 1, "name": "t"}], "annotations": [{"image_id": 1, '
                                             '"category_id": 1, "bbox": [[1], 2, 3, 4]}]}'),
    "coco id a list": lambda d: _coco(d, '{"images": [], "categories": [{"id": [1], "name": "t"}], "annotations": []}'),
    "voc unknown encoding": lambda d: _voc(d, '<?xml version="1.0" encoding="hatin-1"?><annotation/>'),
    "csv map pattern not text": lambda d: _csv_map(d, '[time]\nrate_hz = 10\n[episode]\nname_pattern = 5\n'
                                                      '[streams.x]\ncolumn = "x"\nunit = "m"\n'),
    "csv map key with a line break": lambda d: _csv_map(d, '[time]\nrate_hz = 10\n"a\\nb" = 1\n'),
    "dvrk stamp beyond int64 ns": lambda d: _dvrk(d, "1" * 30),
    "dvrk stamp 1e300": lambda d: _dvrk(d, "1e300"),
}


@pytest.mark.parametrize("name", list(FOUND))
def test_found_inputs_are_one_line_errors(case_dirs, name):
    d, tmp = case_dirs
    argv = FOUND[name](d)
    outcome, detail = F.run_case(FI.Case(argv, out=d / "o.h5"), d, tmp)
    assert outcome == "error", detail


def test_validate_info_frames_on_wrong_layout(case_dirs):
    import h5py

    from fuzzing.fuzz_media import _h5_bytes

    d, tmp = case_dirs
    p = d / "f.h5"
    p.write_bytes(_h5_bytes(True))
    with h5py.File(p, "r+") as h5:
        del h5["episodes/ep1/labels"]
        h5["episodes/ep1/labels"] = np.zeros(3)  # a dataset where a group belongs
        del h5["episodes/ep1/time_s"]
        h5["episodes/ep1/time_s"] = b"abc"  # a scalar where an array belongs
        del h5["mask"]
        h5["mask"] = 1
    assert F.run_case(FI.Case(["data", "validate", str(p)]), d, tmp)[0] in ("invalid", "error")
    assert F.run_case(FI.Case(["data", "info", str(p), "--json"]), d, tmp)[0] == "error"
    outcome, _ = F.run_case(FI.Case(["data", "frames", str(p), "--episode", "ep1", "--index", "0", "-o",
                                     str(d / "fr")], out_dir=d / "fr"), d, tmp)
    assert outcome in ("ok", "error")


def test_damaged_data_under_the_layout_net_is_one_error(tmp_path):
    """h5py raises OSError where HDF5 cannot decode damaged data (an attribute running past the end
    of the file, found by the fuzzer in `data info --json`): the net makes it one SurgkitError."""
    from surgkit.core.errors import SurgkitError
    from surgkit.data.h5io import LAYOUT_ERROR, layout_errors

    with pytest.raises(SurgkitError, match=LAYOUT_ERROR) as e:
        with layout_errors(tmp_path / "f.h5", lambda: "/episodes/a/streams/x"):
            raise OSError("Can't synchronously read data (address of object past end of allocation)")
    assert "\n" not in str(e.value) and "OSError" in str(e.value) and "f.h5" in str(e.value)
