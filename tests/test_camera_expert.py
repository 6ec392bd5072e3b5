"""Expert (autocamera) DAgger labels for the GRU: exact on the teacher's own history, hand-worked
cases from other camera poses, and a tiny training run that uses them."""
import math

import numpy as np
import pytest
import torch

from conftest import run_cli
from surgkit.core.geometry import KEYHOLE_M
from surgkit.systems.camera.policies.autocamera import AutoCamera, teacher_trace
from surgkit.data.format import write_file
from surgkit.systems.camera.synth import make_episode
from surgkit.systems.camera.data import CameraEpisode, GRUData, gru_rows, load_episodes
from surgkit.systems.camera.losses import EUCLID_SMOOTH, frame_loss, loss_sum
from surgkit.systems.camera.rollouts import free_rollout_mm, free_run_chunks
from surgkit.systems.camera.teacher import CTX_COLS, expert_context, expert_labels, expert_run
from surgkit.systems.camera.train import TrainConfig, train
from surgkit.train.engine import geometric_lr


def _camera_episode(ep):
    s = ep.streams
    return CameraEpisode(ep.id, s["psm1_tip_m"], s["psm2_tip_m"], s["ecm_tip_m"], ep.attrs["operator"], 100.0,
                         {"ecm_cmd_m": s["ecm_cmd_m"]}, dict(ep.attrs))


@pytest.fixture(scope="module")
def clean_episode():
    """A 20 s autocamera episode with a noise-free ECM (servo lag only)."""
    return make_episode("e", "autocamera", 3, 1, 123, 20.0, ecm_noise_m=0.0)


def test_trace_matches_the_teacher_run(clean_episode):
    s = clean_episode.streams
    tr = teacher_trace(AutoCamera(), s["psm1_tip_m"], s["psm2_tip_m"], s["ecm_cmd_m"][0])
    # the same teacher stepped through the Policy interface (what eval and the sim call)
    pol = AutoCamera()
    pol.reset()
    cmd, ins, zoom = [], [], []
    for k in range(len(s["ecm_cmd_m"])):
        obs = {"psm1_tip_m": s["psm1_tip_m"][k], "psm2_tip_m": s["psm2_tip_m"][k]}
        if k == 0:
            obs["ecm_tip_m"] = s["ecm_cmd_m"][0]
        cmd.append(pol.step(obs))
        ins.append(pol.insertion_m)
        zoom.append(pol.zoom_dir)
    np.testing.assert_allclose(tr["cmd"], np.array(cmd), atol=1e-12)
    np.testing.assert_allclose(tr["cmd"], s["ecm_cmd_m"], atol=1e-12)
    np.testing.assert_allclose(tr["insertion"], ins, atol=1e-12)
    assert np.array_equal(tr["zoom"], zoom) and (tr["zoom"] != 0).any()
    # the aim point only moves on re-aim ticks, and then onto the tools' midpoint
    mid = 0.5 * (s["psm1_tip_m"] + s["psm2_tip_m"])
    moved = np.r_[False, np.any(np.diff(tr["aim"], axis=0) != 0, axis=1)]
    assert np.array_equal(moved, tr["reaim"])
    np.testing.assert_allclose(tr["aim"][tr["reaim"]], mid[tr["reaim"]], atol=1e-15)
    assert 0 < tr["reaim"].sum() < len(mid) and 0 < tr["still"].mean() < 1


def test_expert_labels_reproduce_the_recording_exactly(clean_episode):
    ep = _camera_episode(clean_episode)
    ctx = expert_context(ep)
    assert ctx.shape == (ep.n, CTX_COLS)
    x = gru_rows(ep.psm1, ep.psm2, ep.ecm)[None]
    lab = expert_labels(x, ctx[None])[0]
    # row k's label is ecm(k); rows 0-1 lack the two-step history the servo inversion needs
    assert np.max(np.abs(lab[2:] - ep.ecm[2:])) < 1e-9
    ins = np.linalg.norm(ep.streams["ecm_cmd_m"] - KEYHOLE_M, axis=1)
    assert (np.abs(np.diff(ins)) > 1e-6).sum() > 5  # the check covers zoom ticks too


def test_expert_run_reproduces_the_recording_and_starts_like_the_labels(clean_episode):
    ep = _camera_episode(clean_episode)
    ctx = expert_context(ep)
    x = gru_rows(ep.psm1, ep.psm2, ep.ecm)
    k0 = 100  # 19 s of closed-loop teacher from the history at ticks 98-99
    run = expert_run(ep.ecm[k0 - 1][None], ep.ecm[k0 - 2][None], x[None, k0:, :6], ctx[None, k0:])[0]
    assert np.max(np.abs(run - ep.ecm[k0:])) < 1e-9
    lab = expert_labels(x[None], ctx[None])[0]
    np.testing.assert_allclose(run[0], lab[k0], atol=1e-15)
    # from a camera 4 mm deeper, the run keeps the offset while the teacher holds and is
    # never further from the teacher's run than the offset plus a zoom's 1 mm step per tick
    K = np.asarray(KEYHOLE_M)
    u1, u2 = (ep.ecm[k0 - 1] - K), (ep.ecm[k0 - 2] - K)
    deep = expert_run(ep.ecm[k0 - 1][None] + 4e-3 * u1 / np.linalg.norm(u1),
                      ep.ecm[k0 - 2][None] + 4e-3 * u2 / np.linalg.norm(u2), x[None, k0:, :6], ctx[None, k0:])[0]
    gap = np.linalg.norm(deep - ep.ecm[k0:], axis=1)
    assert gap[0] == pytest.approx(4e-3, abs=1e-4) and gap.max() < 4e-3 + 1e-3 * 60


def test_free_run_chunks_bookkeeping_with_a_persistence_net(clean_episode):
    """The untrained residual GRU outputs "no change", so its free run holds still: worked by hand,
    each chunk's target is the teacher's run from a camera at rest where the previous chunk ended."""
    from surgkit.models import registry

    ep = _camera_episode(clean_episode)
    S = 600
    ctx = expert_context(ep)[None, :S]
    x = gru_rows(ep.psm1, ep.psm2, ep.ecm)[None, :S]
    _, net = registry.build("gru", {"input_frame": "camera_zone"})
    K = np.asarray(KEYHOLE_M)
    tot, cnt = free_run_chunks(net, None, x, ctx, 50, 50, K, train=False)
    assert cnt == (S - 49) * 3
    want, e1, e2 = 0.0, x[0, 49, 6:9], x[0, 48, 6:9]
    for c0 in range(49, S, 50):
        c1 = min(S, c0 + 50)
        run = expert_run(e1[None], e2[None], x[:, c0:c1, :6], ctx[:, c0:c1], K)[0]
        want += float(np.sum((run - e1) ** 2))  # the net stays at e1 all chunk
        e2 = e1  # at rest from now on
    assert tot == pytest.approx(want, rel=1e-4)
    assert math.sqrt(tot / cnt) > 1e-4  # the teacher moves within 0.5 s, so holding still is not free


def test_expert_refuses_a_different_teacher(clean_episode):
    from surgkit.core.errors import SurgkitError

    ep = _camera_episode(clean_episode)
    ep.streams["ecm_cmd_m"] = ep.streams["ecm_cmd_m"] + 1e-4
    with pytest.raises(SurgkitError, match="does not reproduce"):
        expert_context(ep)


def _steady(ins, tools_off_axis_m, still=True, L=0.2, a=0.6):
    """One row: a camera at rest at insertion ``ins`` on the line to an aim point L from the
    keyhole, both tools ``tools_off_axis_m`` off the axis at the aim point's depth."""
    K = np.asarray(KEYHOLE_M, float)
    u = np.array([0.0, 0.6, -0.8])
    aim = K + L * u
    side = np.array([1.0, 0.0, 0.0])
    e = K + ins * u
    x = np.concatenate([aim + tools_off_axis_m * side, aim - tools_off_axis_m * side, e])[None, None]
    x = np.repeat(x, 3, 1)  # e(k-1) = e(k-2): at rest
    ctx = np.concatenate([u, [L, 0.0, float(still), a, 1.0]])[None, None]
    return x, np.repeat(ctx, 3, 1), K, u, e, a


@pytest.mark.parametrize("off_axis_mm,still,expect_mm", [
    (1.0, True, +1.0),    # tools near the centre of the image: zoom in 1 mm
    (60.0, True, -1.0),   # tools far out: zoom out
    (30.0, True, 0.0),    # between the inner and outer zones: hold
    (1.0, False, 0.0),    # tools not stationary: never zoom
])
def test_expert_zoom_hand_worked(off_axis_mm, still, expect_mm):
    ins = 0.10  # camera 0.10 m short of the aim point (distance clamp [0.05, 0.20] is inactive)
    x, ctx, K, u, e, a = _steady(ins, off_axis_mm * 1e-3, still)
    from surgkit.core.geometry import DEFAULT_CAMERA

    # the tools' radial fraction seen from 0.1 m (fx / width = 0.65 for 60 deg, 640 x 480): 0.0065, 0.39, 0.19
    r = DEFAULT_CAMERA.fx / DEFAULT_CAMERA.width_px * off_axis_mm * 1e-3 / 0.10
    assert (r < 0.1) == (off_axis_mm == 1.0) and (r > 0.3) == (off_axis_mm == 60.0)
    lab = expert_labels(x, ctx, K)[0, -1]
    # the servo moves (1 - a) of the command's 1 mm step, along the camera axis
    np.testing.assert_allclose(lab - e, (1 - a) * expect_mm * 1e-3 * u, atol=1e-12)


def test_expert_clamps_and_keeps_an_offset_history():
    # a camera 3 mm deeper than any teacher run, tools in the hold band: the label keeps it there
    # (the teacher has no memory but the insertion), it does not pull back to a run it cannot see
    x, ctx, K, u, e, a = _steady(0.103, 30e-3, True)
    np.testing.assert_allclose(expert_labels(x, ctx, K)[0, -1], e, atol=1e-12)
    # zooming in past the distance clamp (camera-to-aim >= 0.05 m): the command stops at L - 0.05
    x, ctx, K, u, e, a = _steady(0.1505, 0.1e-3, True)
    lab = expert_labels(x, ctx, K)[0, -1]
    np.testing.assert_allclose(lab, a * e + (1 - a) * (K + 0.15 * u), atol=1e-12)


def test_epoch_lr_schedule():
    assert [geometric_lr(e, lr=1e-3, lr_final=1e-5, epochs=3) for e in (1, 2, 3)] == pytest.approx([1e-3, 1e-4, 1e-5])
    assert geometric_lr(7, lr=1e-3, lr_final=0.0, epochs=1000) == 1e-3


@pytest.fixture(scope="module")
def synth_file(tmp_path_factory):
    from surgkit.systems.camera.synth import generate

    p = tmp_path_factory.mktemp("synth") / "cam.h5"
    generate(p, minutes=1.5, seed=5, episode_seconds=10.0)
    return p


def test_frame_losses_hand_worked():
    err = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 1.0]])  # output units (mm)
    assert float(frame_loss(err, "mse")) == pytest.approx((25 / 3 + 1 / 3) / 2)
    d = math.hypot(5.0, EUCLID_SMOOTH) - EUCLID_SMOOTH, math.hypot(1.0, EUCLID_SMOOTH) - EUCLID_SMOOTH
    assert float(frame_loss(err, "euclid")) == pytest.approx((d[0] + d[1]) / 2)
    # frame weights: 1 and 3
    assert float(frame_loss(err, "euclid", torch.tensor([1.0, 3.0]))) == pytest.approx((d[0] + 3 * d[1]) / 4)
    # the smoothing keeps the gradient at zero error defined (and zero)
    z = torch.zeros(1, 3, requires_grad=True)
    frame_loss(z, "euclid").backward()
    assert torch.equal(z.grad, torch.zeros(1, 3))
    # the reported sums: per coordinate for mse (m^2), per frame for euclid (m)
    e_m = err.numpy() * 1e-3
    assert loss_sum(e_m, "mse") == (pytest.approx(26e-6), 6)
    assert loss_sum(e_m, "euclid") == (pytest.approx(6e-3), 2)


@pytest.mark.parametrize("label,loss,ema", [("expert", "mse", 0.0), ("expert-run", "mse", 0.0),
                                            ("expert", "euclid", 0.9), ("expert-run", "euclid", 0.9)])
def test_training_with_expert_labels_and_resume(synth_file, tmp_path, label, loss, ema):
    cfg = dict(lr=1e-3, batch_size=4, windows_per_epoch=600, valid_windows=600, rollout_p=1.0,
               rollout_label=label, rollout_leash_mm=30.0, segment_len=200, lr_final=1e-4, rollout_weight=0.1,
               loss=loss, ema=ema)
    mc = {"input_frame": "camera_zone"}
    full = train("gru", synth_file, tmp_path / "full", seed=1, cfg=TrainConfig(epochs=2, **cfg), model_config=mc)
    assert full["epochs"] == 2 and math.isfinite(full["best_valid_loss"])
    train("gru", synth_file, tmp_path / "part", seed=1, cfg=TrainConfig(epochs=1, **cfg), model_config=mc)
    train("gru", synth_file, tmp_path / "part", seed=1, cfg=TrainConfig(epochs=2, **cfg), resume=True)
    a = torch.load(tmp_path / "full" / "model.pt", weights_only=False)["train_state"]
    b = torch.load(tmp_path / "part" / "model.pt", weights_only=False)["train_state"]
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    assert [h["lr"] for h in a["history"]] == pytest.approx([1e-3, 1e-4])
    if ema:  # the average is restored on resume
        for k, v in a["ema"].items():
            assert torch.equal(v, b["ema"][k]), k


def test_a_vanishing_average_is_the_raw_weights(synth_file, tmp_path):
    cfg = dict(lr=1e-3, batch_size=4, windows_per_epoch=400, valid_windows=400, rollout_p=0.0, segment_len=200,
               epochs=1)
    mc = {"input_frame": "camera_zone"}
    train("gru", synth_file, tmp_path / "raw", seed=4, cfg=TrainConfig(**cfg), model_config=mc)
    train("gru", synth_file, tmp_path / "avg", seed=4, cfg=TrainConfig(ema=1e-12, **cfg), model_config=mc)
    a = torch.load(tmp_path / "raw" / "model.pt", weights_only=False)
    b = torch.load(tmp_path / "avg" / "model.pt", weights_only=False)
    for k, v in a["state_dict"].items():
        torch.testing.assert_close(b["state_dict"][k], v, rtol=0, atol=1e-7)
    # a real average: it is what is kept (epoch 1 is always the best so far), and it lags the raw weights
    train("gru", synth_file, tmp_path / "avg9", seed=4, cfg=TrainConfig(ema=0.9, **cfg), model_config=mc)
    c = torch.load(tmp_path / "avg9" / "model.pt", weights_only=False)
    assert all(torch.equal(v, c["train_state"]["ema"][k]) for k, v in c["state_dict"].items())
    assert not torch.equal(c["state_dict"]["dense_4.weight"], c["train_state"]["model"]["dense_4.weight"])
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "bad", "--loss", "l1")
    assert code == 2 and "--loss" in err and len(err.strip().splitlines()) == 1


def test_expert_needs_autocamera_teacher_data(tmp_path):
    from test_camera_models import stand_in_episodes

    ids = [f"ep{e:02d}" for e in range(8)]
    p = write_file(tmp_path / "s.h5", stand_in_episodes(), "test",
                   splits={"gru/train": ids[:5], "gru/valid": ids[5:7], "gru/test": ids[7:]})
    code, _, err = run_cli("train", "gru", "--data", p, "--out", tmp_path / "r", "--rollout-label", "expert",
                           "--windows-per-epoch", "100", "--epochs", "1")
    assert code == 2 and "ecm_tau_s" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli("train", "gru", "--data", p, "--out", tmp_path / "r", "--rollout-label", "bogus")
    assert code == 2 and "--rollout-label" in err
    assert not (tmp_path / "r" / "model.pt").exists()


def test_fine_tune_from_another_run_keeps_its_options_and_statistics(synth_file, tmp_path):
    base = dict(lr=1e-3, batch_size=4, windows_per_epoch=400, valid_windows=400, segment_len=200, normalize=True)
    train("gru", synth_file, tmp_path / "stage1", seed=2, cfg=TrainConfig(epochs=1, rollout_p=0.0, **base),
          model_config={"input_frame": "camera_zone"})
    code, out, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "stage2",
                             "--init-from", tmp_path / "stage1", "--rollout-label", "expert-run",
                             "--rollout-p", "1", "--rollout-noise-mm", "0.02", "--rollout-weight", "0.1",
                             "--epochs", "1", "--windows-per-epoch", "400", "--valid-windows", "400",
                             "--batch-size", "4", "--lr", "1e-4", "--normalize")
    assert code == 0, err
    a = torch.load(tmp_path / "stage1" / "model.pt", weights_only=False)
    b = torch.load(tmp_path / "stage2" / "model.pt", weights_only=False)
    assert b["config"]["input_frame"] == "camera_zone"  # taken from the first run, not the CLI default
    assert b["norm"] == a["norm"]  # the weights were trained with these statistics
    assert b["extra"]["init_from"].endswith("stage1/model.pt")
    # one epoch of closed-loop batches moved the weights away from the first run's
    assert not torch.equal(a["state_dict"]["dense_4.weight"], b["train_state"]["model"]["dense_4.weight"])
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "s3",
                           "--init-from", tmp_path / "nowhere")
    assert code == 2 and len(err.strip().splitlines()) == 1


def test_cli_out_axes_loss_and_ema_reach_the_checkpoint(synth_file, tmp_path):
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "r", "--input-frame",
                           "camera_zone", "--out-axes", "camera", "--loss", "euclid", "--ema", "0.9",
                           "--epochs", "1", "--windows-per-epoch", "200", "--valid-windows", "200",
                           "--batch-size", "2", "--rollout-p", "0")
    assert code == 0, err
    ck = torch.load(tmp_path / "r" / "model.pt", weights_only=False)
    assert ck["config"]["out_axes"] == "camera"
    assert ck["train_state"]["train_config"]["loss"] == "euclid" and ck["train_state"]["train_config"]["ema"] == 0.9
    assert ck["extra"]["loss"] == "euclid"
    # the step in endoscope axes needs an endoscope-axes input frame
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "r2", "--out-axes", "camera",
                           "--epochs", "1")
    assert code == 2 and "out_axes" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r2" / "model.pt").exists()


def test_eval_rollout_breaks_the_zoom_down_by_the_teachers_gates(synth_file, tmp_path):
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "r", "--input-frame", "camera_zone",
                           "--epochs", "1", "--windows-per-epoch", "300", "--valid-windows", "200", "--batch-size", "4",
                           "--rollout-p", "0", "--segment-len", "200", "--seed", "3", "--lr", "1e-3")
    assert code == 0, err
    from surgkit.systems.camera.eval import GATE_STATES, evaluate

    res = evaluate(tmp_path / "r", synth_file, rollout_episodes=1, log=lambda m: None)
    zg = res["rollout"]["zoom_gates"]
    assert zg["episodes"] == 1 and set(GATE_STATES) <= set(zg)
    assert sum(zg[k]["n"] for k in GATE_STATES) == res["rollout"]["n"] - 2


def test_retired_options_are_gone_and_old_runs_still_resume(synth_file, tmp_path):
    """The options no recipe used are not accepted any more; a checkpoint that stored them at the
    value under which they did nothing resumes, one that used them is a one-line error."""
    for opt, val in (("--warp-p", "0.5"), ("--restart-p", "1"), ("--ecm-noise-p", "0.1"), ("--rollout-kicks", "1"),
                     ("--decision-weight", "2"), ("--expert-weights", "label"), ("--loss-frame", "tools"),
                     ("--select-episodes", "3")):
        code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "bad", opt, val)
        assert code == 2 and opt in err, (opt, err)
    from surgkit.core.errors import SurgkitError
    from surgkit.systems.camera.train import config_from_saved

    old = dict(TrainConfig().__dict__, ecm_noise_p=0.0, ecm_noise_mm=0.5, restart_p=0.0, restart_mm=20.0,
               warp_p=0.0, decision_weight=1.0, expert_weights="recording", loss_frame="tip", select_episodes=0,
               rollout_kicks=0.0, ecm_noise_jitter_mm=0.02)
    old.pop("device")
    assert config_from_saved(old) == TrainConfig()
    with pytest.raises(SurgkitError, match="warp_p"):
        config_from_saved(dict(old, warp_p=0.5))


def test_max_minutes_is_a_safety_net_that_fails_the_run(synth_file, tmp_path, monkeypatch):
    """A run the wall-clock cap stops keeps its last checkpoint and fails with a one-line error
    naming --max-minutes (exit 2), so a Makefile target never quietly reports a shorter run."""
    import surgkit.train.engine as engine

    monkeypatch.setattr(engine.TimeBudget, "spent_s", lambda self: 40.0)  # each epoch "takes" 40 s
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "r", "--input-frame", "camera_zone",
                           "--epochs", "3", "--windows-per-epoch", "200", "--valid-windows", "200", "--batch-size", "4",
                           "--rollout-p", "0", "--segment-len", "200", "--max-minutes", "1")
    last = err.strip().splitlines()[-1]  # the epochs' log lines come first
    assert code == 2 and last.startswith("error:") and "--max-minutes" in last and "epoch 1 is kept" in last, err
    ck = torch.load(tmp_path / "r" / "model.pt", weights_only=False)
    assert ck["train_state"]["epoch"] == 1  # 40 s + 40 s for the next would pass 60 s: epoch 1 is kept


def test_device_option(synth_file, tmp_path):
    code, _, err = run_cli("train", "dense", "--data", synth_file, "--out", tmp_path / "r", "--device", "tpu")
    assert code == 2 and "--device" in err and len(err.strip().splitlines()) == 1
    if not torch.cuda.is_available():
        code, _, err = run_cli("train", "dense", "--data", synth_file, "--out", tmp_path / "r", "--device", "cuda")
        assert code == 2 and "cuda" in err and len(err.strip().splitlines()) == 1
    s = train("dense", synth_file, tmp_path / "cpu", cfg=TrainConfig(epochs=1, batch_size=256, device="cpu"))
    assert s["device"] == "cpu"


def test_zoom_gate_steps_on_the_teachers_own_run_and_a_frozen_camera(clean_episode):
    from surgkit.systems.camera.eval import GATE_STATES, _gate_summary, zoom_gate_steps

    ep = _camera_episode(clean_episode)
    g = zoom_gate_steps(ep, ep.ecm)  # the teacher's own (noise-free) run: model step == teacher step
    assert set(g) == set(GATE_STATES)
    assert sum(len(v) for v in g.values()) == ep.n - 2
    for v in g.values():
        np.testing.assert_allclose(v[:, 0], v[:, 1], atol=1e-6)
    s = _gate_summary([g])
    assert s["still_zoom_in"]["n"] > 0 and s["still_zoom_in"]["teacher_step_mm"] > 0.3
    # holding: no zoom steps (a re-aim or the distance clamp can still move the tip along the scope)
    assert abs(s["moving_zoom_in"]["teacher_step_mm"]) < 0.05 and s["still_hold"]["model_frac_over_0.3mm"] < 0.02
    # a camera frozen far back along its first scope line never steps; the tools look small from
    # there, so whenever they are still the teacher would zoom in
    K = np.asarray(KEYHOLE_M)
    frozen = np.repeat((K + 0.3 * (ep.ecm[0] - K))[None], ep.n, 0)
    f = _gate_summary([zoom_gate_steps(ep, frozen)])
    assert all(v["model_step_mm"] == 0.0 for v in f.values() if v["n"])
    assert f["still_zoom_in"]["n"] > 0 and f["still_zoom_in"]["teacher_step_mm"] > 0.3
    # not an autocamera recording that the teacher can label: no breakdown
    bad = CameraEpisode("x", ep.psm1, ep.psm2, ep.ecm, "autocamera", 100.0, {}, {})
    assert zoom_gate_steps(bad, ep.ecm) is None


def test_start_p_moves_segments_to_episode_starts_and_is_inert_at_zero():
    rng = np.random.default_rng(0)
    eps = [CameraEpisode(id=f"e{i}", psm1=rng.normal(size=(n, 3)), psm2=rng.normal(size=(n, 3)),
                         ecm=rng.normal(size=(n, 3)), operator=op)
           for i, (n, op) in enumerate([(400, "autocamera"), (300, "joystick"), (500, "autocamera"), (100, "joystick")])]
    g = GRUData(eps, 49)
    g.ep_auto = np.array([e.operator == "autocamera" for e in eps])
    seg = 200  # the last episode (100 + 49 rows) cannot hold a segment
    # start_p = 0 draws exactly what the uniform sampler always drew
    a = g.sample_starts(np.random.default_rng(5), 1000, seg)
    b = g.sample_starts(np.random.default_rng(5), 1000, seg, start_p=0.0)
    np.testing.assert_array_equal(a, b)
    firsts = set(g.ep_start[:3].tolist())
    assert np.mean([s in firsts for s in a]) < 0.02  # uniform starts: an episode's first row is rare
    # start_p = 1: every segment starts at an eligible episode's first (padded) row, all of them drawn
    c = g.sample_starts(np.random.default_rng(5), 600, seg, start_p=1.0)
    assert set(c.tolist()) == firsts
    # only_auto keeps to the autocamera episodes; a fraction p moves (binomial, n = 4000, 5 sigma)
    d = g.sample_starts(np.random.default_rng(6), 4000, seg, only_auto=True, start_p=0.3)
    auto_firsts = {int(g.ep_start[0]), int(g.ep_start[2])}
    moved = np.array([s in auto_firsts for s in d])
    assert abs(moved.mean() - 0.3) < 5 * np.sqrt(0.3 * 0.7 / 4000) + 0.01
    ends = g.ep_start + g.ep_len
    e = np.searchsorted(g.ep_start, d, side="right") - 1
    assert np.all(g.ep_auto[e]) and np.all(d + seg <= ends[e])


def test_cli_start_p_reaches_the_checkpoint_and_is_validated(synth_file, tmp_path):
    args = ["--input-frame", "camera_zone", "--out-axes", "camera", "--epochs", "1", "--windows-per-epoch", "300",
            "--valid-windows", "200", "--batch-size", "4", "--rollout-p", "0", "--segment-len", "200", "--seed", "3"]
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "s", "--start-p", "0.5", *args)
    assert code == 0, err
    a = torch.load(tmp_path / "s" / "model.pt", weights_only=False)
    assert a["train_state"]["train_config"]["start_p"] == 0.5 and a["config"]["input_frame"] == "camera_zone"
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "bad", "--start-p", "1.5")
    assert code == 2 and "--start-p" in err


def test_free_rollout_is_evals_rollout_score(synth_file, tmp_path):
    """The batched free run that ``--select rollout`` scores equals ``surgkit eval``'s per-tick
    streaming rollout (a different implementation: the numpy policy) on the same episodes."""
    from surgkit.systems.camera.eval import evaluate
    from surgkit.models import registry
    from surgkit.models import checkpoint as ckpt

    cfg = TrainConfig(lr=1e-3, batch_size=4, epochs=1, windows_per_epoch=400, valid_windows=200, rollout_p=0.0,
                      segment_len=200, normalize=True)
    train("gru", synth_file, tmp_path / "r", seed=2, cfg=cfg, model_config={"input_frame": "camera_zone",
                                                                          "out_axes": "camera"})
    res = evaluate(tmp_path / "r", synth_file)  # every episode; rollout over the autocamera ones
    p = ckpt.load(tmp_path / "r" / "model.pt", expect_model="gru")
    _, m = registry.build("gru", p["config"])
    m.load_state_dict(p["state_dict"])
    eps = [e for e in load_episodes(synth_file) if e.operator == "autocamera"]
    mm, n = free_rollout_mm(m, eps)
    assert n == res["rollout"]["n"] == sum(e.n for e in eps)
    assert mm == pytest.approx(res["rollout"]["mean_mm"], rel=1e-3)  # float32 torch against float32 numpy
    assert free_rollout_mm(m, []) [1] == 0


def test_select_rollout_keeps_the_epoch_with_the_best_free_run(synth_file, tmp_path):
    cfg = dict(lr=3e-3, batch_size=4, windows_per_epoch=400, valid_windows=200, rollout_p=0.0, segment_len=200,
               normalize=True, epochs=3)
    mc = {"input_frame": "camera_zone", "out_axes": "camera"}
    s = train("gru", synth_file, tmp_path / "sel", seed=4, cfg=TrainConfig(select="rollout", **cfg), model_config=mc)
    ts = torch.load(tmp_path / "sel" / "model.pt", weights_only=False)["train_state"]
    ro = [h["valid_rollout_mm"] for h in ts["history"]]
    assert len(ro) == 3 and all(math.isfinite(v) and v > 0 for v in ro)
    assert s["best_epoch"] == int(np.argmin(ro)) + 1 and s["best_valid_rollout_mm"] == min(ro)
    assert s["best_valid_loss"] == ts["history"][s["best_epoch"] - 1]["valid_loss"] and s["select"] == "rollout"
    assert "valid_rollout_mm" in (tmp_path / "sel" / "loss.csv").read_text().splitlines()[0]
    # the default keeps selecting on the loss, and its history has no free-run column
    d = train("gru", synth_file, tmp_path / "loss", seed=4, cfg=TrainConfig(**cfg), model_config=mc)
    hd = torch.load(tmp_path / "loss" / "model.pt", weights_only=False)["train_state"]["history"]
    assert "valid_rollout_mm" not in hd[0] and d["best_valid_loss"] == min(h["valid_loss"] for h in hd)
    # the same seed trains the same weights either way: selection only picks among them
    assert [h["train_loss"] for h in hd] == [h["train_loss"] for h in ts["history"]]
    for args, field in ((["gru", "--select", "free"], "--select"), (["dense", "--select", "rollout"], "--select")):
        code, _, err = run_cli("train", *args, "--data", synth_file, "--out", tmp_path / "bad")
        assert code == 2 and field in err and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "bad" / "model.pt").exists()


def test_select_from_skips_the_free_runs_of_epochs_that_cannot_be_kept(synth_file, tmp_path):
    """With --select-from 3 the first two epochs train exactly as before (same losses) but are neither
    scored by their free run nor kept; the kept epoch is the best free run from epoch 3 on."""
    cfg = dict(lr=3e-3, batch_size=4, windows_per_epoch=400, valid_windows=200, rollout_p=0.0, segment_len=200,
               normalize=True, epochs=4, select="rollout")
    mc = {"input_frame": "camera_zone", "out_axes": "camera"}
    full = train("gru", synth_file, tmp_path / "all", seed=4, cfg=TrainConfig(**cfg), model_config=mc)
    late = train("gru", synth_file, tmp_path / "late", seed=4, cfg=TrainConfig(select_from=3, **cfg), model_config=mc)
    ha = torch.load(tmp_path / "all" / "model.pt", weights_only=True)["train_state"]["history"]
    hl = torch.load(tmp_path / "late" / "model.pt", weights_only=True)["train_state"]["history"]
    assert [h["train_loss"] for h in hl] == [h["train_loss"] for h in ha]
    assert [h["valid_loss"] for h in hl] == [h["valid_loss"] for h in ha]
    assert ["valid_rollout_mm" in h for h in hl] == [False, False, True, True]
    assert [h["valid_rollout_mm"] for h in hl[2:]] == [h["valid_rollout_mm"] for h in ha[2:]]
    late_best = min((3, 4), key=lambda e: ha[e - 1]["valid_rollout_mm"])
    assert late["best_epoch"] == late_best and full["best_epoch"] in (1, 2, 3, 4)
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "bad", "--epochs", "2",
                           "--select-from", "3")
    assert code == 2 and "--select-from" in err and len(err.strip().splitlines()) == 1, err


def test_best_scores_report_the_kept_epochs_loss_under_either_selection():
    from surgkit.systems.camera.train import best_scores

    hist = [{"epoch": 1, "valid_loss": 3.0, "valid_rollout_mm": 9.0},
            {"epoch": 2, "valid_loss": 1.0, "valid_rollout_mm": 7.0},
            {"epoch": 3, "valid_loss": 2.0, "valid_rollout_mm": 6.0}]
    assert best_scores(hist, 2, 1.0, "loss") == {"best_valid_loss": 1.0}
    # kept by the free run: epoch 3, whose loss (2.0) is not the best loss
    assert best_scores(hist, 3, 6.0, "rollout") == {"best_valid_loss": 2.0, "best_valid_rollout_mm": 6.0}


def test_pick_keeps_the_run_with_the_best_validation_free_run(synth_file, tmp_path):
    """`surgkit train pick` scores every run's free run on its own validation autocamera episodes, keeps the
    lowest (recomputed here), copies that run with pick.json beside it, and refuses what it cannot compare."""
    import json
    from pathlib import Path

    from surgkit.models import checkpoint as ckpt

    cfg = dict(lr=3e-3, batch_size=4, windows_per_epoch=300, valid_windows=200, rollout_p=0.0, segment_len=200,
               normalize=True, epochs=1)
    mc = {"input_frame": "camera_zone", "out_axes": "camera"}
    runs = [tmp_path / f"s{s}" for s in (0, 1)]
    for s, r in zip((0, 1), runs):
        train("gru", synth_file, r, seed=s, cfg=TrainConfig(**cfg), model_config=mc)
    out, js = tmp_path / "best", tmp_path / "pick.json"
    code, stdout, err = run_cli("train", "pick", *runs, "--data", synth_file, "--out", out, "--json-out", js)
    assert code == 0, err
    rec = json.loads(stdout)
    assert json.loads(js.read_text()) == rec == json.loads((out / "pick.json").read_text())
    payload = ckpt.load(runs[0])
    eps = [e for e in load_episodes(synth_file, payload["extra"]["valid_episodes"]) if e.operator == "autocamera"]
    mine = {}
    for r in runs:
        _, m = ckpt.build_model(ckpt.load(r))
        mine[str(r)] = free_rollout_mm(m, eps)[0]
    assert rec["valid_rollout_mm"] == pytest.approx(mine, rel=1e-9) and rec["episodes"] == len(eps) > 0
    assert rec["picked"] == min(mine, key=mine.get) and rec["n"] == sum(e.n for e in eps)
    assert (out / "model.pt").read_bytes() == (Path(rec["picked"]) / "model.pt").read_bytes()
    # an existing output needs --force; a run trained on other validation episodes cannot be compared
    code, _, err = run_cli("train", "pick", *runs, "--data", synth_file, "--out", out)
    assert code == 2 and "--force" in err and len(err.strip().splitlines()) == 1
    other = tmp_path / "other"
    p = ckpt.load(runs[1])
    p["extra"]["valid_episodes"] = p["extra"]["valid_episodes"][:-1]
    other.mkdir()
    torch.save({k: v for k, v in p.items() if k != "path"}, other / "model.pt")
    code, _, err = run_cli("train", "pick", runs[0], other, "--data", synth_file, "--out", tmp_path / "x")
    assert code == 2 and "valid_episodes" in err and not (tmp_path / "x").exists()
    code, _, err = run_cli("train", "pick", runs[0], tmp_path / "nothing", "--data", synth_file, "--out", tmp_path / "x")
    assert code == 2 and "nothing" in err and not (tmp_path / "x").exists()
    # the same episode ids in a file with other content (a regenerated set): refused by the digest
    import shutil

    import h5py
    changed = tmp_path / "changed.h5"
    shutil.copy(synth_file, changed)
    with h5py.File(changed, "a") as h:
        h.attrs["note"] = "x" * 4096
    code, _, err = run_cli("train", "pick", *runs, "--data", changed, "--out", tmp_path / "x")
    assert code == 2 and "data.digest" in err and "changed.h5" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()
