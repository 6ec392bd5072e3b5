"""make reproduce-camera-closed-loop's two steps: the base it fine-tunes from, and its offline bars."""
import json
import shutil

import pytest

from surgkit.core.errors import SurgkitError
from surgkit.systems.camera import reproduce_camera_closed_loop as R
from surgkit.systems.camera.train import TrainConfig, train

SMALL = dict(lr=1e-3, batch_size=4, windows_per_epoch=200, valid_windows=200, segment_len=200, normalize=True)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A runs folder as make reproduce-camera leaves it before gru_pick existed: one kept ``gru``."""
    from surgkit.systems.camera.synth import generate

    root = tmp_path_factory.mktemp("cl")
    data = root / "cam.h5"
    generate(data, minutes=0.5, seed=5, episode_seconds=10.0)
    d = root / "runs"
    train("gru", data, d / "gru", seed=0, cfg=TrainConfig(epochs=1, rollout_p=0.0, **SMALL),
          model_config={"input_frame": "camera_zone"})
    return d, data


def _report(within, persistence, rollout, n=1000):
    return {"n": n, "within_1mm": within, "active": {"persistence_ratio": persistence},
            "rollout": {"mean_mm": rollout}}


def test_base_copies_a_legacy_gru_once_and_refuses_a_fine_tune_without_its_base(runs, tmp_path):
    d, data = runs
    work = tmp_path / "runs"
    shutil.copytree(d, work)
    assert "copied" in R.ensure_base(work) and (work / R.BASE / "model.pt").exists()
    assert "picked" in R.ensure_base(work)  # a second call leaves it alone
    # the fine-tune itself, trained from gru_pick, must not become its own base
    train("gru", data, work / R.FINETUNE, seed=0, cfg=TrainConfig(epochs=1, rollout_p=0.0, **SMALL),
          init_from=work / R.BASE)
    shutil.rmtree(work / "gru")
    shutil.copytree(work / R.FINETUNE, work / "gru")
    shutil.rmtree(work / R.BASE)
    with pytest.raises(SurgkitError, match="already a closed-loop fine-tune"):
        R.ensure_base(work)
    assert not (work / R.BASE).exists()
    with pytest.raises(SurgkitError, match="make reproduce-camera"):
        R.ensure_base(tmp_path / "empty")


def test_summary_checks_the_gru_bars_on_the_fine_tune_and_exits_1_on_a_miss(runs, tmp_path, capsys):
    d, data = runs
    work = tmp_path / "runs"
    shutil.copytree(d, work)
    R.ensure_base(work)
    train("gru", data, work / R.FINETUNE, seed=0, cfg=TrainConfig(epochs=1, rollout_p=0.0, **SMALL),
          init_from=work / R.BASE)
    dd = tmp_path / "data"
    dd.mkdir()
    base = _report(1.0, 4.9, 3.9)
    for split in ("test", "seed1"):
        (dd / f"reproduce_camera_gru_{split}.json").write_text(json.dumps(base))
    (dd / "reproduce_camera_closed_loop_test.json").write_text(json.dumps(_report(1.0, 4.8, 3.4)))
    (dd / "reproduce_camera_closed_loop_seed1.json").write_text(json.dumps(_report(1.0, 4.7, 5.2)))  # > 5 mm
    out = tmp_path / "rep.json"
    code = R.main(["summary", str(work), str(dd), str(out)])
    rep = json.loads(out.read_text())
    assert code == 1 and not rep["all_bars_met"]
    assert rep["bars_met"] == {"gru_within_1mm_test>=0.99": True, "gru_within_1mm_seed1>=0.99": True,
                               "gru_active_persistence_ratio_test>=3": True,
                               "gru_active_persistence_ratio_seed1>=3": True,
                               "gru_rollout_mean_mm_test<=5": True, "gru_rollout_mean_mm_seed1<=5": False}
    assert rep["scores"]["gru_seed1"]["rollout.mean_mm"] == {"picked": 3.9, "closed_loop": 5.2}
    assert rep["n"] == {"gru_test": 1000, "gru_seed1": 1000}
    assert rep["training"]["init_from"].endswith(f"{R.BASE}/model.pt")
    printed = capsys.readouterr().out
    assert "FAIL gru_rollout_mean_mm_seed1<=5" in printed and "5.20 mm" in printed
    (dd / "reproduce_camera_closed_loop_seed1.json").write_text(json.dumps(_report(1.0, 4.7, 4.1)))
    assert R.main(["summary", str(work), str(dd), str(out)]) == 0
    (dd / "reproduce_camera_closed_loop_test.json").unlink()
    assert R.main(["summary", str(work), str(dd), str(out)]) == 2
    assert "reproduce_camera_closed_loop_test.json" in capsys.readouterr().err


def test_operator_splits_keep_only_the_autocamera_episodes_of_each_gru_split(tmp_path):
    from surgkit.data.format import SurgFile
    from surgkit.systems.camera.synth import generate

    p = tmp_path / "cam.h5"
    generate(p, minutes=3.0, seed=4, episode_seconds=10.0)
    counts = R.operator_splits(p)
    with SurgFile(p) as f:
        for part in ("train", "valid", "test"):
            ids, base = f.split(f"autocamera/gru/{part}"), f.split(f"gru/{part}")
            assert counts[f"autocamera/gru/{part}"] == len(ids) > 0
            assert set(ids) <= set(base)
            assert all(f.episode_attrs(e)["operator"] == "autocamera" for e in ids)
            assert {e for e in base if f.episode_attrs(e)["operator"] == "autocamera"} == set(ids)
        assert any(f.episode_attrs(e)["operator"] == "joystick" for e in f.split("gru/train"))
    assert R.operator_splits(p) == counts  # a second call replaces them
    with pytest.raises(SurgkitError, match="no joystick2 episode"):
        R.operator_splits(p, operator="joystick2")
