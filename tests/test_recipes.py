"""The recipe files under configs/ and the training commands' --config / --set."""
from __future__ import annotations

import inspect
from dataclasses import asdict, fields

import pytest

from conftest import REPO, run_cli

from surgkit.core.config import resolve
from surgkit.models import registry

CAMERA = REPO / "configs" / "camera"

# `make reproduce-camera`'s flags before its recipes became files (the max_minutes caps aside)
OLD_DENSE = dict(lr=1e-3, batch_size=256, normalize=True, epochs=4, windows_per_epoch=250_000, valid_windows=50_000)
OLD_STAGE1 = dict(lr=1e-3, lr_final=5e-5, batch_size=16, normalize=True, loss="euclid", ema=0.999,
                  rollout_label="expert", rollout_p=0.5, rollout_leash_mm=30.0, active_weight=20.0, start_p=0.1,
                  epochs=24, windows_per_epoch=250_000, valid_windows=30_000, select="rollout", patience=30)
OLD_STAGE1_MODEL = {"input_frame": "camera_zone", "out_axes": "camera"}
OLD_STAGE2 = dict(lr=1e-4, lr_final=1e-5, batch_size=16, normalize=True, rollout_label="expert-run", rollout_p=0.5,
                  rollout_weight=0.02, rollout_noise_mm=0.02, tbptt=100, rollout_leash_mm=30.0, active_weight=20.0,
                  start_p=0.1, ema=0.999, epochs=36, windows_per_epoch=250_000, valid_windows=30_000,
                  select="rollout", patience=30)


def camera_tables(model: str):
    from surgkit.systems.camera.train import TrainConfig

    return {"train": TrainConfig, "model": registry.get(model).Config}


@pytest.mark.parametrize("model,name,old,old_model,cap,select_from", [
    ("dense", "dense", OLD_DENSE, {}, 10.0, 1),
    ("gru", "gru_stage1", OLD_STAGE1, OLD_STAGE1_MODEL, 30.0, 17),
    ("gru", "gru_stage2", OLD_STAGE2, {}, 80.0, 25),
])
def test_camera_recipes_hold_the_reproduction_flags(model, name, old, old_model, cap, select_from):
    from surgkit.systems.camera.train import TrainConfig

    rec = resolve(camera_tables(model), config=CAMERA / f"{name}.toml")
    got = asdict(TrainConfig(**rec["train"]))
    want = asdict(TrainConfig(**old))
    assert got.pop("max_minutes") == cap  # a safety net for a machine 1.5x slower, not a budget
    want.pop("max_minutes")
    # the one new key: only the last third of a stage can be kept, so only it is run free (training unchanged)
    assert got.pop("select_from") == select_from
    want.pop("select_from")
    assert got == want
    assert rec["model"] == old_model  # stage 2 takes its model options from --init-from


def test_gesture_recipes_hold_the_reproduction_settings():
    from surgkit.systems.gestures.reproduce import recipe

    for name, stride, arm, rel in (("grace", 2, "both", True), ("grace_absolute", 2, "both", False),
                                   ("jigsaws_suturing", 4, "joint", False), ("synth_suturing", 3, "both", True)):
        tc, m = recipe(name)
        assert (tc.epochs, tc.stride, tc.batch_size) == (20, stride, 512), name
        assert (m.arm, m.window, m.standardise, m.relative, m.fusion, m.smooth_s) == (arm, 5, True, rel, "joint", 0.0)
    tc, m = recipe("grace", ["window=10", "stride=4", "epochs=3"])
    assert (tc.epochs, tc.stride, m.window, m.relative) == (3, 4, 10, True)


def _option_defaults(fn) -> dict:
    return {n: p.default.default for n, p in inspect.signature(fn).parameters.items()
            if hasattr(p.default, "default")}


def test_command_defaults_are_the_dataclass_defaults():
    # a value neither the file nor the command line gives comes from the dataclass, so the
    # options' shown defaults must be the dataclasses'
    from surgkit.systems.camera.cli import train as camera_cli
    from surgkit.systems.camera.train import TrainConfig
    from surgkit.systems.gestures.cli.train import train_gesture
    from surgkit.systems.gestures.recipe import ModelRecipe
    from surgkit.systems.gestures.train import TrainConfig as GestureTrainConfig
    from surgkit.systems.gestures.train import train as gesture_train

    for cmd in (camera_cli.dense_cmd, camera_cli.gru_cmd):
        opts = _option_defaults(cmd)
        for f in fields(TrainConfig):
            if f.name in opts:
                assert opts[f.name] == f.default, f.name
    opts = _option_defaults(train_gesture)
    for cls in (GestureTrainConfig, ModelRecipe):
        for f in fields(cls):
            if f.name in opts:
                assert opts[f.name] == f.default, f.name
    kw = inspect.signature(gesture_train).parameters
    for f in fields(ModelRecipe):  # the [model] table is train()'s keywords
        assert kw[f.name].default == f.default, f.name


@pytest.fixture
def captured(monkeypatch):
    """Replace the camera trainer by a stub that records what the command built."""
    import surgkit.systems.camera.train as T

    seen: dict = {}

    def fake_train(model_name, data, out, **kw):
        seen.update(kw, model=model_name, data=data, out=out)
        return {"ok": True}

    monkeypatch.setattr(T, "train", fake_train)
    return seen


def test_train_gru_precedence_file_flags_set(tmp_path, captured):
    base = ["train", "gru", "--config", CAMERA / "gru_stage1.toml", "--data", tmp_path / "d.h5",
            "--out", tmp_path / "run", "--seed", "3"]
    code, _, err = run_cli(*base)
    assert code == 0, err
    cfg = captured["cfg"]
    assert (cfg.lr, cfg.epochs, cfg.loss, cfg.select, cfg.max_minutes) == (1e-3, 24, "euclid", "rollout", 30.0)
    assert cfg.segment_len == 600  # not in the file: the dataclass default
    assert captured["model_config"] == OLD_STAGE1_MODEL and captured["seed"] == 3
    # an option given on the command line beats the file, even at its default value (--lr's is 1e-5)
    code, _, err = run_cli(*base, "--lr", "1e-5", "--epochs", "2", "--input-frame", "absolute")
    assert code == 0, err
    assert (captured["cfg"].lr, captured["cfg"].epochs) == (1e-5, 2)
    assert captured["model_config"] == {"input_frame": "absolute", "out_axes": "camera"}
    # --set beats both
    code, _, err = run_cli(*base, "--epochs", "2", "--set", "epochs=1", "--set", "windows_per_epoch=2000",
                           "--set", "model.out_axes=world")
    assert code == 0, err
    assert (captured["cfg"].epochs, captured["cfg"].windows_per_epoch) == (1, 2000)
    assert captured["model_config"]["out_axes"] == "world"


def test_train_without_config_is_unchanged(tmp_path, captured):
    from surgkit.systems.camera.train import TrainConfig

    code, _, err = run_cli("train", "dense", "--data", tmp_path / "d.h5", "--out", tmp_path / "run")
    assert code == 0, err
    assert captured["cfg"] == TrainConfig() and captured["model_config"] == {}


@pytest.mark.parametrize("text,field", [
    ("[train]\nepochs = 2\nlearning_rate = 1e-3\n", "train.learning_rate"),
    ("[train]\nepochs = \"two\"\n", "train.epochs"),
    ("[model]\ninput_frame = 3\n", "model.input_frame"),
    ("[optimizer]\nlr = 1\n", "[optimizer]"),
])
def test_a_bad_recipe_exits_2_with_one_line_naming_file_and_key(tmp_path, captured, text, field):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    code, out, err = run_cli("train", "gru", "--config", p, "--data", tmp_path / "d.h5", "--out", tmp_path / "run")
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {p}: {field}: "), err
    assert "model" not in captured  # nothing trained


def test_a_bad_set_exits_2_with_one_line(tmp_path, captured):
    code, _, err = run_cli("train", "dense", "--data", tmp_path / "d.h5", "--out", tmp_path / "run",
                           "--set", "epoch=3")
    assert code == 2 and err.count("\n") == 1 and "--set epoch: unknown key" in err and "'epochs'" in err, err


def test_train_gesture_reads_a_recipe(tmp_path, monkeypatch):
    import surgkit.systems.gestures.train as G

    seen: dict = {}

    def fake_train(data, out, **kw):
        seen.update(kw)
        return {"folds": {}}

    monkeypatch.setattr(G, "train", fake_train)
    code, _, err = run_cli("train", "gesture", "--config", REPO / "configs" / "gestures" / "grace.toml",
                           "--data", tmp_path / "g.h5", "--out", tmp_path / "run", "--window", "10",
                           "--set", "stride=3")
    assert code == 0, err
    assert (seen["tc"].epochs, seen["tc"].stride, seen["window"], seen["arm"], seen["relative"]) == (20, 3, 10, "both", True)
    code, _, err = run_cli("train", "gesture", "--data", tmp_path / "g.h5", "--out", tmp_path / "run",
                           "--set", "model.arm=three")
    assert code == 2 and err.count("\n") == 1 and "--set model.arm: must be one of" in err, err


@pytest.mark.parametrize("cmd", [["train", "gru"], ["train", "dense"], ["train", "gesture"]])
def test_help_offers_config_and_set(cmd):
    code, out, _ = run_cli(*cmd, "--help")
    assert code == 0 and "--config" in out and "--set" in out
