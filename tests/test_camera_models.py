"""seed 000 camera networks: Table 1 counts, policies vs torch, tiny train -> eval, resume, errors."""
import json

import numpy as np
import pytest
import torch

from conftest import run_cli
from surgkit.core.geometry import KEYHOLE_M
from surgkit.data.format import Episode, write_file


def stand_in_episodes(n_eps=8, n=400, seed=0):
    """A tiny stand-in for `surgkit synth camera` (not a simulator): tools on smooth curves, an ECM
    that follows the keyhole->midpoint line with a first-order lag, so history helps."""
    rng = np.random.default_rng(seed)
    eps = []
    for e in range(n_eps):
        t = np.arange(n) / 100.0
        ph = rng.uniform(0, 6, 4)
        mid = np.stack([0.03 * np.sin(1.5 * t + ph[0]), 0.03 * np.sin(1.1 * t + ph[1]),
                        0.005 * np.sin(0.7 * t + ph[2])], 1)
        sep = np.stack([0.02 + 0.01 * np.sin(0.9 * t + ph[3]), 0 * t, 0 * t], 1)
        p1, p2 = mid + sep, mid - sep
        u = (mid - KEYHOLE_M) / np.linalg.norm(mid - KEYHOLE_M, axis=1, keepdims=True)
        cmd = mid - 0.1 * u
        ecm = np.empty_like(cmd)
        ecm[0] = cmd[0]
        for k in range(1, n):
            ecm[k] = ecm[k - 1] + 0.3 * (cmd[k] - ecm[k - 1])
        step = np.r_[0.0, np.linalg.norm(np.diff(cmd, axis=0), axis=1)]
        eps.append(Episode(
            id=f"ep{e:02d}", time_s=t,
            streams={"psm1_tip_m": p1, "psm2_tip_m": p2, "ecm_tip_m": ecm, "ecm_cmd_m": cmd,
                     "teacher_active": (step > 2e-4).astype(np.float32)},
            attrs={"operator": "autocamera" if e % 4 else "joystick", "rate_hz": 100.0, "frame": "scene"}))
    return eps


@pytest.fixture(scope="module")
def camfile(tmp_path_factory):
    ids = [f"ep{e:02d}" for e in range(8)]
    p = tmp_path_factory.mktemp("cam") / "cam.h5"
    write_file(p, stand_in_episodes(), "test stand-in",
               splits={"train": ids[:5], "valid": ids[5:7], "test": ids[7:],
                       "gru/train": ids[:5], "gru/valid": ids[5:7], "gru/test": ids[7:]})
    return p


def _count(module):
    return sum(p.numel() for p in module.parameters())


def test_parameter_counts_match_the_paper():
    from surgkit.models import registry

    _, dense = registry.build("dense")
    assert _count(dense) == 134_147  # seed 000 §3.3
    _, gru = registry.build("gru")
    assert _count(gru) == 269_315  # seed 000 Table 1
    table1 = {"dense": 1280, "gru": 53_376, "gru_1": 99_072, "dense_1": 33_024, "dense_2": 49_280,
              "dense_3": 32_896, "dense_4": 387}
    assert {k: _count(getattr(gru, k)) for k in table1} == table1


def test_unknown_model_is_a_clear_error():
    from surgkit.core.errors import SurgkitError
    from surgkit.models import registry

    with pytest.raises(SurgkitError, match="unknown model"):
        registry.get("nope")
    from surgkit.systems.camera.train import train

    with pytest.raises(SurgkitError, match="unknown camera model"):
        train("nope", "x.h5", "y")
    with pytest.raises(SurgkitError, match="input_frame"):
        train("gru", "x.h5", "y", model_config={"input_frame": "sideways"})


def test_gru_camera_out_axes_step_along_the_scope():
    """A head that outputs (0, 0, 1) in the endoscope's axes moves the tip 1 mm along keyhole -> tip."""
    from surgkit.core.geometry import KEYHOLE_M
    from surgkit.systems.camera.models.gru import Config, Model

    m = Model(Config(input_frame="camera_zone", out_axes="camera")).eval()
    with torch.no_grad():
        m.dense_4.bias.copy_(torch.tensor([0.0, 0.0, 1.0]))
        m.dense_4.weight.zero_()
    e = np.asarray(KEYHOLE_M) + np.array([0.03, -0.02, -0.09])
    row = np.concatenate([e + [0.01, 0, -0.05], e + [-0.01, 0, -0.05], e])
    with torch.no_grad():
        y = m(torch.tensor(np.repeat(row[None], 50, 0)[None], dtype=torch.float32))[0].double().numpy()
    u = (e - KEYHOLE_M) / np.linalg.norm(e - KEYHOLE_M)
    np.testing.assert_allclose(y, e + 1e-3 * u, atol=1e-7)
    with pytest.raises(ValueError, match="out_axes"):
        Model(Config(input_frame="absolute", out_axes="camera"))


@pytest.mark.parametrize("frame,out_axes", [("absolute", "world"), ("camera_zone", "world"), ("camera_zone", "camera")])
def test_gru_policies_match_torch_and_are_never_blind(frame, out_axes):
    from surgkit.systems.camera.policies.learned import GRUPolicy
    from surgkit.systems.camera.models.gru import Config, Model
    from surgkit.systems.camera.data import gru_rows

    torch.manual_seed(0)
    m = Model(Config(input_frame=frame, out_axes=out_axes)).eval()
    with torch.no_grad():  # non-trivial head (it starts at zero) and normalisation
        m.dense_4.weight.normal_(0, 0.3)
        m.in_mean.copy_(torch.linspace(-0.01, 0.01, 9))
        m.in_std.copy_(torch.full((9,), 0.02))
    ep = stand_in_episodes(1, 120, seed=3)[0]
    p1, p2, ecm = ep.streams["psm1_tip_m"], ep.streams["psm2_tip_m"], ep.streams["ecm_tip_m"]
    rows = gru_rows(p1, p2, ecm)
    padded = np.concatenate([np.repeat(rows[:1], 49, 0), rows])
    with torch.no_grad():
        seq, _ = m.forward_seq(torch.tensor(padded, dtype=torch.float32)[None])
        seq = seq[0, 49:].double().numpy()
        win = np.lib.stride_tricks.sliding_window_view(padded, 50, axis=0).transpose(0, 2, 1)
        wnd = m(torch.tensor(win.copy(), dtype=torch.float32)).double().numpy()
    for mode, ref in (("streaming", seq), ("windowed", wnd)):
        pol = GRUPolicy(m, mode=mode)
        pol.reset()
        outs = []
        for k in range(len(rows)):
            y = pol.step({"psm1_tip_m": p1[k], "psm2_tip_m": p2[k], "ecm_tip_m": ecm[k - 1] if k else ecm[0]})
            assert y is not None and y.shape == (3,)  # an output from the very first tick
            outs.append(y)
        assert np.abs(np.array(outs) - ref).max() < 1e-6  # metres
    # a 50-row window from zero state equals the streaming output while the episode is <= 1 window
    assert np.abs(seq[:1] - wnd[:1]).max() < 1e-6


def test_gru_history_reads_the_setpoint_or_the_measured_tip():
    from surgkit.core.errors import SurgkitError
    from surgkit.systems.camera.policies.learned import GRUPolicy
    from surgkit.systems.camera.models.gru import Config, Model

    torch.manual_seed(1)
    m = Model(Config(input_frame="camera_zone", out_axes="camera")).eval()
    with torch.no_grad():
        m.dense_4.weight.normal_(0, 0.3)
    ep = stand_in_episodes(1, 40, seed=5)[0]
    p1, p2, ecm = ep.streams["psm1_tip_m"], ep.streams["psm2_tip_m"], ep.streams["ecm_tip_m"]
    decoy = ecm + 0.01  # a measured tip 1 cm off the setpoint
    runs = {}
    for history, obs_of in (("setpoint", lambda k, e: {"ecm_tip_m": decoy[k], "ecm_setpoint_m": e}),
                            ("measured", lambda k, e: {"ecm_tip_m": e, "ecm_setpoint_m": decoy[k]}),
                            ("setpoint_absent", lambda k, e: {"ecm_tip_m": e})):
        pol = GRUPolicy(m, history="setpoint" if history != "measured" else "measured")
        pol.reset()
        runs[history] = np.array([pol.step({"psm1_tip_m": p1[k], "psm2_tip_m": p2[k],
                                            **obs_of(k, ecm[k - 1] if k else ecm[0])}) for k in range(len(p1))])
    # each reads its own key and ignores the decoy; without a setpoint, the measured tip is read
    np.testing.assert_allclose(runs["setpoint"], runs["measured"], atol=1e-12)
    np.testing.assert_allclose(runs["setpoint_absent"], runs["measured"], atol=1e-12)
    with pytest.raises(SurgkitError, match="history"):
        GRUPolicy(m, history="commanded")


@pytest.fixture(scope="module")
def trained(camfile, tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for name, extra in (("dense", ["--batch-size", "64", "--lr", "3e-3", "--normalize", "--epochs", "5"]),
                        ("gru", ["--batch-size", "4", "--lr", "2e-3", "--normalize", "--epochs", "3",
                                 "--input-frame", "camera_zone", "--out-axes", "camera", "--rollout-p", "0.3"])):
        code, so, se = run_cli("train", name, "--data", camfile, "--out", root / name, "--seed", "0", *extra)
        assert code == 0, se
        out[name] = root / name
    return out


def test_tiny_train_eval_beats_trivial_baselines(trained, camfile, tmp_path):
    # dense: better than always answering the training mean ECM position
    code, _, se = run_cli("eval", "--metric", "euclid", "--checkpoint", trained["dense"], "--data", camfile,
                          "--split", "test", "--json-out", tmp_path / "d.json")
    assert code == 0, se
    d = json.loads((tmp_path / "d.json").read_text())
    from surgkit.systems.camera.data import load_episodes

    tr = load_episodes(camfile, [f"ep{e:02d}" for e in range(5)])
    te = load_episodes(camfile, ["ep07"])[0]
    mean_err = 1000 * np.linalg.norm(te.ecm - np.concatenate([e.ecm for e in tr]).mean(0), axis=1).mean()
    assert d["mean_mm"] < 0.5 * mean_err
    assert {"zoom", "pan_tilt", "active", "by_operator", "baselines"} <= set(d)
    assert (tmp_path / "d.png").exists()
    # GRU: better than persistence (which the untrained, zero-initialised residual head equals)
    code, _, se = run_cli("eval", "--metric", "euclid", "--checkpoint", trained["gru"], "--data", camfile,
                          "--json-out", tmp_path / "g.json")
    assert code == 0, se
    g = json.loads((tmp_path / "g.json").read_text())
    assert g["n"] == 8 * 400  # no --split: every episode
    assert g["train_overlap_episodes"] == 5
    assert g["mean_mm"] < g["baselines"]["persistence"]["mean_mm"]
    assert g["active"]["persistence_ratio"] > 1
    for k in ("mean_mm", "p95_mm", "seconds"):
        assert k in g["rollout"]
    assert g["rollout"]["seconds"] == pytest.approx(4.0)
    assert g["windowed"]["n"] > 0 and "teacher_replay" in g["baselines"]
    # --fail-under is enforced by the eval CLI
    code, _, _ = run_cli("eval", "--metric", "euclid", "--checkpoint", trained["gru"], "--data", camfile,
                         "--split", "test", "--json-out", tmp_path / "g2.json", "--fail-under", "within_1mm=1.01")
    assert code == 1
    # an existing --plot is never overwritten without --force, even with no --json-out
    png = tmp_path / "mine.png"
    png.write_bytes(b"keep")
    code, out, err = run_cli("eval", "--metric", "euclid", "--checkpoint", trained["dense"], "--data", camfile,
                             "--split", "test", "--plot", png)
    assert code == 2 and "--force" in err and png.read_bytes() == b"keep"
    code, out, err = run_cli("eval", "--metric", "euclid", "--checkpoint", trained["dense"], "--data", camfile,
                             "--split", "test", "--plot", png, "--force")
    assert code == 0, err
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_resume_continues_exactly(camfile, tmp_path):
    from surgkit.systems.camera.train import TrainConfig, train

    for name, mc in (("gru", {"input_frame": "camera_zone"}), ("dense", {})):
        cfg = dict(lr=1e-3, batch_size=4 if name == "gru" else 64, windows_per_epoch=400 if name == "gru" else 0,
                   valid_windows=400, rollout_p=0.5, active_weight=5.0 if name == "gru" else 1.0)
        # epoch 2 of the GRU is the first with DAgger rollouts, so resume must restore those too
        train(name, camfile, tmp_path / f"{name}_full", seed=3, cfg=TrainConfig(epochs=2, **cfg), model_config=mc)
        train(name, camfile, tmp_path / f"{name}_part", seed=3, cfg=TrainConfig(epochs=1, **cfg), model_config=mc)
        train(name, camfile, tmp_path / f"{name}_part", seed=3, cfg=TrainConfig(epochs=2, **cfg), resume=True)
        a = torch.load(tmp_path / f"{name}_full" / "model.pt", weights_only=False)
        b = torch.load(tmp_path / f"{name}_part" / "model.pt", weights_only=False)
        assert a["train_state"]["epoch"] == b["train_state"]["epoch"] == 2
        for k, v in a["train_state"]["model"].items():
            assert torch.equal(v, b["train_state"]["model"][k]), k
        assert [h["valid_loss"] for h in a["train_state"]["history"]] == \
               [h["valid_loss"] for h in b["train_state"]["history"]]
        assert (tmp_path / f"{name}_full" / "loss.csv").read_text().count("\n") == 3


def test_bad_inputs_are_one_line_errors(camfile, tmp_path, trained):
    # corrupt checkpoint
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "model.pt").write_bytes(b"not a checkpoint")
    code, _, err = run_cli("eval", "--metric", "euclid", "--checkpoint", bad, "--data", camfile)
    assert code == 2 and "corrupt" in err and len(err.strip().splitlines()) == 1
    # wrong-shaped stream
    ep = stand_in_episodes(2, 100)
    ep[0].streams["psm1_tip_m"] = ep[0].streams["psm1_tip_m"][:, :2]
    wrong = write_file(tmp_path / "wrong.h5", ep, "test")
    code, _, err = run_cli("train", "dense", "--data", wrong, "--out", tmp_path / "r")
    assert code == 2 and "psm1_tip_m" in err and "(N, 3)" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r" / "model.pt").exists()
    # NaN in a stream
    ep = stand_in_episodes(2, 100)
    ep[1].streams["ecm_tip_m"][5, 1] = np.nan
    nan = write_file(tmp_path / "nan.h5", ep, "test")
    code, _, err = run_cli("eval", "--metric", "euclid", "--checkpoint", trained["dense"], "--data", nan)
    assert code == 2 and "ecm_tip_m" in err and "row 5" in err
    # an existing run is not overwritten without --force
    code, _, err = run_cli("train", "dense", "--data", camfile, "--out", trained["dense"])
    assert code == 2 and "--force" in err


def test_policies_from_the_registry_and_latency_bench(trained, tmp_path):
    from surgkit.models.registry import make_controller

    pol = make_controller("gru", checkpoint=trained["gru"], mode="windowed", camera=None)
    pol.reset()
    y = pol.step({"psm1_tip_m": np.zeros(3), "psm2_tip_m": np.zeros(3) + 0.01, "ecm_tip_m": np.array([0, 0, 0.1])})
    assert y.shape == (3,) and np.isfinite(y).all()
    d = make_controller("dense", checkpoint=trained["dense"])
    assert d.step({"psm1_tip_m": np.zeros(3), "psm2_tip_m": np.zeros(3)}).shape == (3,)
    code, _, err = run_cli("bench", "latency", "--checkpoint-gru", trained["gru"], "--ticks", "30",
                           "--json-out", tmp_path / "lat.json")
    assert code == 0, err
    r = json.loads((tmp_path / "lat.json").read_text())
    for k in ("dense_ms", "gru_windowed_ms", "gru_streaming_ms", "streaming_speedup", "dense_cold_ms"):
        assert r[k] > 0
    # 230 ticks in blocks of 50: tick 200 opens a block, so 29 warm ticks and 1 cold one are timed
    assert r["detail"]["gru_streaming"]["n"] == 29 and r["block_ticks"] == 50
    # an existing result is kept unless --force
    code, _, err = run_cli("bench", "latency", "--ticks", "30", "--json-out", tmp_path / "lat.json")
    assert code == 2 and "--force" in err


def test_still_cue_hand_worked_and_carried_across_chunks():
    from surgkit.systems.camera.models.gru import STILL_ALPHA, Config, Model, still_cue

    # tool 1 still at the origin, tool 2 steps 1 mm along x at row 1, then stays
    tools = torch.zeros(1, 4, 6, dtype=torch.float64)
    tools[0, 1:, 3] = 1e-3
    cue, m = still_cue(tools)
    # row 0: at its own mean; row 1: 1 mm from it; then the mean closes in by (1 - a) per row
    want = [0.0, 1.0, 1.0 - STILL_ALPHA, (1.0 - STILL_ALPHA) ** 2]
    np.testing.assert_allclose(cue[0, :, 0].numpy(), want, atol=1e-12)
    np.testing.assert_allclose(m[0, 0, 3].item(), 1e-3 * (1 - (1 - STILL_ALPHA) ** 3), atol=1e-15)
    # the model carries the means (and the last row) across chunks: two chunks equal one pass
    torch.manual_seed(1)
    net = Model(Config(input_frame="camera_zone", out_axes="camera")).eval()
    with torch.no_grad():
        net.dense_4.weight.normal_(0, 0.3)
    ep = stand_in_episodes(1, 90, seed=4)[0]
    from surgkit.systems.camera.data import gru_rows

    x = torch.tensor(gru_rows(ep.streams["psm1_tip_m"], ep.streams["psm2_tip_m"], ep.streams["ecm_tip_m"]),
                     dtype=torch.float32)[None]
    with torch.no_grad():
        whole, _ = net.forward_seq_raw(x)
        a, st = net.forward_seq_raw(x[:, :37])
        assert st[2].shape == (1, 1, 15)
        b, _ = net.forward_seq_raw(x[:, 37:], st)
    torch.testing.assert_close(torch.cat([a, b], 1), whole, rtol=0, atol=1e-6)
    f = net.features(x)
    assert f.shape == (1, 90, 9) and float(f[0, 0, 8]) == 0.0 and float(f[0, 1:, 8].min()) > 0.0


def test_camera_zone_frame_reads_the_autocameras_own_zone_measure():
    """On a noise-free autocamera run through the servo, the zone slot is the teacher's radial fraction
    at its own command (the servo inverted exactly), so the gate decisions agree on every still tick
    without a re-aim; the other slots are the midpoint and insertion in the endoscope's axes, the
    ECM's step and the stillness cue; the means are carried across chunks."""
    import math

    from surgkit.core.geometry import radial_fraction_fast
    from surgkit.systems.camera.policies.autocamera import make, teacher_trace
    from surgkit.systems.camera.models.gru import REL_SCALE_M, SERVO_A, STEP_SCALE_M, ZONE_SCALE, Config, Model, still_cue
    from surgkit.systems.camera.synth import ecm_response, initial_ecm, simulate_tools
    from surgkit.systems.camera.data import gru_rows

    tm = simulate_tools(np.random.default_rng(4), 1500)
    p1, p2 = tm.meas1, tm.meas2
    teacher = make()
    tr = teacher_trace(teacher, p1, p2, initial_ecm(p1[0], p2[0], 0.1))
    cmd = tr["cmd"]
    assert SERVO_A == pytest.approx(math.exp(-0.5))  # the simulator's 20 ms servo at 100 Hz
    ecm = ecm_response(cmd, np.random.default_rng(0), tau_s=0.02, noise_m=0.0, rate_hz=100.0)
    x = torch.tensor(gru_rows(p1, p2, ecm), dtype=torch.float64)[None]
    net = Model(Config(input_frame="camera_zone", out_axes="camera")).double()
    f = net.features(x)[0].numpy()
    k = teacher.k
    # row t (t >= 2) holds ecm(t-1) and ecm(t-2): the implied command is cmd(t-1); the teacher's tick t
    # measures the zone from insertion(t-1) along its aim after tick t's re-aim (the same when none)
    ok = [t for t in range(2, len(cmd)) if tr["still"][t] and not tr["reaim"][t]]
    assert len(ok) > 50
    for t in ok:
        c = cmd[t - 1]
        u = (c - k) / np.linalg.norm(c - k)
        fxw = teacher.rule.fx_over_width
        r = max(radial_fraction_fast(*p1[t], *c, *u, fxw), radial_fraction_fast(*p2[t], *c, *u, fxw))
        assert f[t, 4] * ZONE_SCALE == pytest.approx(min(r, 1.0), abs=1e-6)  # the keyhole buffer is float32
        gate = lambda v: 1 if v < teacher.rule.inner else (-1 if v > teacher.rule.outer else 0)  # noqa: E731
        assert gate(f[t, 4] * ZONE_SCALE) == gate(r)
    # midpoint and insertion in the endoscope's axes (look_rotation: z keyhole -> tip, x nearest world +x)
    from surgkit.core.geometry import look_rotation

    e_prev = np.concatenate([ecm[:1], ecm[:-1]])  # row t reads ecm(t-1)
    e_prev2 = np.concatenate([e_prev[:1], e_prev[:-1]])
    for t in (0, 3, 700, 1499):  # to 1e-6 units: the model's keyhole is a float32 buffer
        R = look_rotation(e_prev[t] - np.asarray(k))
        mid = 0.5 * (p1[t] + p2[t]) - e_prev[t]
        np.testing.assert_allclose(f[t, 0:3], R.T @ mid / REL_SCALE_M, rtol=0, atol=1e-6)
        assert f[t, 3] == pytest.approx(np.linalg.norm(e_prev[t] - np.asarray(k)) / REL_SCALE_M, abs=1e-6)
        np.testing.assert_allclose(f[t, 5:8], R.T @ (e_prev[t] - e_prev2[t]) / STEP_SCALE_M, rtol=0, atol=1e-6)
    np.testing.assert_allclose(f[:, 8:9], still_cue(x[..., 0:6])[0][0].numpy(), rtol=0, atol=1e-12)
    with torch.no_grad():
        net.dense_4.weight.normal_(0, 0.3)
        whole, _ = net.forward_seq_raw(x[:, :90])
        a, st = net.forward_seq_raw(x[:, :41])
        b, _ = net.forward_seq_raw(x[:, 41:90], st)
    torch.testing.assert_close(torch.cat([a, b], 1), whole, rtol=0, atol=1e-9)


def test_camera_zone_cold_start_primes_as_moving_then_still():
    """A policy's cold start primes the GRU with 49 copies of the first row. In camera_zone's stillness
    slot those copies read COLD_CUE_M (moving), and the first real row reads 0 (the tools have just come
    to rest, as the autocamera's timers assume); rows cut from a recording, and any chunk that carries
    state, are untouched."""
    from surgkit.systems.camera.models.gru import COLD_CUE_M, STILL_SCALE_M, Config, Model, padding_rows, still_cue
    from surgkit.systems.camera.data import gru_rows

    ep = stand_in_episodes(1, 120, seed=2)[0]
    rows = torch.tensor(gru_rows(ep.streams["psm1_tip_m"], ep.streams["psm2_tip_m"], ep.streams["ecm_tip_m"]),
                        dtype=torch.float64)[None]
    padded = torch.cat([rows[:, :1].expand(-1, 49, -1), rows], 1)
    pad = padding_rows(padded)[0, :, 0]
    assert pad[:49].all() and not pad[49:].any()
    assert not padding_rows(rows).any()
    net = Model(Config(input_frame="camera_zone", out_axes="camera")).double()
    f = net.features(padded)[0, :, 8]
    assert torch.all(f[:49] == COLD_CUE_M / STILL_SCALE_M) and float(f[49]) == 0.0
    # the real rows' features do not depend on the priming before them, apart from the cue's mean
    torch.testing.assert_close(net.features(padded)[0, 49:, :8], net.features(rows)[0, :, :8], rtol=0, atol=1e-12)
    # a continuation chunk made of copies (a frozen recording) is not re-read as a cold start
    _, carried = net._features(rows)
    frozen = rows[:, -1:].expand(-1, 10, -1)
    torch.testing.assert_close(net._features(frozen, carried)[0][..., 8:9], still_cue(frozen[..., 0:6], carried[..., 9:15])[0],
                               rtol=0, atol=1e-12)
