"""MS-TCN gesture segmentation: causality, step-by-step equals whole-trial, train/eval/resume via the CLI."""
import json

import numpy as np
import pytest
import torch
from conftest import assert_ticks_equal_the_whole_trial, run_cli

from surgkit.data.format import open_file
from surgkit.systems.gestures import seqtrain as Q
from surgkit.systems.gestures.models import mstcn as M
from surgkit.systems.gestures.online import load_model

TINY = ["--model", "mstcn", "--set", "model.channels=8", "--set", "model.layers=4", "--set", "model.stages=2",
        "--set", "train.downsample=3"]


def _net(causal, seed=0, **kw):
    torch.manual_seed(seed)
    cfg = M.Config(n_features=5, n_classes=4, channels=8, layers=4, stages=3, causal=causal, **kw)
    return M.Model(cfg).eval()


def test_causal_output_ignores_the_future_and_acausal_does_not():
    x = torch.randn(1, 5, 60)
    y = x.clone()
    y[:, :, 40:] += 3.0  # change only steps 40..59
    for causal in (True, False):
        a, b = _net(causal)(x), _net(causal)(y)
        assert a.shape == (3, 1, 4, 60)
        same_past = torch.allclose(a[..., :40], b[..., :40], atol=1e-6)
        assert same_past is causal
        assert not torch.allclose(a[..., 40:], b[..., 40:])


def test_streamer_equals_the_whole_sequence():
    net = _net(True, seed=3)
    x = torch.randn(1, 5, 70)
    whole = net(x)[-1, 0].T  # (T, K)
    s = M.Streamer(net)
    steps = torch.stack([s.step(x[0, :, t]) for t in range(70)])
    torch.testing.assert_close(steps, whole, atol=1e-5, rtol=1e-5)
    s.reset()  # a reset starts over
    torch.testing.assert_close(s.step(x[0, :, 0]), whole[0], atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError):
        M.Streamer(_net(False))


def test_smoothing_loss_hand_worked():
    # two steps, one stage, two classes; logits chosen so the log-probabilities are known
    lp0, lp1 = np.log([0.5, 0.5]), np.log([0.9, 0.1])
    out = torch.tensor(np.stack([lp0, lp1]).T[None, None], dtype=torch.float32)  # (S=1, B=1, K=2, T=2)
    y = torch.tensor([[0, 0]])
    cfg = Q.SeqTrainConfig(smooth_weight=0.15, smooth_clip=4.0)
    ce = -(np.log(0.5) + np.log(0.9)) / 2
    d2 = ((lp1 - lp0) ** 2).mean()  # mean over classes of the one step difference
    assert float(Q._loss(out, y, cfg)) == pytest.approx(ce + 0.15 * d2, rel=1e-5)
    # truncation at tau^2: a huge jump costs at most 0.15 * 16
    big = torch.tensor([[[[0.0, 30.0], [0.0, -30.0]]]])
    loss = float(Q._loss(big, torch.tensor([[0, 1]]), cfg))
    ce_big = float(torch.nn.functional.cross_entropy(big[0], torch.tensor([[0, 1]])))
    assert loss <= ce_big + 0.15 * 16 + 1e-4


def test_predict_averages_phases_causally():
    net = _net(True, seed=1)
    x = np.random.default_rng(0).normal(size=(31, 5)).astype(np.float32)
    p = Q.predict(net, x, downsample=3, causal=True)
    assert p.shape == (31, 4)
    np.testing.assert_allclose(p.sum(1), 1.0, atol=1e-6)
    # frame 0 only has phase 0 started; changing later frames cannot change it
    x2 = x.copy()
    x2[1:] += 5
    np.testing.assert_allclose(Q.predict(net, x2, 3, True)[0], p[0], atol=1e-6)
    assert not np.allclose(Q.predict(_net(False, seed=1), x2, 3, False)[0], Q.predict(_net(False, seed=1), x, 3, False)[0])


def test_recipe_rejects_a_mean_origin_online():
    from surgkit.core.errors import SurgkitError

    with pytest.raises(SurgkitError, match="tip_origin"):
        Q.SeqModelRecipe(offline=False, tip_origin="mean")
    Q.SeqModelRecipe(offline=True, tip_origin="mean")


@pytest.fixture(scope="module")
def synth(suturing_h5):
    return suturing_h5


def test_train_eval_and_ticks_equal_the_whole_trial(synth, tmp_path):
    out = tmp_path / "r"
    code, o, err = run_cli("train", "gesture", "--data", synth, "--fold", "louo:1", "--out", out, "--epochs", "3",
                           "--set", "model.exclude=quat_xyzw", "--set", "model.trial_norm=running", *TINY)
    assert code == 0, err
    man = json.loads((out / "gesture_run.json").read_text())
    assert man["model"] == "mstcn" and set(man["folds"]["louo_1"]["models"]) == {"right", "left"}
    j = tmp_path / "e.json"
    code, o, err = run_cli("eval", "--metric", "f1", "--checkpoint", out, "--data", synth, "--json-out", j)
    assert code == 0, err
    res = json.loads(j.read_text())
    assert res["online"] is True and res["right"]["n"] > 0 and 0 <= res["fused"]["accuracy"] <= 1
    assert res["timing"]["n_steps"] > 0 and res["timing"]["step_ms_mean"] > 0
    assert res["bootstrap"]["fused"]["n_trials"] == 1  # one held-out trial: no interval
    assert res["worst_trial"]["fold"] == "1" and (tmp_path / "e_strip.png").stat().st_size > 1000
    # the tick-by-tick runner gives the whole-trial probabilities
    m = load_model(out / "louo_1" / "right" / "model.pt")
    assert m.sequence and m.causal and m.downsample == 3
    assert len(m.columns) == m.spec.n_features - 4 and m.module.cfg.n_features == len(m.columns)  # one arm's quaternion
    f = open_file(synth)
    eid = f.split("louo:1/test")[0]
    assert_ticks_equal_the_whole_trial(m, f, eid, 120)


def test_offline_run_is_scored_as_offline_and_refuses_ticks(synth, tmp_path):
    out = tmp_path / "off"
    code, o, err = run_cli("train", "gesture", "--data", synth, "--fold", "louo:1", "--out", out, "--epochs", "1",
                           "--offline", "--set", "model.tip_origin=mean", *TINY)
    assert code == 0, err
    j = tmp_path / "e.json"
    code, o, err = run_cli("eval", "--metric", "f1", "--checkpoint", out, "--data", synth, "--json-out", j)
    assert code == 0, err
    res = json.loads(j.read_text())
    assert res["online"] is False and res["timing"]["step_ms_mean"] is None
    from surgkit.core.errors import SurgkitError
    from surgkit.systems.gestures import seqonline as SO

    with pytest.raises(SurgkitError, match="offline"):
        SO.TickRunner(load_model(out / "louo_1" / "right" / "model.pt"))


def test_resume_continues_exactly(synth, tmp_path):
    straight, split = tmp_path / "a", tmp_path / "b"
    base = ["train", "gesture", "--data", synth, "--fold", "louo:1", "--seed", "2", *TINY]
    assert run_cli(*base, "--out", straight, "--epochs", "3")[0] == 0
    assert run_cli(*base, "--out", split, "--epochs", "2")[0] == 0
    code, o, err = run_cli(*base, "--out", split, "--epochs", "3", "--resume")
    assert code == 0, err
    for key in ("right", "left"):
        a = torch.load(straight / "louo_1" / key / "model.pt", weights_only=True)["state_dict"]
        b = torch.load(split / "louo_1" / key / "model.pt", weights_only=True)["state_dict"]
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


def test_lstm_only_options_are_refused_with_mstcn(synth, tmp_path):
    code, o, err = run_cli("train", "gesture", "--data", synth, "--out", tmp_path / "x", "--model", "mstcn",
                           "--window", "10")
    assert code == 2 and "--window" in err
    code, o, err = run_cli("train", "gesture", "--data", synth, "--out", tmp_path / "y", "--offline")
    assert code == 2 and "--offline" in err
    code, o, err = run_cli("train", "gesture", "--data", synth, "--out", tmp_path / "z", "--model", "tcn9")
    assert code == 2 and "tcn9" in err


def test_bootstrap_over_trials():
    from surgkit.systems.gestures import report as R

    t = np.array([0, 0, 1, 1, 2, 2])
    same = [(t, t.copy()) for _ in range(5)]
    b = R.bootstrap(same, seed=0, n_resamples=200)
    assert b["n_trials"] == 5 and b["accuracy"] == [1.0, 1.0] and b["edit"] == [1.0, 1.0]
    # trials of accuracy 1 and 0 half each: the interval is inside [0, 1], holds 0.5, and is seeded
    mixed = [(t, t.copy()) for _ in range(4)] + [(t, (t + 1) % 3) for _ in range(4)]
    b1, b2 = R.bootstrap(mixed, seed=3, n_resamples=300), R.bootstrap(mixed, seed=3, n_resamples=300)
    assert b1 == b2
    lo, hi = b1["accuracy"]
    assert 0.0 <= lo < 0.5 < hi <= 1.0
    assert R.bootstrap(same[:1])["accuracy"] is None


def test_mstcn_recipes_parse_and_the_online_one_is_the_default():
    from dataclasses import asdict

    from surgkit.core.config import recipe_path, resolve

    tables = {"train": Q.SeqTrainConfig, "model": Q.SeqModelRecipe}
    on = resolve(tables, config=recipe_path("gestures/mstcn_online.toml"))
    assert asdict(Q.SeqTrainConfig(**on["train"])) == asdict(Q.SeqTrainConfig())
    assert asdict(Q.SeqModelRecipe(**on["model"])) == asdict(Q.SeqModelRecipe())
    off = Q.SeqModelRecipe(**resolve(tables, config=recipe_path("gestures/mstcn_offline.toml"))["model"])
    assert off.offline and off.tip_origin == "mean"


def test_running_normalisation_is_causal_and_ends_at_the_trial_statistics():
    x = np.random.default_rng(1).normal(3.0, 2.0, size=(50, 2))
    r = Q.trial_normalise(x, "running", (np.zeros(2), np.ones(2)), prior_frames=0.0)
    t = Q.trial_normalise(x, "trial")
    np.testing.assert_allclose(r[-1], t[-1], atol=1e-5)  # the last frame has seen the whole trial
    x2 = x.copy()
    x2[30:] += 10.0
    np.testing.assert_allclose(Q.trial_normalise(x2, "running", (np.zeros(2), np.ones(2)), 0.0)[:30], r[:30])
    # a prior of k frames: frame 0 is scored against the prior blended with itself
    mu, sd = np.array([1.0, -1.0]), np.array([2.0, 0.5])
    k = 4.0
    r0 = Q.trial_normalise(x[:1], "running", (mu, sd), k)[0]
    m = (k * mu + x[0]) / (k + 1)
    v = (k * (sd ** 2 + mu ** 2) + x[0] ** 2) / (k + 1) - m ** 2
    np.testing.assert_allclose(r0, (x[0] - m) / np.sqrt(v))


def test_bootstrap_resamples_score_as_the_pooled_trials_do():
    """The per-trial sums that make the bootstrap cheap give what re-scoring each resample gives,
    and the intervals equal scipy's over the full re-scoring."""
    from scipy import stats

    from surgkit.systems.gestures import report as R

    rng = np.random.default_rng(5)
    trials = []
    for _ in range(7):
        n = int(rng.integers(20, 60))
        t = np.repeat(rng.integers(-1, 4, size=n // 5 + 1), 5)[:n]
        p = np.where(rng.random(n) < 0.7, t, rng.integers(0, 6, size=n))
        trials.append((t, p))
    trials.append((np.full(10, -1), np.zeros(10, dtype=int)))  # unlabelled throughout
    counts, edits = R.trial_counts(trials)
    for _ in range(40):
        i = rng.integers(len(trials), size=len(trials))
        ref = R.pooled_scores([trials[j] for j in i])
        np.testing.assert_allclose(R.scores_from_counts(counts[i], edits[i]), [ref[k] for k in R.BOOT_KEYS],
                                   rtol=1e-12, equal_nan=True)
    ref = stats.bootstrap((np.arange(len(trials)),), lambda i: np.array(
        [R.pooled_scores([trials[j] for j in np.asarray(i, dtype=int)])[k] for k in R.BOOT_KEYS]),
        vectorized=False, n_resamples=150, method="percentile", random_state=np.random.default_rng(2))
    got = R.bootstrap(trials, seed=2, n_resamples=150)
    for n, k in enumerate(R.BOOT_KEYS):
        np.testing.assert_allclose(got[k], [ref.confidence_interval.low[n], ref.confidence_interval.high[n]],
                                   rtol=1e-12)


def test_cosine_schedule_is_a_function_of_the_epoch():
    from surgkit.core.errors import SurgkitError
    from surgkit.systems.gestures import seqtrain as Q

    tc = Q.SeqTrainConfig(epochs=10, lr=2e-3, lr_schedule="cosine")
    lrs = [Q.epoch_lr(tc, e) for e in range(10)]
    assert lrs[0] == 2e-3 and abs(lrs[5] - 1e-3) < 1e-15 and all(a > b for a, b in zip(lrs, lrs[1:]))
    assert lrs[-1] > 0
    assert Q.epoch_lr(Q.SeqTrainConfig(epochs=10, lr=2e-3), 7) == 2e-3
    with pytest.raises(SurgkitError, match="lr_schedule"):
        Q.epoch_lr(Q.SeqTrainConfig(lr_schedule="step"), 0)


def test_an_unknown_lr_schedule_is_a_one_line_error_before_anything_is_written(synth, tmp_path):
    code, o, err = run_cli("train", "gesture", "--model", "gru", "--data", synth, "--out", tmp_path / "r",
                           "--set", "train.lr_schedule=step")
    assert code == 2 and "lr_schedule" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()
