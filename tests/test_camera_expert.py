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
from surgkit.systems.camera.train import (CTX_COLS, EUCLID_SMOOTH, CameraEpisode, TrainConfig, epoch_lr, expert_context,
                                  expert_active, expert_labels, expert_run, frame_loss, free_run_chunks, gru_rows, loss_sum, self_rollout,
                                  teacher_restarts, train, zoom_kicks)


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


def test_expert_active_is_the_recordings_active_frames_on_its_own_history(clean_episode):
    from surgkit.systems.camera.synth import active_frames

    ep = _camera_episode(clean_episode)
    ctx = expert_context(ep)
    x = gru_rows(ep.psm1, ep.psm2, ep.ecm)[None]
    act = expert_active(x, ctx[None])[0]
    cmd = ep.streams["ecm_cmd_m"]
    rec = active_frames(cmd, np.linalg.norm(cmd - KEYHOLE_M, axis=1)) > 0
    assert act.shape == (ep.n,) and 20 < rec[2:].sum() < ep.n - 2  # both kinds of rows are checked
    assert np.array_equal(act[2:], rec[2:])  # rows 0-1 lack the servo inversion's two-tick history


def test_expert_active_judges_the_models_own_camera(clean_episode):
    """A camera pushed 2 cm deeper than the recording, with the tools still: the teacher would zoom
    out from there (active) on rows where the recording itself holds (idle)."""
    from surgkit.systems.camera.synth import active_frames

    ep = _camera_episode(clean_episode)
    ctx = expert_context(ep)
    K = np.asarray(KEYHOLE_M)
    u = (ep.ecm - K) / np.linalg.norm(ep.ecm - K, axis=1, keepdims=True)
    deep = ep.ecm + 0.02 * u
    xd = gru_rows(ep.psm1, ep.psm2, deep)[None]  # row k reads deep(k - 1)
    act = expert_active(xd, ctx[None])[0]
    cmd = ep.streams["ecm_cmd_m"]
    rec = active_frames(cmd, np.linalg.norm(cmd - K, axis=1)) > 0
    still_idle = (ctx[:, 5] > 0.5) & ~rec
    still_idle[:2] = False
    assert still_idle.sum() > 20
    # deeper in, the tools sit further out in the image: beyond the outer zone the still teacher zooms
    lab = expert_labels(xd, ctx[None])[0]
    zoom_out = still_idle & (np.sum((lab - xd[0, :, 6:9]) * u, 1) < -1e-7)
    assert zoom_out.sum() > 10 and act[zoom_out].all()
    assert not np.array_equal(act[2:], rec[2:])


def test_expert_zoom_rows_are_the_zoom_decisions_not_the_reaims(clean_episode):
    """``--expert-weights zoom``: on the teacher's own history, the rows where it zooms plus the
    rows whose history still shows the zoom (the servo's tail); never a pure re-aim. From a camera
    whose history creeps along the scope while the teacher holds, the creeping rows are marked."""
    from surgkit.systems.camera.train import ZOOM_HISTORY_M

    ep = _camera_episode(clean_episode)
    ctx = expert_context(ep)
    K = np.asarray(KEYHOLE_M)
    x = gru_rows(ep.psm1, ep.psm2, ep.ecm)[None]
    lab, zm = expert_labels(x, ctx[None], with_active="zoom")
    _, act = expert_labels(x, ctx[None], with_active=True)
    np.testing.assert_array_equal(lab, expert_labels(x, ctx[None]))  # the labels do not change
    zm, act = zm[0], act[0]
    cmd = ep.streams["ecm_cmd_m"]
    ins_cmd = np.linalg.norm(cmd - K, axis=1)
    zoom_tick = np.r_[False, np.abs(np.diff(ins_cmd)) > 1e-6]  # the recording's own zoom ticks
    hist = np.r_[False, np.abs(np.diff(np.linalg.norm(ep.ecm - K, axis=1))) > ZOOM_HISTORY_M]
    want = zoom_tick | np.r_[False, hist[:-1]]  # row k reads ecm(k - 1): the history lags a row
    assert zoom_tick.sum() > 10 and np.array_equal(zm[2:], want[2:])
    reaim_only = act & ~want
    assert reaim_only[2:].sum() > 10 and not zm[reaim_only].any()  # re-aims are not zoom rows
    # a history creeping 0.1 mm per tick along the scope on still, idle rows: marked as zoom rows
    u = (ep.ecm - K) / np.linalg.norm(ep.ecm - K, axis=1, keepdims=True)
    still_idle = (ctx[:, 5] > 0.5) & ~want & ~act
    creep = ep.ecm + 1e-4 * np.cumsum(still_idle)[:, None] * u
    _, zc = expert_labels(gru_rows(ep.psm1, ep.psm2, creep)[None], ctx[None], with_active="zoom")
    crept = np.r_[False, still_idle[:-1]] & np.r_[False, False, still_idle[:-2]]
    assert crept.sum() > 20 and zc[0][crept].all() and not zm[crept].all()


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
    _, net = registry.build("gru", {"input_frame": "camera_axes"})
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


def test_zoom_kicks_push_a_resting_camera_along_the_scope(clean_episode):
    from surgkit.models import registry
    from surgkit.systems.camera.train import KICK_SPEED_MM, KICK_TICKS

    k = zoom_kicks(np.random.default_rng(0), 64, 300, 50, 2.0)
    assert not k[:, :50].any()
    speeds = np.abs(k[k != 0]) * 1e3
    assert speeds.min() >= KICK_SPEED_MM[0] and speeds.max() <= KICK_SPEED_MM[1]
    # runs of one kick are KICK_TICKS long unless cut by the segment's end or merged with another
    assert 0.5 < np.mean(np.count_nonzero(k, 1)) / (2.0 * np.mean(KICK_TICKS)) < 1.2
    # the untrained residual net holds still, so the free run moves by the kicks alone, along keyhole -> tip
    ep = _camera_episode(clean_episode)
    x = gru_rows(ep.psm1, ep.psm2, ep.ecm)[None, :120]
    _, net = registry.build("gru", {"input_frame": "camera_axes"})
    kick = np.zeros((1, 120))
    kick[0, 60:70] = 0.5e-3  # 10 ticks at 0.5 mm
    kick[0, 90:94] = -1e-3  # then 4 back at 1 mm
    xr = self_rollout(net, x, 50, kicks=kick, keyhole_m=np.asarray(KEYHOLE_M))
    e0 = x[0, 49, 6:9] + 0.0  # the warm-up's last output: the recorded e(48) (the net adds nothing)
    u = (e0 - KEYHOLE_M) / np.linalg.norm(e0 - KEYHOLE_M)
    np.testing.assert_allclose(xr[0, 65, 6:9], e0 + 6 * 0.5e-3 * u, atol=1e-9)
    np.testing.assert_allclose(xr[0, -1, 6:9], e0 + (5e-3 - 4e-3) * u, atol=1e-9)
    np.testing.assert_allclose(xr[0, :50], x[0, :50])  # the warm-up keeps the recorded history


def _segments(ep, starts, S):
    ctx = expert_context(ep)
    x = gru_rows(ep.psm1, ep.psm2, ep.ecm)
    idx = np.asarray(starts)[:, None] + np.arange(S)
    return x[idx], ep.ecm[idx], np.ones(idx.shape), ctx[idx]


def test_teacher_restarts_from_the_recorded_depth_reproduce_the_recording(clean_episode):
    ep = _camera_episode(clean_episode)
    x, y, w, c = _segments(ep, [2, 300, 900, 1300], 600)
    K = np.asarray(KEYHOLE_M)
    x2, y2, w2, pick = teacher_restarts(x, y, w, c, K, np.random.default_rng(0), 1.0, 0.0, 20.0, noise_m=0.0)
    assert list(pick) == [0, 1, 2, 3]
    np.testing.assert_allclose(y2, y, atol=1e-9)
    np.testing.assert_allclose(x2, x, atol=1e-9)
    # the re-derived active frames are the recording's (teacher_active), weighted 20
    from surgkit.systems.camera.synth import active_frames

    ins = np.linalg.norm(ep.streams["ecm_cmd_m"] - K, axis=1)
    act = active_frames(ep.streams["ecm_cmd_m"], ins) > 0
    for j, s0 in enumerate([2, 300, 900, 1300]):
        assert np.array_equal(w2[j, 1:] == 20.0, act[s0 + 1:s0 + 600])
    assert (w2 == 20.0).any() and w2[:, 0].tolist() == [1.0] * 4


def test_teacher_restarts_move_the_camera_along_the_scope_and_keep_the_rows_consistent(clean_episode):
    ep = _camera_episode(clean_episode)
    x, y, w, c = _segments(ep, [100, 700, 1200], 600)
    c[1, :, 7] = 0.0  # segment 1 pretends to be a joystick one: it must be left alone
    K = np.asarray(KEYHOLE_M)
    x2, y2, w2, pick = teacher_restarts(x, y, w, c, K, np.random.default_rng(3), 1.0, 15.0, 20.0, noise_m=0.0)
    assert list(pick) == [0, 2]
    assert np.array_equal(x2[1], x[1]) and np.array_equal(y2[1], y[1]) and np.array_equal(w2[1], w[1])
    np.testing.assert_array_equal(x2[..., :6], x[..., :6])  # the tools are the recording's
    np.testing.assert_array_equal(x2[:, 1:, 6:9], y2[:, :-1])  # row k reads ecm(k-1)
    ins = lambda e: np.linalg.norm(e - K, axis=-1)
    d0 = ins(y2[pick, 0]) - ins(y[pick, 0])
    assert np.all(np.abs(d0) <= 15e-3) and np.all(np.abs(d0) > 1e-4)
    # the first row moves along its own scope line only
    u = (y[pick, 0] - K) / ins(y[pick, 0])[:, None]
    np.testing.assert_allclose(y2[pick, 0], y[pick, 0] + d0[:, None] * u, atol=1e-12)
    # and the rest is the teacher's own run from there
    run = expert_run(y2[pick, 0], x2[pick, 0, 6:9], x[pick, 1:, :6], c[pick, 1:], K)
    np.testing.assert_allclose(y2[pick, 1:], run, atol=1e-12)
    # with p = 0 nothing changes
    x3, y3, w3, p3 = teacher_restarts(x, y, w, c, K, np.random.default_rng(3), 0.0, 15.0)
    assert len(p3) == 0 and x3 is x and y3 is y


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
    cfg = TrainConfig(lr=1e-3, lr_final=1e-5, epochs=3)
    assert [epoch_lr(cfg, e) for e in (1, 2, 3)] == pytest.approx([1e-3, 1e-4, 1e-5])
    assert epoch_lr(TrainConfig(lr=1e-3), 7) == 1e-3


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
    mc = {"input_frame": "camera_axes"}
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


def test_expert_weights_label_changes_only_the_dagger_rows_weights(synth_file, tmp_path):
    cfg = dict(lr=1e-3, batch_size=4, windows_per_epoch=600, valid_windows=600, rollout_p=1.0, rollout_label="expert",
               rollout_leash_mm=30.0, segment_len=200, active_weight=20.0, epochs=2)
    mc = {"input_frame": "camera_cue", "out_axes": "camera"}
    runs = {}
    for w in ("recording", "label", "zoom"):
        runs[w] = train("gru", synth_file, tmp_path / w, seed=3, cfg=TrainConfig(expert_weights=w, **cfg), model_config=mc)
        assert math.isfinite(runs[w]["best_valid_loss"])
    a = torch.load(tmp_path / "recording" / "model.pt", weights_only=False)["train_state"]["history"]
    b = torch.load(tmp_path / "label" / "model.pt", weights_only=False)["train_state"]["history"]
    assert a[0]["train_loss"] == b[0]["train_loss"]  # epoch 1 has no DAgger batches: identical
    assert a[1]["train_loss"] != b[1]["train_loss"]  # epoch 2's DAgger rows are weighted differently
    c = torch.load(tmp_path / "zoom" / "model.pt", weights_only=False)["train_state"]["history"]
    assert a[0]["train_loss"] == c[0]["train_loss"] and c[1]["train_loss"] not in (a[1]["train_loss"], b[1]["train_loss"])
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "bad", "--expert-weights", "teacher")
    assert code == 2 and "--expert-weights" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "bad" / "model.pt").exists()


def test_a_vanishing_average_is_the_raw_weights(synth_file, tmp_path):
    cfg = dict(lr=1e-3, batch_size=4, windows_per_epoch=400, valid_windows=400, rollout_p=0.0, segment_len=200,
               epochs=1)
    mc = {"input_frame": "camera_axes"}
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
          model_config={"input_frame": "camera_axes"})
    code, out, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "stage2",
                             "--init-from", tmp_path / "stage1", "--rollout-label", "expert-run",
                             "--rollout-p", "1", "--rollout-noise-mm", "0.02", "--rollout-weight", "0.1",
                             "--epochs", "1", "--windows-per-epoch", "400", "--valid-windows", "400",
                             "--batch-size", "4", "--lr", "1e-4", "--normalize")
    assert code == 0, err
    a = torch.load(tmp_path / "stage1" / "model.pt", weights_only=False)
    b = torch.load(tmp_path / "stage2" / "model.pt", weights_only=False)
    assert b["config"]["input_frame"] == "camera_axes"  # taken from the first run, not the CLI default
    assert b["norm"] == a["norm"]  # the weights were trained with these statistics
    assert b["extra"]["init_from"].endswith("stage1/model.pt")
    # one epoch of closed-loop batches moved the weights away from the first run's
    assert not torch.equal(a["state_dict"]["dense_4.weight"], b["train_state"]["model"]["dense_4.weight"])
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "s3",
                           "--init-from", tmp_path / "nowhere")
    assert code == 2 and len(err.strip().splitlines()) == 1


def test_cli_out_axes_loss_and_ema_reach_the_checkpoint(synth_file, tmp_path):
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "r", "--input-frame",
                           "camera_axes", "--out-axes", "camera", "--loss", "euclid", "--ema", "0.9",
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


def test_cli_teacher_restarts_train_and_reach_the_checkpoint(synth_file, tmp_path):
    args = ["--input-frame", "camera_axes", "--epochs", "1", "--windows-per-epoch", "300", "--valid-windows", "200",
            "--batch-size", "4", "--rollout-p", "0", "--segment-len", "200", "--seed", "3", "--lr", "1e-3"]
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "r", "--restart-p", "1",
                           "--restart-mm", "10", "--warp-p", "0.5", *args)
    assert code == 0, err
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "plain", *args)
    assert code == 0, err
    a = torch.load(tmp_path / "r" / "model.pt", weights_only=False)
    b = torch.load(tmp_path / "plain" / "model.pt", weights_only=False)
    tc = a["train_state"]["train_config"]
    assert tc["restart_p"] == 1.0 and tc["restart_mm"] == 10.0 and tc["warp_p"] == 0.5
    # the same seed, the same segments: only the restarted and sped-up camera histories differ
    assert not torch.equal(a["state_dict"]["dense_4.weight"], b["state_dict"]["dense_4.weight"])
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "bad", "--restart-p", "2")
    assert code == 2 and "--restart-p" in err
    with pytest.raises(Exception, match="restart"):
        train("gru", synth_file, tmp_path / "bad2", cfg=TrainConfig(restart_p=0.5, restart_mm=-1.0, epochs=1))
    # the eval's rollout breaks the free run's zoom down by the teacher's gates on a synth file
    from surgkit.systems.camera.eval import GATE_STATES, evaluate

    res = evaluate(tmp_path / "r", synth_file, rollout_episodes=1, log=lambda m: None)
    zg = res["rollout"]["zoom_gates"]
    assert zg["episodes"] == 1 and set(GATE_STATES) <= set(zg)
    assert sum(zg[k]["n"] for k in GATE_STATES) == res["rollout"]["n"] - 2


def test_teacher_warps_play_the_tools_twice_as_fast_under_the_teacher(clean_episode):
    from surgkit.systems.camera.synth import active_frames
    from surgkit.systems.camera.train import GRUData, teacher_warps

    ep = _camera_episode(clean_episode)
    g = GRUData([ep], 49, 20.0, expert=True)
    starts = np.array([60, 500])
    S = 300
    x, y, w = teacher_warps(g, starts, S, np.asarray(KEYHOLE_M), np.random.default_rng(0), 2, 20.0, noise_m=0.0)
    assert x.shape == (2, S, 9) and y.shape == (2, S, 3) and w.shape == (2, S)
    for j, s0 in enumerate(starts):
        np.testing.assert_array_equal(x[j, :, :6], g.rows[s0 + 2 * np.arange(S), :6])  # every other row
    np.testing.assert_array_equal(x[:, 1:, 6:9], y[:, :-1])  # row k reads ecm(k-1)
    # worked independently: the teacher stepped as a Policy on the fast tools, then the servo lag
    a = float(g.ctx[0, 6])
    pol = AutoCamera()
    pol.reset()
    tools = x[0, :, :6]
    e = g.target[60]
    want, cmds, ins = [e], [], []
    for k in range(S):
        obs = {"psm1_tip_m": tools[k, :3], "psm2_tip_m": tools[k, 3:]}
        if k == 0:
            obs["ecm_tip_m"] = e
        cmds.append(pol.step(obs))
        ins.append(pol.insertion_m)
        if k:
            e = a * e + (1 - a) * cmds[-1]
            want.append(e)
    np.testing.assert_allclose(y[0], np.array(want), atol=1e-12)
    act = active_frames(np.array(cmds), np.array(ins))[1:] > 0
    assert np.array_equal(w[0, 1:] == 20.0, act) and act.any()


def test_decision_frames_hand_worked_and_weighted(clean_episode):
    from surgkit.systems.camera.train import GRUData, decision_frames, frame_weights

    mm = 1e-3
    # hold, zoom in 3 ticks, hold, clamp nudge of 0.2 mm (not a zoom), zoom out 2 ticks, hold
    ins = np.cumsum([50, 0, 1, 1, 1, 0, 0, 0.2, -1, -1, 0, 0]) * mm
    want = [0, 0, 1, 0, 0, 1, 0, 0, 1, 0, 1, 0]
    assert decision_frames(ins).astype(int).tolist() == want
    cmd = np.zeros((len(ins), 3))
    cmd[:, 2] = ins
    w = frame_weights(cmd, ins, 20.0, 200.0)
    # decisions 200; other insertion changes (zoom ticks and the nudge) 20; the rest 1
    assert w.tolist() == [1, 1, 200, 20, 20, 200, 1, 20, 200, 20, 200, 1]
    assert frame_weights(cmd, ins, 20.0).tolist() == [1, 1, 20, 20, 20, 1, 1, 20, 20, 20, 1, 1]
    # the training data: recorded zoom starts and stops get the weight
    ep = _camera_episode(clean_episode)
    ep.streams["teacher_active"] = clean_episode.streams["teacher_active"]
    g = GRUData([ep], 49, 20.0, decision_weight=300.0)
    ins_rec = np.linalg.norm(ep.streams["ecm_cmd_m"] - KEYHOLE_M, axis=1)
    dec = decision_frames(ins_rec)
    assert dec.sum() >= 4 and np.all(g.weight[49:][dec] == 300.0)
    assert set(np.unique(g.weight[49:][~dec])) <= {1.0, 20.0}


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
    from surgkit.systems.camera.train import CameraEpisode, GRUData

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
    args = ["--input-frame", "camera_cue", "--out-axes", "camera", "--epochs", "1", "--windows-per-epoch", "300",
            "--valid-windows", "200", "--batch-size", "4", "--rollout-p", "0", "--segment-len", "200", "--seed", "3"]
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "s", "--start-p", "0.5", *args)
    assert code == 0, err
    a = torch.load(tmp_path / "s" / "model.pt", weights_only=False)
    assert a["train_state"]["train_config"]["start_p"] == 0.5 and a["config"]["input_frame"] == "camera_cue"
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "bad", "--start-p", "1.5")
    assert code == 2 and "--start-p" in err


def test_free_rollout_is_evals_rollout_score(synth_file, tmp_path):
    """The batched free run that ``--select rollout`` scores equals ``surgkit eval``'s per-tick
    streaming rollout (a different implementation: the numpy policy) on the same episodes."""
    from surgkit.systems.camera.eval import evaluate
    from surgkit.models import registry
    from surgkit.models import checkpoint as ckpt
    from surgkit.systems.camera.train import free_rollout_mm, load_episodes

    cfg = TrainConfig(lr=1e-3, batch_size=4, epochs=1, windows_per_epoch=400, valid_windows=200, rollout_p=0.0,
                      segment_len=200, normalize=True)
    train("gru", synth_file, tmp_path / "r", seed=2, cfg=cfg, model_config={"input_frame": "camera_cue",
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
    mc = {"input_frame": "camera_cue", "out_axes": "camera"}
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


def test_anchor_segments_start_from_the_episodes_anchors(clean_episode):
    """camera_anchor: a training segment cut from mid-episode begins with the anchors the whole
    episode has there (what the streaming policy, started at tick 0, sees), so its stillness cue
    equals the full pass's on every row; the other frames keep their cold start."""
    from surgkit.systems.camera.models.gru import Config, Model
    from surgkit.systems.camera.train import GRUData

    ep = _camera_episode(clean_episode)
    data = GRUData([ep], pad=49)
    net = Model(Config(input_frame="camera_anchor", out_axes="camera"))
    assert data.start_state(Model(Config(input_frame="camera_cue", out_axes="camera")), np.array([0])) is None
    starts = np.array([49 + 300, 49 + 1200])
    x, _ = data.segments(starts, 400)
    st = data.start_state(net, starts)
    full = torch.from_numpy(data.rows[None].astype(np.float32))
    with torch.no_grad():
        want = net.features(full)[0, :, 8]
        got = net._features(torch.from_numpy(x.astype(np.float32)), st[2])[0][..., 8]
        cold = net.features(torch.from_numpy(x.astype(np.float32)))[..., 8]
    for j, s0 in enumerate(starts):
        torch.testing.assert_close(got[j], want[s0:s0 + 400], rtol=0, atol=1e-5)
    assert not torch.allclose(cold, got, atol=1e-3)  # a cold start would put the anchors elsewhere


def test_tools_frame_err_hand_worked():
    """A camera 20 mm in along -z from the keyhole, the tools' midpoint 150 mm from it: a lateral
    tip error is magnified 7.5x (the image-centre shift at the tools), a zoom error is kept, the
    lever never shrinks an error and is capped."""
    from surgkit.systems.camera.train import TOOLS_LEVER_MAX, tools_frame_err

    K = np.array([0.0, 0.0, 0.0])
    ecm = torch.tensor([[0.0, 0.0, -0.02]])
    tools = torch.tensor([[0.01, 0.0, -0.15, -0.01, 0.0, -0.15]])
    lever = math.hypot(0.0, 0.15) / 0.02
    lat = tools_frame_err(torch.tensor([[0.3, 0.0, 0.0]]), ecm, tools, K)
    torch.testing.assert_close(lat, torch.tensor([[0.3 * lever, 0.0, 0.0]]))
    ax = tools_frame_err(torch.tensor([[0.0, 0.0, 1.0]]), ecm, tools, K)
    torch.testing.assert_close(ax, torch.tensor([[0.0, 0.0, 1.0]]))
    far = tools_frame_err(torch.tensor([[0.0, 0.5, 0.0]]), torch.tensor([[0.0, 0.0, -0.2]]), tools, K)
    torch.testing.assert_close(far, torch.tensor([[0.0, 0.5, 0.0]]))  # tools nearer than the tip: 1x
    deep = tools_frame_err(torch.tensor([[0.1, 0.0, 0.0]]), torch.tensor([[0.0, 0.0, -0.001]]), tools, K)
    torch.testing.assert_close(deep, torch.tensor([[0.1 * TOOLS_LEVER_MAX, 0.0, 0.0]]))


def test_loss_frame_tools_trains_and_is_validated(synth_file, tmp_path):
    cfg = dict(lr=1e-3, batch_size=4, windows_per_epoch=400, valid_windows=300, rollout_p=1.0,
               rollout_label="expert-run", rollout_leash_mm=30.0, segment_len=200, rollout_weight=0.1, epochs=2)
    mc = {"input_frame": "camera_cue", "out_axes": "camera"}
    a = train("gru", synth_file, tmp_path / "tip", seed=3, cfg=TrainConfig(**cfg), model_config=mc)
    b = train("gru", synth_file, tmp_path / "tools", seed=3, cfg=TrainConfig(loss_frame="tools", **cfg), model_config=mc)
    ha = torch.load(tmp_path / "tip" / "model.pt", weights_only=False)["train_state"]
    hb = torch.load(tmp_path / "tools" / "model.pt", weights_only=False)["train_state"]
    assert hb["train_config"]["loss_frame"] == "tools" and math.isfinite(b["best_valid_loss"])
    # the first step sees the same data and weights: the losses differ only through the gradients
    assert ha["history"][0]["train_loss"] != hb["history"][0]["train_loss"]
    code, _, err = run_cli("train", "gru", "--data", synth_file, "--out", tmp_path / "bad", "--loss-frame", "image")
    assert code == 2 and "--loss-frame" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "bad" / "model.pt").exists()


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
    from surgkit.systems.camera.train import free_rollout_mm, load_episodes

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
