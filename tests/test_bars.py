"""surgkit.core.bars and configs/camera/bars.toml (hand-worked)."""
from __future__ import annotations

import subprocess
import sys

import pytest

from conftest import REPO

from surgkit.core.bars import check_bars, load_bars
from surgkit.core.errors import SurgkitError

# the keys of data/reproduce_camera.json's bars_met before the bars moved into the manifest
CAMERA_BAR_KEYS = [
    "gru_within_1mm_test>=0.99", "gru_within_1mm_seed1>=0.99",
    "gru_active_persistence_ratio_test>=3", "gru_active_persistence_ratio_seed1>=3",
    "gru_rollout_mean_mm_test<=5", "gru_rollout_mean_mm_seed1<=5",
    "dense_pan_tilt_within_10mm_test>=0.968", "dense_pan_tilt_within_10mm_seed1>=0.968",
    "gru_streaming_ms<0.2", "dense_ms<0.05",
]


def gru(within=0.995, ratio=4.6, rollout=3.9):
    return {"within_1mm": within, "active": {"persistence_ratio": ratio}, "rollout": {"mean_mm": rollout}}


def reports(**over):
    r = {"gru_test": gru(), "gru_seed1": gru(), "dense_test": {"pan_tilt": {"within_10mm": 0.99}},
         "dense_seed1": {"pan_tilt": {"within_10mm": 0.99}}, "latency": {"gru_streaming_ms": 0.05, "dense_ms": 0.013}}
    r.update(over)
    return r


def test_camera_manifest_keeps_the_report_keys():
    bars = load_bars(REPO / "configs" / "camera" / "bars.toml")
    assert [b.label for b in bars] == CAMERA_BAR_KEYS
    met = check_bars(bars, reports())
    assert list(met) == CAMERA_BAR_KEYS and all(met.values())


def test_each_bar_compares_its_own_score():
    bars = load_bars(REPO / "configs" / "camera" / "bars.toml")
    met = check_bars(bars, reports(gru_seed1=gru(within=0.99, ratio=2.99, rollout=5.0),
                                   latency={"gru_streaming_ms": 0.2, "dense_ms": 0.049}))
    assert met["gru_within_1mm_seed1>=0.99"]             # >= at the bar
    assert not met["gru_active_persistence_ratio_seed1>=3"]
    assert met["gru_rollout_mean_mm_seed1<=5"]           # <= at the bar
    assert not met["gru_streaming_ms<0.2"]               # < at the bar fails
    assert met["dense_ms<0.05"]
    assert met["gru_within_1mm_test>=0.99"]
    # a null score (no active frames) fails its bar
    met = check_bars(bars, reports(gru_test=gru(ratio=None)))
    assert not met["gru_active_persistence_ratio_test>=3"]


def write(tmp_path, text):
    p = tmp_path / "bars.toml"
    p.write_text(text)
    return p


GOOD = '{ name = "a", report = "r", score = "x.y", op = ">=", value = 1 }'


@pytest.mark.parametrize("text,needle", [
    ("", "bar: expected a non-empty array"),
    ("bar = []\n", "bar: expected a non-empty array"),
    (f"bar = [{GOOD}]\nbars = 1\n", "bars: unknown key"),
    ('bar = [{ name = "a", report = "r", score = "x", op = "=>", value = 1 }]', "bar a: op must be one of"),
    ('bar = [{ name = "a", report = "r", score = "x", op = ">=", value = "1" }]', "bar a: value must be a number"),
    ('bar = [{ name = "a", report = "r", op = ">=", value = 1 }]', "bar a: missing score"),
    ('bar = [{ name = "a", report = "r", score = "x", op = ">=", value = 1, unit = "mm" }]', "bar a: unknown key 'unit'"),
    (f"bar = [{GOOD}, {GOOD}]", "bar a>=1: listed twice"),
    ("bar = [1]", "bar[0]: expected an inline table"),
    ("bar = [", "not valid TOML"),
])
def test_a_bad_manifest_is_one_line_naming_it(tmp_path, text, needle):
    p = write(tmp_path, text)
    with pytest.raises(SurgkitError) as e:
        load_bars(p)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(p)) and needle in msg, msg


def test_a_score_the_report_lacks_is_one_line(tmp_path):
    p = write(tmp_path, f"bar = [{GOOD}]")
    bars = load_bars(p)
    assert check_bars(bars, {"r": {"x": {"y": 1.0}}}) == {"a>=1": True}
    with pytest.raises(SurgkitError, match=r"bar a: report 'r' has no score 'x.y'"):
        check_bars(bars, {"r": {"x": {}}}, manifest=p)
    with pytest.raises(SurgkitError, match=r"bar a: no report 'r'"):
        check_bars(bars, {"q": {}}, manifest=p)
    with pytest.raises(SurgkitError, match=r"is not a number"):
        check_bars(bars, {"r": {"x": {"y": "fast"}}}, manifest=p)


def test_summary_with_a_bad_manifest_exits_2_with_one_line(tmp_path):
    p = write(tmp_path, "bar = 3\n")
    r = subprocess.run([sys.executable, "-m", "surgkit.systems.camera.eval", "summary", str(tmp_path),
                        str(tmp_path / "t0"), str(tmp_path / "out.json"), str(p)],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and r.stderr.startswith(f"error: {p}: bar:"), r.stderr
    assert not (tmp_path / "out.json").exists()
