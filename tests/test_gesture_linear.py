"""The linear gesture baseline end to end: synth suturing -> train gesture-linear (one LOUO fold) ->
eval --metric f1-linear on the held-out user, which must beat the majority class; errors exit 2."""
import json

import numpy as np
import pytest
from conftest import run_cli

from surgkit.data.format import open_file


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    p = tmp_path_factory.mktemp("syn") / "syn.h5"
    code, _, err = run_cli("synth", "suturing", "-o", p, "--users", "3", "--trials", "1", "--stitches", "4",
                           "--seed", "1")
    assert code == 0, err
    return p


@pytest.fixture(scope="module")
def run(synth, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "gl"
    code, _, err = run_cli("train", "gesture-linear", "--data", synth, "--split", "louo:1", "--out", out)
    assert code == 0, err
    return out


@pytest.fixture(scope="module")
def scores(synth, run, tmp_path_factory):
    js = tmp_path_factory.mktemp("eval") / "f1.json"
    code, _, err = run_cli("eval", "--metric", "f1-linear", "--checkpoint", run, "--data", synth,
                           "--split", "louo:1/test", "--json-out", js)
    assert code == 0, err
    return json.loads(js.read_text())


def test_run_folder_and_registry(run):
    from surgkit.models import checkpoint as ckpt
    from surgkit.models import registry

    man = json.loads((run / "gesture_linear_run.json").read_text())
    assert set(man["models"]) == {"right", "left"} and man["split"] == "louo:1"
    assert "surgkit.systems.gesture_linear" in registry.SYSTEMS
    assert "f1-linear" in registry.metrics()
    p = ckpt.load(run / "right", expect_model="gesture_linear")
    cfg, model = ckpt.build_model(p)
    assert (cfg.n_features, cfg.n_classes, cfg.window) == (17, 3, 1)
    assert sum(t.numel() for t in model.parameters()) == 17 * 3 + 3
    assert p["extra"]["label_names"] == ["NH", "NP", "TB"]
    assert "user1_1" not in p["extra"]["train_episodes"]


def test_macro_f1_beats_the_majority_class_on_the_held_out_user(synth, scores):
    from sklearn.metrics import f1_score

    f = open_file(synth)
    train_ids, test_ids = f.split("louo:1"), f.split("louo:1/test")
    for key, label in (("right", "gesture_right"), ("left", "gesture_left")):
        ytr = np.concatenate([f.labels(e, label) for e in train_ids]).astype(int)
        yte = np.concatenate([f.labels(e, label) for e in test_ids]).astype(int)
        yte = yte[yte >= 0]
        major = np.full(len(yte), np.bincount(ytr[ytr >= 0]).argmax())
        # the evaluator's baseline agrees with sklearn on the majority prediction
        want = f1_score(yte, major, average="macro", labels=np.unique(np.r_[yte, major]))
        assert scores["baselines"]["majority"][key]["macro_f1"] == pytest.approx(want, abs=1e-9)
        assert scores[key]["n"] == len(yte)
        assert scores[key]["macro_f1"] > want + 0.2, (key, scores[key]["macro_f1"], want)
    assert scores["fused"]["macro_f1"] > scores["baselines"]["majority"]["fused"]["macro_f1"] + 0.2
    for key in ("right", "left", "fused"):
        for m in ("macro_f1", "accuracy", "edit", "f1@10", "f1@25", "f1@50"):
            assert 0.0 <= scores[key][m] <= 1.0
    assert scores["macro_f1"] == scores["fused"]["macro_f1"]


def test_user_errors_exit_2_with_one_line(synth, run, tmp_path):
    code, _, err = run_cli("train", "gesture-linear", "--data", synth, "--out", run)  # existing run, no --force
    assert code == 2 and err.count("\n") == 1 and "--force" in err
    code, _, err = run_cli("train", "gesture-linear", "--data", synth, "--out", tmp_path / "x", "--arm", "middle")
    assert code == 2 and "--arm" in err and not (tmp_path / "x").exists()
    bad = tmp_path / "bad" / "model.pt"
    bad.parent.mkdir()
    bad.write_bytes(b"not a checkpoint")
    code, _, err = run_cli("eval", "--metric", "f1-linear", "--checkpoint", bad.parent, "--data", synth)
    assert code == 2 and err.count("\n") == 1


def test_recipe_file_and_set_override(synth, tmp_path):
    import torch

    from surgkit.core.config import recipe_path

    out = tmp_path / "rec"
    code, _, err = run_cli("train", "gesture-linear", "--data", synth, "--split", "louo:1", "--out", out,
                           "--config", recipe_path("gesture_linear/grace.toml"), "--set", "max_iter=5")
    assert code == 0, err
    tc = torch.load(out / "right" / "model.pt", weights_only=True)["extra"]["train_config"]
    assert tc["relative"] is False and tc["max_iter"] == 5  # from the file, then --set
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nno_such_key = 1\n")
    code, _, err = run_cli("train", "gesture-linear", "--data", synth, "--out", tmp_path / "x", "--config", bad)
    assert code == 2 and err.count("\n") == 1 and "no_such_key" in err and not (tmp_path / "x").exists()
