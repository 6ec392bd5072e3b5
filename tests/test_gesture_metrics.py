"""Gesture metrics: frame-wise against scikit-learn, segmental against a hand-worked case."""
import numpy as np
import pytest
from sklearn.metrics import accuracy_score, confusion_matrix, f1_score

from surgkit.metrics import classification as C


def test_frame_metrics_match_sklearn():
    rng = np.random.default_rng(0)
    for _ in range(5):
        t = rng.integers(0, 4, 300)
        p = np.where(rng.random(300) < 0.6, t, rng.integers(0, 4, 300))
        assert C.accuracy(t, p) == pytest.approx(accuracy_score(t, p))
        assert C.macro_f1(t, p) == pytest.approx(f1_score(t, p, average="macro"))
        cm = confusion_matrix(t, p, labels=range(4), normalize="true")
        np.testing.assert_allclose(C.normalised_confusion(t, p, 4), cm)


def test_macro_f1_with_absent_class_matches_sklearn_default():
    t = np.array([0, 0, 1, 1, 1, 0])
    p = np.array([0, 2, 1, 1, 0, 0])  # class 2 predicted but never true
    assert C.macro_f1(t, p) == pytest.approx(f1_score(t, p, average="macro"))


def test_unlabelled_frames_are_ignored():
    t = np.array([0, -1, 1, 1, -1])
    p = np.array([0, 1, 1, 0, 0])
    assert C.accuracy(t, p) == pytest.approx(accuracy_score([0, 1, 1], [0, 1, 0]))
    assert C.frame_scores(t, p, 2)["n"] == 3


def test_edit_and_f1_at_k_hand_worked():
    # truth: 0000 1111 22 -> segments (0:0-4) (1:4-8) (2:8-10)
    t = np.array([0, 0, 0, 0, 1, 1, 1, 1, 2, 2])
    # pred: 0 11 0 111 222 -> (0:0-1) (1:1-3) (0:3-4) (1:4-7) (2:7-10)
    p = np.array([0, 1, 1, 0, 1, 1, 1, 2, 2, 2])
    # segment labels [0,1,0,1,2] vs [0,1,2]: two deletions -> 1 - 2/5
    assert C.edit_score(t, p) == pytest.approx(0.6)
    # IoUs: (0:0-1) vs truth 0 = 1/4 (TP at 10 and 25, FP at 50); (1:1-3) no overlap -> FP;
    # (0:3-4) = 1/4 but truth 0 already matched -> FP; (1:4-7) = 3/4 TP; (2:7-10) = 2/3 TP
    assert C.f1_counts(t, p, 0.10) == (3, 2, 0)
    assert C.f1_counts(t, p, 0.25) == (3, 2, 0)
    assert C.f1_counts(t, p, 0.50) == (2, 3, 1)
    s = C.segmental_scores([(t, p)])
    assert s["f1@10"] == pytest.approx(0.75)  # P = 3/5, R = 1
    assert s["f1@25"] == pytest.approx(0.75)
    assert s["f1@50"] == pytest.approx(2 * 0.4 * (2 / 3) / (0.4 + 2 / 3))  # P = 2/5, R = 2/3


def test_segmental_aggregation_pools_counts_and_averages_edit():
    t1, p1 = np.array([0, 0, 1, 1]), np.array([0, 0, 1, 1])  # perfect: edit 1, TP 2
    t2, p2 = np.array([0, 0, 0, 0]), np.array([1, 1, 1, 1])  # all wrong: edit 0, FP 1, FN 1
    s = C.segmental_scores([(t1, p1), (t2, p2)])
    assert s["edit"] == pytest.approx(0.5)
    assert s["f1@50"] == pytest.approx(C.f1_from_counts(2, 1, 1))
    assert s["n_trials"] == 2


def test_mean_std_skips_nan():
    ms = C.mean_std([0.5, float("nan"), 0.7])
    assert ms["mean"] == pytest.approx(0.6) and ms["n_folds"] == 2
