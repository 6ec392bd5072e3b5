"""Euclidean camera metrics (seed 000 Figs. 5/9): hand-worked cases."""
import numpy as np
import pytest

from surgkit.metrics import euclid


def test_summary_hand_worked():
    # errors 0.5, 1, 2, 10, 11 mm: 1 mm and 10 mm are inclusive ("at or below")
    s = euclid.summary(np.array([0.5, 1.0, 2.0, 10.0, 11.0]))
    assert s["n"] == 5
    assert s["within_1mm"] == pytest.approx(2 / 5)
    assert s["within_10mm"] == pytest.approx(4 / 5)
    assert s["median_mm"] == pytest.approx(2.0)
    assert s["max_mm"] == pytest.approx(11.0)
    assert s["mean_mm"] == pytest.approx(24.5 / 5)
    # p95 by linear interpolation between the 4th (10) and 5th (11) order statistics: 10 + 0.8
    assert s["p95_mm"] == pytest.approx(10.8)
    assert euclid.summary(np.array([]))["n"] == 0


def test_distances_are_mm_of_metre_inputs():
    d = euclid.distances_mm(np.array([[0.0, 0.0, 0.0], [0.003, 0.004, 0.0]]), np.zeros((2, 3)))
    assert d.tolist() == pytest.approx([0.0, 5.0])


def test_zoom_pan_tilt_split_hand_worked():
    keyhole = np.array([0.0, 0.0, 0.1])
    true = np.array([[0.0, 0.0, 0.0]])  # camera line: straight down the z axis
    pred = np.array([[0.003, 0.0, -0.004]])  # 4 mm further along the line, 3 mm across it
    zoom, pt = euclid.zoom_pan_tilt_mm(pred, true, keyhole)
    assert zoom[0] == pytest.approx(4.0)
    assert pt[0] == pytest.approx(3.0)
    full = euclid.full_summary(pred, true, keyhole)
    assert full["median_mm"] == pytest.approx(5.0)
    assert full["zoom"]["median_mm"] == pytest.approx(4.0) and full["pan_tilt"]["median_mm"] == pytest.approx(3.0)
    # Pythagoras holds frame by frame for any errors
    rng = np.random.default_rng(0)
    p, t = rng.normal(size=(50, 3)) * 0.01, rng.normal(size=(50, 3)) * 0.05
    z, q = euclid.zoom_pan_tilt_mm(p, t, keyhole)
    assert np.allclose(z ** 2 + q ** 2, euclid.distances_mm(p, t) ** 2)


def test_persistence_ratio():
    assert euclid.persistence_ratio(np.array([3.0, 3.0]), np.array([1.0, 1.0])) == pytest.approx(3.0)
    assert euclid.persistence_ratio(np.array([]), np.array([])) is None


def test_histogram_png_and_terminal(tmp_path):
    e = np.array([0.05, 0.2, 0.5, 0.9, 2.0, 5.0, 20.0])
    p = euclid.histogram_png(e, tmp_path / "h.png", "test")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = euclid.terminal_histogram(e)
    counts = [int(line.split()[-2].replace(",", "")) for line in text.splitlines()]
    assert sum(counts) == len(e)
    assert counts[0] == 1 and counts[2] == 2  # <= 0.1 mm: 0.05; 0.3-1 mm: 0.5 and 0.9
