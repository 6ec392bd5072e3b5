"""Closed-loop metrics on hand-worked cases."""
import numpy as np
import pytest

from surgkit.core.geometry import CameraModel
from surgkit.sim.metrics import (combine, episode_figures, longest_run, mean_squared_jerk, path_length,
                                 tool_offset_px, tools_in_view)

CAM = CameraModel()  # 640x480, fovy 60


def test_jerk_of_a_known_cubic():
    # x(t) = a t^3 + b t^2 + c t: third derivative is 6a everywhere, so |jerk|^2 = 36 |a|^2
    dt = 0.01
    t = np.arange(200) * dt
    a = np.array([0.5, -2.0, 1.0])
    x = a * t[:, None] ** 3 + np.array([3.0, 1.0, 0.0]) * t[:, None] ** 2 + 0.2 * t[:, None]
    jerk, n = mean_squared_jerk(x, dt)
    assert n == 197
    assert jerk == pytest.approx(36.0 * float(a @ a), rel=1e-6)
    # a straight line at constant speed has no jerk
    assert mean_squared_jerk(0.3 * t[:, None] * np.ones(3), dt)[0] == pytest.approx(0.0, abs=1e-12)
    assert np.isnan(mean_squared_jerk(x[:3], dt)[0])


def test_path_length_of_a_square_and_a_still_point():
    sq = np.array([[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0], [0, 0, 0]], float)
    assert path_length(sq) == pytest.approx(0.4)
    assert path_length(np.zeros((10, 3))) == 0.0
    assert path_length(sq[:1]) == 0.0


def test_in_view_by_hand():
    # camera at the origin with OpenCV axes = world axes: looks along +z
    cam = np.zeros((1, 3))
    R = np.eye(3)[None]
    half_w = CAM.half_width_tan()  # tan of half the horizontal FOV
    tips = np.array([[[0.0, 0.0, 0.1],  # straight ahead
                      [0.0, 0.0, -0.1],  # behind
                      [0.99 * half_w, 0.0, 1.0],  # just inside the right edge
                      [1.01 * half_w, 0.0, 1.0],  # just outside
                      [0.0, -0.99 * np.tan(np.deg2rad(30)), 1.0]]])  # just inside the top edge (fovy 60)
    iv = tools_in_view(tips, cam, R, CAM)
    assert iv.tolist() == [[True, False, True, False, True]]


def test_tool_offset_px_by_hand():
    cam = np.zeros((2, 3))
    R = np.tile(np.eye(3), (2, 1, 1))
    mid = np.array([[0.01, 0.0, 0.1], [0.0, 0.0, -1.0]])
    off = tool_offset_px(mid, cam, R, CAM)
    assert off[0] == pytest.approx(CAM.fx * 0.1)  # 1 cm off-axis at 10 cm depth: fx * 0.1 px
    assert np.isnan(off[1])


def test_episode_figures_and_blind_counting():
    n = 10
    cam = np.zeros((n, 3))
    R = np.tile(np.eye(3), (n, 1, 1))
    psm1 = np.tile([0.0, 0.0, 0.1], (n, 1))
    psm2 = np.tile([0.02, 0.0, 0.1], (n, 1))
    psm2[:4] = [0.0, 0.0, -0.1]  # behind the camera for 4 frames
    psm1[2:5] = [5.0, 0.0, 0.1]  # far off to the side for frames 2..4
    blind = np.zeros(n, bool)
    blind[[0, 1, 7]] = True
    f = episode_figures(psm1, psm2, cam, cam, R, blind, 0.01, CAM)
    assert f["frames"] == 10
    assert f["frames_psm1_in_view"] == 7 and f["frames_psm2_in_view"] == 6
    # frames 2, 3: neither; frame 4: psm2 only; frames 0, 1: psm1 only; 5..9 both
    assert f["frames_any_tool_in_view"] == 8
    assert f["frames_both_tools_in_view"] == 5
    assert f["longest_no_tool_frames"] == 2
    assert f["blind_frames"] == 3
    assert f["ecm_path_m"] == 0.0
    mid = 0.5 * (psm1 + psm2)
    assert f["zoom_m"]["max"] == pytest.approx(np.linalg.norm(mid, axis=1).max())


def test_combine_pools_by_n():
    a = {"frames": 2, "frames_any_tool_in_view": 2, "frames_both_tools_in_view": 1, "frames_psm1_in_view": 2,
         "frames_psm2_in_view": 1, "blind_frames": 0, "ik_clamped_frames": 0, "ecm_jerk_n": 1, "tool_offset_n": 2,
         "longest_no_tool_frames": 0, "ecm_path_m": 0.1, "ecm_jerk": 2.0, "mean_tool_offset_px": 10.0,
         "zoom_m": {"mean": 0.1, "std": 0.0, "min": 0.1, "max": 0.1, "n": 2}}
    b = dict(a, frames=6, frames_any_tool_in_view=3, frames_both_tools_in_view=0, ecm_jerk_n=3, ecm_jerk=6.0,
             tool_offset_n=6, mean_tool_offset_px=30.0, longest_no_tool_frames=3, blind_frames=2,
             zoom_m={"mean": 0.2, "std": 0.0, "min": 0.2, "max": 0.2, "n": 6})
    t = combine([a, b])
    assert t["frames"] == 8 and t["frames_any_tool_in_view"] == 5 and t["blind_frames"] == 2
    assert t["frac_any_tool_in_view"] == pytest.approx(5 / 8)
    assert t["ecm_path_m"] == pytest.approx(0.2)
    assert t["ecm_jerk"] == pytest.approx((2 * 1 + 6 * 3) / 4)
    assert t["mean_tool_offset_px"] == pytest.approx((10 * 2 + 30 * 6) / 8)
    # pooled zoom: values 0.1 x2 and 0.2 x6
    vals = np.array([0.1] * 2 + [0.2] * 6)
    assert t["zoom_m"]["mean"] == pytest.approx(vals.mean())
    assert t["zoom_m"]["std"] == pytest.approx(vals.std())
    assert t["longest_no_tool_frames"] == 3


def test_longest_run():
    assert longest_run(np.array([0, 1, 1, 0, 1, 1, 1, 0], bool)) == 3
    assert longest_run(np.zeros(4, bool)) == 0


def test_offset_percentile_pools_episodes_exactly_to_the_bin():
    from surgkit.sim.metrics import OFFSET_BIN_PX, histogram_quantile, offset_histogram

    a = np.array([0.1, 0.2, 0.7, 3.2, np.nan])  # bins 0, 0, 1, 6; nan dropped
    assert offset_histogram(a) == [2, 1, 0, 0, 0, 0, 1]
    # 95 % of 4 offsets is 3.8 -> the 4th (3.2 px) -> its bin's upper edge, 3.5 px
    assert histogram_quantile(offset_histogram(a), 0.95) == 3.5
    assert histogram_quantile(offset_histogram(a), 0.5) == 0.5
    assert offset_histogram(np.array([1e6])) == [0] * 1279 + [1]  # the last bin takes every larger offset
    rng = np.random.default_rng(0)
    e1, e2 = rng.gamma(2.0, 3.0, 700), rng.gamma(2.0, 9.0, 300)
    figs = []
    for e in (e1, e2):
        figs.append({"frames": len(e), "frames_any_tool_in_view": 0, "frames_both_tools_in_view": 0,
                     "frames_psm1_in_view": 0, "frames_psm2_in_view": 0, "blind_frames": 0, "ik_clamped_frames": 0,
                     "ecm_jerk_n": 0, "tool_offset_n": len(e), "longest_no_tool_frames": 0, "ecm_path_m": 0.0,
                     "ecm_jerk": 0.0, "mean_tool_offset_px": float(e.mean()), "zoom_m": {"n": 0},
                     "tool_offset_hist": offset_histogram(e)})
    tot = combine(figs, width_px=640)
    exact = np.quantile(np.concatenate([e1, e2]), 0.95)
    assert exact <= tot["p95_tool_offset_px"] <= exact + OFFSET_BIN_PX
    assert tot["p95_tool_offset_frac"] == tot["p95_tool_offset_px"] / 640
    assert abs(tot["mean_tool_offset_px"] - np.concatenate([e1, e2]).mean()) < 1e-9
