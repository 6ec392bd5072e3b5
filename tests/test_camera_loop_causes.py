"""The closed-loop candidates (servo lag, tool speed) and the GRU-vs-teacher ratios the bars read."""
import numpy as np
import pytest

from surgkit.sim.config import SceneConfig
from surgkit.sim.replay import ToolMotion


def test_servo_lag_is_zero_with_joints_set_and_tens_of_ms_with_servos():
    from surgkit.systems.camera.loop_causes import servo_lag_ms

    lag = servo_lag_ms(SceneConfig(), seconds=1.0)
    assert lag["qpos"] < 1e-6
    # a critically damped 15 Hz joint servo on a ramp: of the order of 1 / (2 pi 15 Hz) ~ 10-21 ms
    assert 5.0 < lag["position"] < 40.0


def test_tool_speed_hand_worked():
    from surgkit.systems.camera.loop_causes import tool_speed_mps

    t = np.arange(5) * 0.01
    p1 = np.stack([np.array([0, 1, 2, 3, 4]) * 1e-3, np.zeros(5), np.zeros(5)], 1)  # 0.1 m/s
    p2 = np.stack([np.zeros(5), np.array([0, 0, 3, 3, 3]) * 1e-3, np.zeros(5)], 1)  # 0, 0.3, 0, 0 m/s
    s = tool_speed_mps(ToolMotion(t_s=t, psm1=p1, psm2=p2))
    assert s["n"] == 4 and s["max"] == pytest.approx(0.3) and s["p50"] == pytest.approx(0.1)
    # episodes pool tick by tick: 0.1, 0.3, 0.1, 0.1 from the moving one and 4 zeros from a still one
    still = ToolMotion(t_s=t, psm1=np.zeros((5, 3)), psm2=np.zeros((5, 3)))
    pooled = tool_speed_mps([ToolMotion(t_s=t, psm1=p1, psm2=p2), still])
    assert pooled["n"] == 8 and pooled["max"] == pytest.approx(0.3) and pooled["p50"] == pytest.approx(0.05)


def test_versus_teacher_ratios_and_both_tools_margin():
    from surgkit.systems.camera.reproduce_closed_loop import versus_teacher

    teacher = {"mean_tool_offset_px": 4.0, "p95_tool_offset_px": 8.0, "ecm_path_m": 0.5, "zoom_m": {"mean": 0.1},
               "frac_both_tools_in_view": 0.95, "frac_any_tool_in_view": 1.0, "blind_frames": 0, "frames": 10}
    gru = {**teacher, "mean_tool_offset_px": 6.0, "p95_tool_offset_px": 20.0, "ecm_path_m": 0.25,
           "zoom_m": {"mean": 0.12}, "frac_both_tools_in_view": 0.93}
    c = versus_teacher(gru, teacher)
    assert c["offset_ratio"] == 1.5 and c["p95_offset_ratio"] == 2.5 and c["path_ratio"] == 0.5
    assert c["zoom_ratio"] == pytest.approx(1.2)
    assert c["both_tools_margin"] == pytest.approx(0.93 - 0.90)  # the bar is min(90 %, the teacher's 95 %)
    c = versus_teacher({**gru, "frac_both_tools_in_view": 0.80}, {**teacher, "frac_both_tools_in_view": 0.85})
    assert c["both_tools_margin"] == pytest.approx(-0.05)
    assert versus_teacher(gru, {**teacher, "ecm_path_m": 0.0})["path_ratio"] is None


def test_closed_loop_bars_manifest_reads_every_source():
    from surgkit.core.bars import check_bars, load_bars
    from surgkit.core.config import recipe_path

    bars = load_bars(recipe_path("camera/closed_loop_bars.toml"))
    sources = ("synthetic", "grace", "dvrk_bag", "jigsaws")
    assert {b.report for b in bars} == set(sources)
    good = {"offset_ratio": 1.5, "path_ratio": 1.0, "both_tools_margin": 0.01, "frac_any_tool_in_view": 1.0,
            "blind_frames": 0}
    met = check_bars(bars, {s: good for s in sources})
    assert all(met.values())
    met = check_bars(bars, {s: {**good, "path_ratio": 0.5} for s in sources})
    assert not met["synthetic_path_ratio_min>=0.6"] and met["synthetic_path_ratio_max<=1.6"]


def test_jigsaws_trials_are_each_surgeons_first(tmp_path):
    from surgkit.systems.camera.reproduce_closed_loop import jigsaws_trials

    d = tmp_path / "Suturing" / "kinematics" / "AllGestures"
    d.mkdir(parents=True)
    for t in ("C002", "B003", "C001", "B002", "E005"):
        (d / f"Suturing_{t}.txt").write_text("")
    assert jigsaws_trials(tmp_path) == ["B002", "C001", "E005"]
    assert jigsaws_trials(tmp_path / "nowhere") == []
