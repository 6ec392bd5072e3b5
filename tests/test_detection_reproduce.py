"""The report of make reproduce-detection: the three tasks pooled by object, the bars checked against
the step reports, the data digest blind to a file's creation time, and one-line errors."""
from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from surgkit.core.errors import SurgkitError
from surgkit.data.episode import Annotations, Episode, ImageStream
from surgkit.data.format import write_file
from surgkit.systems.detection import reproduce as R


def _sim(n: int, picked: int, placed: int, right: int, loc: float) -> dict:
    return {"n_objects": n, "pick_success": picked / n, "n_placed": placed, "sort_accuracy": right / placed,
            "localisation_error_mm": {"median": loc, "p95": 2 * loc}, "placement_error_mm": {"median": 1.0, "p95": 2.0},
            "sim_s_per_pick": 3.0, "wall_s_per_pick": 0.9}


def _h5(path: Path, shift: float = 0.0) -> Path:
    rgb = np.zeros((2, 32, 32, 3), np.uint8)
    rgb[:, 4:20, 4:20] = 200
    ann = Annotations(camera="main", boxes_xyxy_px=np.array([[4, 4, 20 + shift, 20]], np.float32),
                      boxes_frame=np.array([0]), boxes_class=np.array([0]), class_names=["a"])
    img = ImageStream(rgb=rgb, size_hw=np.tile([32, 32], (2, 1)), files=["a.png", "b.png"])
    ep = Episode(id="images", time_s=np.arange(2.0), images={"main": img}, annotations=ann)
    write_file(path, [ep], "test", force=True)
    return path


def test_tasks_pool_by_object():
    cl = R.closed_loop({"sort": _sim(100, 100, 100, 98, 0.7), "stack": _sim(100, 98, 98, 98, 0.6),
                        "pack": _sim(101, 101, 101, 100, 0.9)})
    assert cl["n_objects"] == 301 and cl["picked"] == 299 and cl["pick_success"] == pytest.approx(299 / 301)
    assert cl["n_placed"] == 299 and cl["sorted_right"] == 296 and cl["sort_accuracy"] == pytest.approx(296 / 299)
    assert cl["localisation_median_mm"] == 0.9  # the worst task's median


def test_content_digest_ignores_the_creation_time(tmp_path):
    a, b = _h5(tmp_path / "a.h5"), _h5(tmp_path / "b.h5")
    with h5py.File(b, "a") as f:
        f.attrs["created_utc"] = "1999-01-01T00:00:00+00:00"
    assert R.h5_content_digest(a) == R.h5_content_digest(b)
    assert R.h5_content_digest(_h5(tmp_path / "c.h5", shift=1.0)) != R.h5_content_digest(a)  # one box moved
    (tmp_path / "bad.h5").write_bytes(b"not hdf5")
    with pytest.raises(SurgkitError, match="bad.h5"):
        R.h5_content_digest(tmp_path / "bad.h5")


def test_summary_checks_the_bars(tmp_path, capsys):
    d = tmp_path
    det = {"map": 0.85, "map50": 0.98, "accuracy": 0.90, "n_images": 300, "latency_ms": {"total_cpu_ms": 25.0}}
    steps = {"map_seed1": det, "map_test": det, "calibrate": {"max_abs_error_px": 0.18},
             "raccoon": {"map": 0.4, "map50": 0.9, "accuracy": 0.8, "n_images": 6},
             "raccoon_meanbox": {"map": 0.45, "map50": 0.851, "accuracy": 0.857, "n_images": 6},
             **{f"sim_{t}": _sim(100, 100, 100, 100, 0.7) for t in R.TASKS}}
    for k, v in steps.items():
        (d / f"reproduce_detection_{k}.json").write_text(json.dumps(v))
    _h5(d / "conveyor.h5"), _h5(d / "conveyor_seed1.h5")
    rep = R.summary(d, None, d / "report.json")
    met = rep["bars_met"]
    assert met["accuracy_seed1>=0.98"] is False and met["map50_seed1>=0.97"] is True
    assert met["raccoon_map50_over_baseline>0"] is True and met["sort_accuracy>=0.99"] is True
    assert json.loads((d / "report.json").read_text())["closed_loop"]["n_objects"] == 300
    out = capsys.readouterr().out
    assert "97.4 %" in out and "accuracy_seed1>=0.98 MISSED" in out  # the paper's figure beside the measured one
    (d / "reproduce_detection_calibrate.json").write_text("{")
    with pytest.raises(SurgkitError, match="reproduce_detection_calibrate.json"):
        R.summary(d, None, d / "report.json")
