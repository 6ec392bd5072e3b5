"""The shared training engine: lr schedule, EMA, selection, resume state, curves, time budget."""
import copy
import math

import numpy as np
import pytest
import torch

from surgkit.core.errors import SurgkitError
from surgkit.train import engine as E


def _model(seed=0):
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4), torch.nn.Linear(4, 1))


def _steps(model, opt, n, seed=1):
    g = torch.Generator().manual_seed(seed)
    for _ in range(n):
        x = torch.randn(8, 3, generator=g)
        loss = model(x).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_geometric_lr_runs_from_lr_to_lr_final():
    kw = dict(lr=1e-3, lr_final=1e-5, epochs=5)
    assert E.geometric_lr(1, **kw) == 1e-3
    assert math.isclose(E.geometric_lr(5, **kw), 1e-5)
    assert math.isclose(E.geometric_lr(3, **kw), 1e-4)
    assert E.geometric_lr(9, **kw) == E.geometric_lr(5, **kw)  # past the plan: stays at the end
    assert E.geometric_lr(4, lr=2e-3, lr_final=0.0, epochs=5) == 2e-3
    opt = torch.optim.SGD(_model().parameters(), lr=1.0)
    E.set_lr(opt, 0.25)
    assert all(g["lr"] == 0.25 for g in opt.param_groups)


def test_ema_matches_the_written_out_average_and_swaps_back():
    decay = 0.9
    a, b = _model(), _model()
    opt_a, opt_b = torch.optim.Adam(a.parameters(), 1e-2), torch.optim.Adam(b.parameters(), 1e-2)
    ema = E.EMA(a, opt_a, decay)
    ref = {k: v.detach().clone() for k, v in b.state_dict().items()}
    live = dict(b.state_dict(keep_vars=True))

    def hand(*_):
        with torch.no_grad():
            for k, v in live.items():
                if v.dtype.is_floating_point:
                    ref[k].mul_(decay).add_(v.detach(), alpha=1.0 - decay)
    opt_b.register_step_post_hook(hand)
    _steps(a, opt_a, 5)
    _steps(b, opt_b, 5)
    for k in ref:
        assert torch.equal(ema.weights[k], ref[k]), k
    before = copy.deepcopy(a.state_dict())
    with E.averaged(ema) as m:
        assert torch.equal(m[0].weight, ref["0.weight"])
    for k, v in a.state_dict().items():
        assert torch.equal(v, before[k])  # the live weights are back
    with E.averaged(None):
        pass
    with pytest.raises(SurgkitError):
        E.EMA(a, opt_a, 1.0)


def test_selector_min_max_patience_and_copy():
    m = _model()
    s = E.Selector("min", patience=2, min_delta=0.1)
    w0 = m[0].weight.detach().clone()
    assert s.update(1.0, 1, m.state_dict()) and s.best_epoch == 1
    with torch.no_grad():
        m[0].weight.add_(1.0)
    assert torch.equal(s.best_state["0.weight"], w0)  # a copy, not a view
    assert not s.update(0.95, 2, m.state_dict())  # not better by more than min_delta
    assert not s.stopped
    assert not s.update(2.0, 3, m.state_dict()) and s.stopped and s.best == 1.0
    h = E.Selector("max", patience=1)
    assert h.best_state is None
    assert h.update(0.5, 1, {}) and not h.update(0.5, 2, {}) and h.stopped
    assert E.Selector("min", initial_state=m.state_dict()).best_state is not None


def test_train_state_round_trips_through_weights_only_load(tmp_path):
    model = _model()
    opt = torch.optim.Adam(model.parameters(), 1e-2)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, patience=1)
    ema = E.EMA(model, opt, 0.5)
    sel = E.Selector("max", patience=3)
    rng = np.random.default_rng(4)
    _steps(model, opt, 3)
    sched.step(1.0)
    sel.update(0.7, 1, ema.weights)
    rng.random(5)
    st = E.train_state(epoch=1, history=[{"epoch": 1, "loss": 0.5}], optimizer=opt, model=model, scheduler=sched,
                       selector=sel, ema=ema, np_rng=rng, train_s=1.5)
    E.check_plain(st)
    torch.save(st, tmp_path / "s.pt")
    back = torch.load(tmp_path / "s.pt", weights_only=True)
    expect_np = rng.random(3)
    expect_torch = torch.rand(3)

    model2 = _model(seed=9)
    opt2 = torch.optim.Adam(model2.parameters(), 1e-2)
    sched2 = torch.optim.lr_scheduler.ReduceLROnPlateau(opt2, patience=1)
    ema2, sel2, rng2 = E.EMA(model2, opt2, 0.5), E.Selector("max", patience=3), np.random.default_rng(0)
    ep, hist = E.restore_train_state(back, optimizer=opt2, model=model2, scheduler=sched2, selector=sel2,
                                     ema=ema2, np_rng=rng2)
    assert ep == 1 and hist == [{"epoch": 1, "loss": 0.5}] and back["train_s"] == 1.5
    assert sel2.best == 0.7 and sel2.best_epoch == 1 and sel2.bad_epochs == 0
    assert np.array_equal(rng2.random(3), expect_np) and torch.equal(torch.rand(3), expect_torch)
    for k, v in model.state_dict().items():
        assert torch.equal(model2.state_dict()[k], v) and torch.equal(ema2.weights[k], ema.weights[k])
    assert sched2.state_dict() == sched.state_dict()
    with pytest.raises(SurgkitError, match="lacks scheduler"):
        E.restore_train_state({k: v for k, v in back.items() if k != "scheduler"}, optimizer=opt2,
                              scheduler=sched2)
    with pytest.raises(TypeError, match="numpy"):
        E.check_plain({"a": [np.zeros(2)]})


def test_csv_and_curves_are_written_atomically(tmp_path):
    rows = [{"epoch": 1, "train_loss": 0.5, "val_loss": 0.25, "lr": 1e-3}, {"epoch": 2, "train_loss": 0.125}]
    E.write_csv(tmp_path / "loss.csv", rows, ["epoch", "train_loss", "val_loss", "lr"], {"lr": ".2e"})
    assert (tmp_path / "loss.csv").read_text() == \
        "epoch,train_loss,val_loss,lr\n1,0.5,0.25,1.00e-03\n2,0.125,,\n"
    E.plot_curves(tmp_path / "loss.png", rows, [E.Curve("train_loss", "train", "tab:red"),
                                                 E.Curve("val_loss", "validation")],
                  ylabel="loss", title="t", logy=True, figsize=(6, 4))
    assert (tmp_path / "loss.png").read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["loss.csv", "loss.png"]  # no temporary left


def test_progress_lines_and_time_budget():
    lines = []
    with E.EpochProgress(3, "x", done=1, log=lines.append) as p:
        p.epoch(E.format_epoch(2, 3, {"val_loss": 0.123456, "lr": "1e-3"}, improved=True))
    assert lines == ["epoch 2/3: val_loss 0.1235, lr 1e-3  *"]
    b = E.TimeBudget(None)
    assert not b.would_overrun(5)
    b = E.TimeBudget(1e-9)
    assert not b.would_overrun(0) and b.would_overrun(1)
