"""The GRU + refinement gesture model: causality, streaming, padded batches, CLI train/eval."""
import json

import numpy as np
import pytest
import torch
from conftest import assert_ticks_equal_the_whole_trial, run_cli

from surgkit.data.format import open_file
from surgkit.systems.gestures import seqtrain as Q
from surgkit.systems.gestures.models import gru as R
from surgkit.systems.gestures.models import mstcn as M
from surgkit.systems.gestures.online import load_model

TINY = ["--model", "gru", "--set", "model.rnn_hidden=8", "--set", "model.channels=8", "--set", "model.layers=3",
        "--set", "model.stages=2", "--set", "train.downsample=3"]


def _net(causal, seed=0):
    torch.manual_seed(seed)
    return R.Model(R.Config(n_features=5, n_classes=4, rnn_hidden=8, channels=8, layers=3, stages=3,
                            causal=causal)).eval()


def test_causal_output_ignores_the_future_and_bidirectional_does_not():
    x = torch.randn(1, 5, 50)
    y = x.clone()
    y[:, :, 30:] -= 2.0
    for causal in (True, False):
        a, b = _net(causal)(x), _net(causal)(y)
        assert a.shape == (3, 1, 4, 50)
        assert torch.allclose(a[..., :30], b[..., :30], atol=1e-6) is causal
        assert not torch.allclose(a[..., 30:], b[..., 30:])


def test_streamer_equals_the_whole_sequence():
    net = _net(True, seed=2)
    x = torch.randn(1, 5, 40)
    whole = net(x)[-1, 0].T
    s = R.Streamer(net)
    torch.testing.assert_close(torch.stack([s.step(x[0, :, t]) for t in range(40)]), whole, atol=1e-5, rtol=1e-5)
    s.reset()
    torch.testing.assert_close(s.step(x[0, :, 0]), whole[0], atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError):
        R.Streamer(_net(False))


@pytest.mark.parametrize("make", [lambda c: _net(c, seed=4),
                                  lambda c: M.Model(M.Config(n_features=5, n_classes=4, channels=8, layers=3,
                                                             stages=2, causal=c)).eval()])
@pytest.mark.parametrize("causal", [True, False])
def test_a_padded_batch_gives_each_trial_its_own_outputs(make, causal):
    torch.manual_seed(5)
    net = make(causal)
    a, b = np.random.default_rng(1).normal(size=(23, 5)), np.random.default_rng(2).normal(size=(37, 5))
    x, y, lengths = Q._pad([a, b], [np.zeros(23, int), np.ones(37, int)])
    assert x.shape == (2, 5, 37) and lengths.tolist() == [23, 37]
    assert (y[0, 23:] == -1).all() and (y[1] == 1).all()
    out = net(x, lengths)
    alone = net(torch.from_numpy(a.T[None]).float())
    torch.testing.assert_close(out[:, 0, :, :23], alone[:, 0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out[:, 1], net(torch.from_numpy(b.T[None]).float())[:, 0], atol=1e-5, rtol=1e-5)


def test_train_eval_and_ticks_equal_the_whole_trial(suturing_h5, tmp_path):
    out = tmp_path / "r"
    code, o, err = run_cli("train", "gesture", "--data", suturing_h5, "--fold", "louo:1", "--out", out,
                           "--epochs", "2", "--set", "train.batch=2", "--set", "train.padded=true", *TINY)
    assert code == 0, err
    man = json.loads((out / "gesture_run.json").read_text())
    assert man["model"] == "gru" and man["train_config"]["padded"] is True
    m = load_model(out / "louo_1" / "right" / "model.pt")
    assert isinstance(m.module, R.Model) and m.causal and m.module.cfg.rnn_hidden == 8
    j = tmp_path / "e.json"
    code, o, err = run_cli("eval", "--metric", "f1", "--checkpoint", out, "--data", suturing_h5, "--json-out", j)
    assert code == 0, err
    res = json.loads(j.read_text())
    assert res["online"] is True and res["right"]["n"] > 0 and res["timing"]["step_ms_mean"] > 0
    f = open_file(suturing_h5)
    eid = f.split("louo:1/test")[0]
    assert_ticks_equal_the_whole_trial(m, f, eid, 90)


def test_offline_gru_trains_and_reports_offline(suturing_h5, tmp_path):
    out = tmp_path / "off"
    code, o, err = run_cli("train", "gesture", "--data", suturing_h5, "--fold", "louo:1", "--out", out,
                           "--epochs", "1", "--offline", *TINY)
    assert code == 0, err
    m = load_model(out / "louo_1" / "left" / "model.pt")
    assert not m.causal and len(m.module.bwd) == len(m.module.fwd) > 0
    j = tmp_path / "e.json"
    code, o, err = run_cli("eval", "--metric", "f1", "--checkpoint", out, "--data", suturing_h5, "--json-out", j)
    assert code == 0, err
    assert json.loads(j.read_text())["online"] is False


def test_without_a_config_each_model_trains_with_its_recipe_file():
    from dataclasses import asdict

    from surgkit.core.config import recipe_path, resolve

    tables = {"train": Q.SeqTrainConfig, "model": Q.SeqModelRecipe}
    for mode in ("online", "offline"):
        r = resolve(tables, config=recipe_path(f"gestures/gru_{mode}.toml"))
        tc, rec = Q.SeqTrainConfig(**r["train"]), Q.SeqModelRecipe(**r["model"])
        assert rec.offline is (mode == "offline") and tc.padded and tc.batch > 1
        # the file's normalisation is what "auto" picks for its mode
        auto = Q.SeqModelRecipe(offline=rec.offline)
        assert (rec.tip_origin, rec.trial_norm) == (auto.tip_origin, auto.trial_norm)
        # and the MS-TCN files equal the dataclass defaults of their mode
        m = Q.SeqModelRecipe(**resolve(tables, config=recipe_path(f"gestures/mstcn_{mode}.toml"))["model"])
        assert asdict(m) == asdict(auto)


def test_an_unknown_model_is_one_line_exit_2(suturing_h5, tmp_path):
    code, o, err = run_cli("train", "gesture", "--data", suturing_h5, "--out", tmp_path / "x", "--model", "tcnn")
    assert code == 2 and "unknown gesture model 'tcnn'" in err and "gru" in err
