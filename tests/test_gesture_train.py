"""End-to-end on tiny synthetic suturing: synth -> train (LOUO fold) -> online eval, resume, errors."""
import json

import numpy as np
import pytest
from conftest import run_cli

from surgkit.data.format import open_file
from surgkit.systems.gestures import synth as suturing

FAST = ["--epochs", "4", "--batch-size", "64", "--stride", "2", "--es-patience", "50"]


@pytest.fixture(scope="module")
def synth(suturing_h5):
    return suturing_h5


@pytest.fixture(scope="module")
def run(synth, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "r"
    code, o, err = run_cli("train", "gesture", "--data", synth, "--fold", "louo:1", "--out", out, "--seed", "0", *FAST)
    assert code == 0, err
    return out


def test_synth_has_grace_streams_labels_and_louo(synth):
    f = open_file(synth)
    eid = f.episode_ids()[0]
    names = set(f.stream_names(eid))
    for arm in ("psm1", "psm2"):
        for s in ("tip_m", "quat_xyzw", "linvel_mps", "angvel_radps", "jaw_rad", "jaw_vel_radps", "jaw_effort"):
            assert f"{arm}_{s}" in names
    assert "tool_distance_m" in names
    assert f.label_names(eid, "gesture_right") == ["NH", "NP", "TB"]
    assert f.label_names(eid, "gesture_left") == ["NH", "ST"]
    r = f.labels(eid, "gesture_right")
    assert set(np.unique(r)) == {0, 1, 2}
    assert f.split("louo:1/test") == ["user1_1"] and "user1_1" not in f.split("louo:1")
    # same seed, same file content
    again = suturing.episodes(users=3, trials=1, seed=1, stitches=3)[0]
    np.testing.assert_array_equal(again.streams["psm1_tip_m"], f.stream(eid, "psm1_tip_m"))


def test_train_writes_manifest_and_checkpoints(run):
    man = json.loads((run / "gesture_run.json").read_text())
    fold = man["folds"]["louo_1"]
    assert fold["user"] == "1" and fold["test"] == ["user1_1"]
    assert set(fold["models"]) == {"right", "left"}
    for key in ("right", "left"):
        assert (run / fold["models"][key]).exists()
        assert fold["summary"][key]["train_windows_per_s"] > 0
    assert (run / "louo_1" / "right" / "loss.png").exists()
    import torch

    p = torch.load(run / "louo_1" / "right" / "model.pt", weights_only=False)
    assert len(p["norm"]["mean"]) == 17 and p["extra"]["label_names"] == ["NH", "NP", "TB"]


def test_online_eval_json_and_beats_majority(run, synth, tmp_path):
    out = tmp_path / "ev.json"
    code, o, err = run_cli("eval", "--metric", "f1", "--checkpoint", run, "--data", synth, "--json-out", out)
    assert code == 0, err
    d = json.loads(out.read_text())
    for k in ("right", "left", "fused"):
        for m in ("macro_f1", "accuracy", "n", "edit", "f1@10", "f1@25", "f1@50", "confusion_normalised"):
            assert m in d[k]
    f = open_file(synth)
    n_test = f.n_frames("user1_1")
    assert d["n"] == d["fused"]["n"] == n_test  # only the held-out user is scored
    assert set(d["folds"]) == {"1"} and d["mean_std"]["left"]["macro_f1"]["n_folds"] == 1
    assert (tmp_path / "ev_confusion.png").exists()
    assert set(d["variants"]) >= {"max_conf+ema0s", "joint+ema0s"}
    # the left arm (NH vs ST) is easy on synthetic data: beat predicting the majority class
    y = f.labels("user1_1", "gesture_left")
    maj = max(np.mean(y == 0), np.mean(y == 1))
    assert d["left"]["accuracy"] > maj
    assert d["left"]["macro_f1"] > 0.5 * 1.0  # majority-class macro F1 is at most 0.5 for two classes


def test_eval_on_another_file_with_a_never_seen_user(run, tmp_path):
    other = tmp_path / "other.h5"
    suturing.write(other, users=1, trials=1, seed=99, stitches=1)
    # a LOUO run finds no held-out user 1... the fold's own user is "1" in this file too, so use the fold dir
    code, o, err = run_cli("eval", "--metric", "f1", "--checkpoint", run / "louo_1", "--data", other,
                           "--json-out", tmp_path / "o.json")
    assert code == 0, err
    d = json.loads((tmp_path / "o.json").read_text())
    assert d["n"] == open_file(other).n_frames("user1_1")
    assert {"right", "left", "fused"} <= set(d)


def test_resume_continues_exactly(synth, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    args = ["train", "gesture", "--data", synth, "--fold", "louo:2", "--arm", "left", "--seed", "3",
            "--batch-size", "256", "--es-patience", "50"]
    assert run_cli(*args, "--out", a, "--epochs", "3")[0] == 0
    assert run_cli(*args, "--out", b, "--epochs", "1")[0] == 0
    code, o, err = run_cli(*args, "--out", b, "--epochs", "3", "--resume")
    assert code == 0, err
    import torch

    sa = torch.load(a / "louo_2" / "left" / "model.pt", weights_only=False)["state_dict"]
    sb = torch.load(b / "louo_2" / "left" / "model.pt", weights_only=False)["state_dict"]
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k])


def test_user_errors_are_one_line_exit_2(synth, run, tmp_path):
    code, o, err = run_cli("train", "gesture", "--data", synth, "--fold", "louo:9", "--out", tmp_path / "x")
    assert code == 2 and "no LOUO fold" in err
    assert len(err.strip().splitlines()) == 1
    code, o, err = run_cli("train", "gesture", "--data", synth, "--fold", "louo:1", "--out", run)
    assert code == 2 and "--force" in err  # never overwrite a run silently
    bad = tmp_path / "bad" / "right"
    bad.mkdir(parents=True)
    (bad / "model.pt").write_bytes(b"not a checkpoint")
    code, o, err = run_cli("eval", "--metric", "f1", "--checkpoint", tmp_path / "bad", "--data", synth)
    assert code == 2 and "corrupt" in err and len(err.strip().splitlines()) == 1
    code, o, err = run_cli("train", "gesture", "--data", tmp_path / "missing.h5", "--out", tmp_path / "y")
    assert code == 2 and "missing.h5" in err


def test_joint_arm_on_per_arm_labels_is_a_one_line_error(tmp_path):
    """--arm joint needs one gesture stream for both arms; a GRACE-style file has one per arm."""
    from surgkit.systems.gestures.synth import write

    data = tmp_path / "s.h5"
    write(data, users=2, trials=1, seed=0)
    code, out, err = run_cli("train", "gesture", "--data", data, "--out", tmp_path / "run", "--arm", "joint",
                             "--epochs", "1")
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1 and "'gesture'" in err, err
    assert not (tmp_path / "run" / "gesture_run.json").exists()


def test_batched_windows_equal_the_live_recognizer_over_a_whole_trial(run, synth, monkeypatch):
    """eval scores windowed LSTMs from batched windows; those are the recognizer's tick outputs."""
    from surgkit.systems.gestures import eval as EV
    from surgkit.systems.gestures.online import GestureRecognizer, load_model

    f = open_file(synth)
    models = {k: load_model(run / "louo_1" / k / "model.pt", k) for k in ("right", "left")}
    rec = GestureRecognizer(models, fusion="joint", smooth_s=0.2)
    rate = models["right"].spec.rate_hz
    live = EV.run_online(rec, f, "user1_1")
    batch = EV.run_windows(rec, f, "user1_1", "joint", 0.2, rate, ticks=50)
    assert len(batch["step_s"]) == 50 and np.all(batch["step_s"] > 0)
    for k in models:
        np.testing.assert_allclose(batch["raw"][k], live["raw"][k], atol=1e-5)
    np.testing.assert_array_equal(batch["fused"], live["fused"])
    # batched outputs that are not the recognizer's are caught by the live ticks
    real = EV.window_probs
    monkeypatch.setattr(EV, "window_probs", lambda *a, **k: real(*a, **k)[::-1].copy())
    with pytest.raises(AssertionError, match="disagree"):
        EV.run_windows(rec, f, "user1_1", "joint", 0.2, rate, ticks=50)
