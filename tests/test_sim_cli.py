"""`surgkit sim camera`: the happy path and bad input -> exit 2 with one line."""
import json

import numpy as np
import pytest
from conftest import run_cli

from surgkit.data.format import Episode, write_file


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("simcli")
    eps = []
    for k in range(2):
        n = 60
        t = np.arange(n) * 0.01
        p1 = np.stack([0.03 + 0.01 * np.sin(t + k), 0.01 * np.cos(t), 0.02 + 0 * t], 1)
        p2 = np.stack([-0.03 + 0.01 * np.sin(2 * t), 0.01 * np.sin(t), 0.02 + 0 * t], 1)
        eps.append(Episode(id=f"ep{k}", time_s=t, streams={"psm1_tip_m": p1, "psm2_tip_m": p2},
                           attrs={"frame": "scene", "rate_hz": 100}))
    return write_file(d / "motion.h5", eps, "test", splits={"test": ["ep1"]})


def _err_line(err):
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def test_static_all_episodes(tmp_path, data):
    out = tmp_path / "o.json"
    code, stdout, err = run_cli("sim", "camera", "--controller", "static", "--data", data, "--json-out", out)
    assert code == 0, err
    r = json.loads(out.read_text())
    assert r["n_episodes"] == 2 and [e["episode"] for e in r["episodes"]] == ["ep0", "ep1"]
    assert r["frames"] == 120 == sum(e["frames"] for e in r["episodes"]) == r["n"]
    for key in ("frames_any_tool_in_view", "frames_both_tools_in_view", "ecm_path_m", "ecm_jerk",
                "mean_tool_offset_px", "zoom_m", "blind_frames", "ticks_per_s"):
        assert key in r and all(key in e for e in r["episodes"])
    assert r["frames_any_tool_in_view"] == sum(e["frames_any_tool_in_view"] for e in r["episodes"])
    assert r["ecm_path_m"] < 1e-9 and r["blind_frames"] == 0
    assert "static" in stdout
    # the output exists now: refused without --force
    code, _, err = run_cli("sim", "camera", "--controller", "static", "--data", data, "--json-out", out)
    assert code == 2 and "--force" in _err_line(err)


def test_split_and_seconds(tmp_path, data):
    out = tmp_path / "o.json"
    code, _, err = run_cli("sim", "camera", "-c", "static", "--data", data, "--split", "test",
                           "--seconds", "0.3", "--json-out", out, "--scope", "30", "--actuation", "qpos")
    assert code == 0, err
    r = json.loads(out.read_text())
    assert [e["episode"] for e in r["episodes"]] == ["ep1"] and r["frames"] == 31
    assert r["scene"]["scope_deg"] == 30.0 and r["scene"]["actuation"] == "qpos"


def test_list_controllers():
    code, out, _ = run_cli("sim", "camera", "--list-controllers")
    assert code == 0
    names = [ln.split()[0] for ln in out.strip().splitlines()]
    assert "static" in names


@pytest.mark.parametrize("args,needle", [
    (["--controller", "nope"], "unknown controller"),
    (["--controller", "static", "--episode", "ep9"], "ep9"),
    (["--controller", "static", "--split", "nosuch"], "no split"),
    (["--controller", "static", "--checkpoint", "{tmp}/missing_run"], "no checkpoint"),
    (["--controller", "static", "--scope", "45"], "scope"),
    (["--controller", "static", "--seconds", "-1"], "seconds"),
    (["--controller", "static", "--actuation", "torque"], "actuation"),
    (["--controller", "static", "--video-size", "big"], "WIDTHxHEIGHT"),
    (["--controller", "static", "--gru-history", "setpoint"], "--gru-history is for --controller gru"),
])
def test_bad_input_exits_2(tmp_path, data, args, needle):
    out = tmp_path / "o.json"
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    code, _, err = run_cli("sim", "camera", "--data", data, "--json-out", out, *args)
    assert code == 2
    assert needle in _err_line(err)
    assert not out.exists()


def test_missing_data_file_and_learned_controller_without_checkpoint(tmp_path, data):
    out = tmp_path / "o.json"
    code, _, err = run_cli("sim", "camera", "-c", "static", "--data", tmp_path / "nope.h5", "--json-out", out)
    assert code == 2 and "nope.h5" in _err_line(err)
    from surgkit.models.registry import controllers
    CONTROLLERS = controllers()

    if "dense" in CONTROLLERS:
        code, _, err = run_cli("sim", "camera", "-c", "dense", "--data", data, "--json-out", out)
        assert code == 2 and "checkpoint" in _err_line(err)
    # a corrupt checkpoint file
    bad = tmp_path / "run"
    bad.mkdir()
    (bad / "model.pt").write_bytes(b"not a checkpoint")
    if "gru" in CONTROLLERS:
        code, _, err = run_cli("sim", "camera", "-c", "gru", "--checkpoint", bad, "--data", data, "--json-out", out)
        assert code == 2 and "checkpoint" in _err_line(err)
    assert not out.exists()


def test_three_frame_episode_gives_strict_json(tmp_path, data):
    out = tmp_path / "o.json"
    code, stdout, err = run_cli("sim", "camera", "-c", "static", "--data", data, "--episode", "ep0",
                                "--seconds", "0.02", "--json-out", out)
    assert code == 0, err
    def no_nan(c):
        raise AssertionError(f"non-standard JSON constant {c}")
    r = json.loads(out.read_text(), parse_constant=no_nan)
    assert r["frames"] == 3 and r["ecm_jerk"] is None and r["ecm_jerk_n"] == 0
    assert "n/a" in stdout


def test_workers_give_the_same_json_as_one(tmp_path, data):
    outs = []
    for w in (1, 2):
        out = tmp_path / f"w{w}.json"
        code, _, err = run_cli("sim", "camera", "--controller", "autocamera", "--data", data, "--json-out", out,
                               "--workers", w)
        assert code == 0, err
        outs.append(json.loads(out.read_text()))
    assert outs[0]["workers"] == 1 and outs[1]["workers"] == 2
    assert outs[0]["ecm_path_m"] > 0  # the camera moved, so equal figures are not trivially equal
    from surgkit.sim.metrics import without_timings

    assert without_timings(outs[0]) == without_timings(outs[1])
