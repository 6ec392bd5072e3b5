"""Seed 003's models: HECO (eq. 8) and the VAE, their trainer, policies, CLC, the jerk metric, bad inputs.

Tiny hand-made demonstration files (a few episodes of ~30 ticks, helical actions, images of a
moving dot), so every test runs in seconds without MuJoCo.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import run_cli

torch = pytest.importorskip("torch")

T_FIX = 6  # the fixture's period


def _demo_file(path, n_eps=3, n=30, T=T_FIX, short_images=False, seed=0):
    """A drilling-like file: actions on a helix of period T, burr = action delayed, images of a dot."""
    from surgkit.data.episode import Episode
    from surgkit.data.format import FileWriter
    from surgkit.data.image_store import ImageWriter

    rng = np.random.default_rng(seed)
    with FileWriter(path, "synth drilling", force=True) as w:
        ids = []
        for e in range(n_eps):
            t = np.arange(n)
            th = 2 * math.pi * t / T
            a = np.stack([1.5e-3 * np.cos(th), 1.5e-3 * np.sin(th), -2e-6 * t], 1) + rng.normal(0, 1e-6, (n, 3))
            burr = np.vstack([a[:1], a[:-1]])
            sub = np.repeat(burr, 10, axis=0).reshape(n, 30)
            ep = Episode(id=f"demo_{e:03d}", time_s=t * 0.5,
                         streams={"action_m": a, "burr_m": burr, "burr_substeps_m": sub},
                         stream_attrs={"action_m": {"unit": "m"}, "burr_m": {"unit": "m"},
                                       "burr_substeps_m": {"unit": "m", "substep_hz": 20.0}},
                         attrs={"user": "expert", "trial": str(e), "rate_hz": 2.0, "outcome": "success"})
            g = w.add_episode(ep)
            iw = ImageWriter(g, "side", attrs={"color": "rgb"})
            for i in range(n - 2 if short_images else n):
                img = np.full((64, 64, 3), 40, np.uint8)
                cx, cy = int(32 + 20 * math.cos(th[i])), int(32 + 20 * math.sin(th[i]))
                img[cy - 3:cy + 3, cx - 3:cx + 3] = 230
                iw.add(rgb=img, frame_index=i, time_s=float(t[i] * 0.5))
            iw.finish()
            ids.append(ep.id)
        w.set_split("train", ids)
    return path


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    return _demo_file(tmp_path_factory.mktemp("drill") / "demo.h5")


TINY = ["--set", "model.z_dim=4", "--set", "model.hidden=16", "--set", "model.filters=4",
        "--set", "train.image_batch=8", "--set", "train.seq_batch=2", "--set", "train.log_every=1"]
TINY_VAE = ["--set", "model.z_dim=4", "--set", "model.filters=4", "--set", "train.image_batch=8",
            "--set", "train.log_every=1"]


def _train(kind, data, out, steps, *extra):
    code, so, se = run_cli("train", kind, "--data", data, "--out", out, "--seed", "3", "--steps", str(steps),
                           *(TINY if kind == "heco" else TINY_VAE),
                           *extra)
    assert code == 0, se
    return out


# -- eq. 8's conditioning --------------------------------------------------------------------

def test_eq8_inputs_pick_previous_tick_and_every_earlier_period():
    from surgkit.systems.drilling.models.heco import eq8_inputs

    T, N = 4, 11
    z = torch.arange(N, dtype=torch.float32).view(1, N, 1)  # z_t = t
    prev, same, count = eq8_inputs(z, T)
    assert prev.view(-1).tolist() == [0.0] + list(range(N - 1))  # z_{t-1}, zero at t = 0
    assert count.tolist() == [t // T for t in range(N)]
    for t in range(N):
        earlier = [t - k * T for k in range(1, t // T + 1)]  # t-T, t-2T, ... >= 0
        want = float(np.mean(earlier)) if earlier else 0.0
        assert same[0, t, 0].item() == pytest.approx(want), t
    # t = 9 with T = 4: the same phase in periods 0 and 1 is ticks 1 and 5
    assert same[0, 9, 0].item() == pytest.approx(3.0)


def test_shapes():
    from surgkit.systems.drilling.models import heco, vae

    m = heco.Model(heco.Config(z_dim=5, hidden=8, period=3, filters=4))
    img = torch.randint(0, 255, (2, 7, 64, 64, 3), dtype=torch.uint8)
    a = torch.zeros(2, 7, 3)
    out = m(img, a, a + 1e-4)
    assert out["mu_p"].shape == (2, 7, 5)
    assert all(out[k].dim() == 0 and torch.isfinite(out[k]) for k in ("loss", "l_z", "l_a", "l_x"))
    mu, logvar = m.encode(img[0])
    assert mu.shape == logvar.shape == (7, 5)
    assert m.decoder(mu).shape == (7, 3, 64, 64)
    v = vae.Model(vae.Config(z_dim=5, filters=4))
    o = v(img[0])
    assert o["a"].shape == (7, 3) and o["x_hat"].shape == (7, 3, 64, 64)


# -- the period ------------------------------------------------------------------------------

def test_period_from_the_burr_angle_with_pauses():
    from surgkit.systems.drilling.data import estimate_period

    rng = np.random.default_rng(0)
    paths = []
    for _ in range(4):
        th = np.cumsum(2 * math.pi / 20 * np.where(rng.random(300) < 0.02, 0.0, 1.0))  # pauses
        paths.append(np.stack([np.cos(th), np.sin(th)], 1))
    assert estimate_period(paths) == 20


# -- training ---------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["heco", "vae"])
def test_tiny_training_lowers_the_loss(demo, tmp_path, kind):
    import csv

    out = _train(kind, demo, tmp_path / kind, 40, "--set", "train.lr=2e-3")
    rows = list(csv.DictReader(open(out / "loss.csv")))
    assert len(rows) == 40
    first = np.mean([float(r["loss"]) for r in rows[:5]])
    last = np.mean([float(r["loss"]) for r in rows[-5:]])
    assert last < 0.7 * first, (first, last)
    assert (out / "loss.png").exists()


def test_period_is_estimated_and_stored(demo, tmp_path):
    from surgkit.models import checkpoint

    out = _train("heco", demo, tmp_path / "h", 1)
    p = checkpoint.load(out, expect_model="heco")
    assert p["config"]["period"] == T_FIX


def test_resume_continues_exactly(demo, tmp_path):
    from surgkit.models import checkpoint

    straight = _train("heco", demo, tmp_path / "a", 4)
    part = _train("heco", demo, tmp_path / "b", 2)
    code, _, se = run_cli("train", "heco", "--data", demo, "--out", part, "--seed", "3", "--steps", "4",
                          "--resume", *TINY)
    assert code == 0, se
    sa = checkpoint.load(straight)["state_dict"]
    sb = checkpoint.load(part)["state_dict"]
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


def test_finetune_starts_from_the_run(demo, tmp_path):
    from surgkit.models import checkpoint

    base = _train("heco", demo, tmp_path / "base", 2)
    ft = _train("heco", demo, tmp_path / "ft", 1, "--init-from", base)
    pb, pf = checkpoint.load(base), checkpoint.load(ft)
    assert pf["config"] == pb["config"] and pf["norm"] == pb["norm"]
    assert pf["extra"]["init_from"] == str(base)


def test_freeze_encoder_keeps_the_encoder_and_resumes_exactly(demo, tmp_path):
    """From ``freeze_encoder_at`` on the encoder is not trained; resuming across the freeze is exact."""
    from surgkit.models import checkpoint

    noise = ["--set", "train.action_noise_m=1e-4"]
    one = _train("heco", demo, tmp_path / "one", 1, *noise)
    frozen = _train("heco", demo, tmp_path / "fz", 4, "--set", "train.freeze_encoder_at=2", *noise)
    s1, s4 = checkpoint.load(one)["state_dict"], checkpoint.load(frozen)["state_dict"]
    for k in s1:
        if k.startswith(("encoder.", "decoder.", "head_q.")):
            assert torch.equal(s1[k], s4[k]), k  # only step 1 trained them
    assert not torch.equal(s1["lstm.weight_ih_l0"], s4["lstm.weight_ih_l0"])
    part = _train("heco", demo, tmp_path / "part", 3, "--set", "train.freeze_encoder_at=2", *noise)
    code, _, se = run_cli("train", "heco", "--data", demo, "--out", part, "--seed", "3", "--steps", "4", "--resume",
                          *TINY, "--set", "train.freeze_encoder_at=2", *noise)
    assert code == 0, se
    sp = checkpoint.load(part)["state_dict"]
    for k in s4:
        assert torch.equal(s4[k], sp[k]), k


def test_step_scale_is_robust_to_the_approach():
    """The vertical step scale is the helix's, not the sd that the three approach steps set."""
    from types import SimpleNamespace

    from surgkit.systems.drilling.train import _norm

    rng = np.random.default_rng(0)
    z = np.concatenate([1e-3 - np.arange(1, 4) * 3.3e-4, 1e-5 - 1.5e-6 * np.arange(300)])
    a = np.stack([np.zeros_like(z), np.zeros_like(z), z + rng.normal(0, 2e-6, len(z))], 1)
    n = _norm(SimpleNamespace(actions=[a], burr=[np.array([[0.0, 0.0, 1e-3]])]))
    dz = np.diff(np.concatenate([[1e-3], a[:, 2]]))
    assert dz.std() > 2e-5  # the sd is the approach's
    assert 1.5e-6 < n["d_std"][2] < 6e-6  # the robust scale is the helix's: sqrt(2) x 2 um


def test_lateral_noise_is_seeded_correlated_and_flat_in_z():
    from surgkit.systems.drilling.train import lateral_noise

    a = lateral_noise(np.random.default_rng(1), (64, 400), 2e-4, 10.0)
    b = lateral_noise(np.random.default_rng(1), (64, 400), 2e-4, 10.0)
    assert a.shape == (64, 400, 3) and np.array_equal(a, b)
    assert np.all(a[..., 2] == 0.0)
    sd = a[..., :2].std(axis=(1, 2))
    assert sd.max() < 2e-4 * 1.3 and sd.min() < 0.5e-4  # per sequence in [0, sd_max]
    x = a[..., 0] / np.maximum(sd[:, None], 1e-12)
    lag1 = np.mean(x[:, 1:] * x[:, :-1]) / np.mean(x * x)
    assert lag1 == pytest.approx(math.exp(-1 / 10.0), abs=0.05)


def test_huber_action_loss_is_the_squared_error_near_zero_and_linear_far():
    from surgkit.systems.drilling.models import heco

    m = heco.Model(heco.Config(z_dim=3, hidden=4, period=2, filters=2))
    for p in m.head_p.parameters():
        torch.nn.init.zeros_(p)  # head_p = 0: L_a is a function of the target step alone
    z = torch.zeros(1, 4, 3)
    a_prev = torch.zeros(1, 4, 3)
    mask = torch.ones(1, 4, dtype=torch.bool)
    for step, want_mse, want_huber in ((0.5, 0.25, 0.25), (10.0, 100.0, 2 * (10.0 - 0.5))):
        acts = torch.full((1, 4, 3), step)  # d_std = 1: the step in sds
        assert m.sequence_losses(z, a_prev, acts, mask, None)["l_a"].item() == pytest.approx(want_mse)
        assert m.sequence_losses(z, a_prev, acts, mask, None, huber=1.0)["l_a"].item() == pytest.approx(want_huber)


# -- the policies ----------------------------------------------------------------------------

def test_heco_policy_streams_what_training_computes_on_the_sequence(demo, tmp_path):
    """Tick by tick, the policy's z^p equals the LSTM over the whole sequence, fed the same commands."""
    from surgkit.models import checkpoint
    from surgkit.systems.drilling.data import load_demos
    from surgkit.systems.drilling.models.heco import eq8_inputs
    from surgkit.systems.drilling.policies import HecoPolicy

    run = _train("heco", demo, tmp_path / "p", 2)
    pol = HecoPolicy(run)
    d = load_demos(demo, ["demo_000"])
    cmds = []
    for i, img in enumerate(d.images[0]):
        cmds.append(pol.step({"image": img}))
    assert np.all(np.isfinite(cmds)) and np.asarray(cmds).shape == (30, 3)
    net = pol.net
    with torch.no_grad():
        mu = net.encode(torch.from_numpy(d.images[0]))[0][None]
        a = torch.as_tensor(np.asarray(cmds), dtype=torch.float32)
        a_prev = torch.vstack([net.a_start.view(1, 3), a[:-1]])[None]
        prev, same, count = eq8_inputs(mu, pol.T)
        mu_p, _, _ = net.dynamics(net.lstm_input(prev, same, count, a_prev))
    np.testing.assert_allclose(np.stack(pol.latents), mu_p[0].numpy(), rtol=1e-4, atol=1e-5)
    assert checkpoint.load(run)["model"] == "heco"


def test_clc_pre_drills_then_mills():
    from surgkit.systems.drilling.clc import ClcPolicy
    from surgkit.systems.drilling.config import DrillConfig

    cfg = DrillConfig()
    pol = ClcPolicy(cfg)
    b = np.array([cfg.window_radius_m, 0.0, 1e-3])
    zs = []
    for i in range(60):  # sensor fires after 10 plunge ticks at each point
        a = pol.step({"burr_m": b, "sensors": {"membrane_contact": pol.phase == "plunge" and len(zs) % 14 == 13}})
        zs.append(a)
        b = a
        if pol.phase == "mill":
            break
    assert pol.phase == "mill" and len(pol.depths) == pol.c.points
    assert pol.thickness(0.0) == pytest.approx(pol.depths[0])


# -- the jerk metric -------------------------------------------------------------------------

def test_jerk_of_a_cubic_is_its_third_derivative():
    from surgkit.metrics.smoothness import mean_squared_jerk
    from surgkit.systems.drilling.evaluate import jerk_score

    dt, c = 0.05, 0.003  # x = c t^3 / 6: jerk c everywhere
    t = np.arange(200) * dt
    x = np.stack([c * t ** 3 / 6, 0 * t, 0 * t], 1)
    assert mean_squared_jerk(x, dt) == pytest.approx(c * c, rel=1e-6)
    assert jerk_score(c * c) == pytest.approx(3.0)  # 3 mm/s^3


def test_eval_jerk_scores_the_stored_paths(demo, tmp_path):
    import json

    from surgkit.data.surgfile import open_file
    from surgkit.systems.drilling.evaluate import jerk_figures

    out = tmp_path / "j.json"
    code, _, se = run_cli("eval", "--metric", "jerk", "--data", demo, "--episode", "demo_001", "--json-out", out)
    assert code == 0, se
    r = json.loads(out.read_text())
    assert r["n"] == 1
    with open_file(demo) as f:
        path = f.stream("demo_001", "burr_substeps_m").reshape(-1, 3)
    want = jerk_figures(path, 20.0)
    assert r["msj_m2_s6"] == pytest.approx(want["msj_m2_s6"])
    assert r["jerk_score"] == pytest.approx(1000 * math.sqrt(want["msj_m2_s6"]))


# -- bad input: one line, exit 2 -------------------------------------------------------------

def test_images_and_actions_of_different_lengths(tmp_path):
    bad = _demo_file(tmp_path / "bad.h5", n_eps=1, short_images=True)
    code, _, se = run_cli("train", "heco", "--data", bad, "--out", tmp_path / "r", "--steps", "1", *TINY)
    assert code == 2 and "28 images but 30 actions" in se and len(se.strip().splitlines()) == 1


def test_period_longer_than_the_episode(demo, tmp_path):
    code, _, se = run_cli("train", "heco", "--data", demo, "--out", tmp_path / "r", "--steps", "1",
                          "--period", "100", *TINY)
    assert code == 2 and "longer than the episode" in se and len(se.strip().splitlines()) == 1


def test_checkpoint_of_another_kind(demo, tmp_path):
    run = _train("vae", demo, tmp_path / "v", 1)
    code, _, se = run_cli("train", "heco", "--data", demo, "--out", tmp_path / "r", "--steps", "1",
                          "--init-from", run, *TINY)
    assert code == 2 and "'vae' model, expected heco" in se and len(se.strip().splitlines()) == 1
    code, _, se = run_cli("sim", "drilling", "--controller", "heco", "--checkpoint", run, "--shells", "1",
                          "--json-out", tmp_path / "s.json")
    assert code == 2 and "expected heco" in se and len(se.strip().splitlines()) == 1
