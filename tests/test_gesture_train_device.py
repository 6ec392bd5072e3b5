"""The gesture trainer on the shared engine: --device, per-epoch log lines, weights-only resume state."""
import pytest
import torch
from conftest import run_cli

from surgkit.core.errors import SurgkitError
from surgkit.systems.gestures import synth as suturing
from surgkit.systems.gestures.train import TrainConfig, train


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    p = tmp_path_factory.mktemp("dev") / "syn.h5"
    suturing.write(p, users=2, trials=1, seed=2, stitches=2)
    return p


def test_unknown_or_missing_device_is_one_line_exit_2(tiny, tmp_path):
    code, o, err = run_cli("train", "gesture", "--data", tiny, "--out", tmp_path / "r", "--device", "tpu")
    assert code == 2 and "device" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()  # refused before any training
    if not torch.cuda.is_available():
        code, o, err = run_cli("train", "gesture", "--data", tiny, "--out", tmp_path / "c", "--device", "cuda")
        assert code == 2 and "cuda" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="no CUDA GPU"))])
def test_trains_logs_each_epoch_and_saves_plain_state(tiny, tmp_path, device):
    lines = []
    tc = TrainConfig(epochs=2, batch_size=128, es_patience=50, device=device)
    man = train(tiny, tmp_path / "r", fold="louo:1", arm="left", tc=tc, log=lines.append)
    assert man["train_config"]["device"] == device
    assert [ln.split(":")[0] for ln in lines] == ["louo_1/left epoch 1/2", "louo_1/left epoch 2/2"]
    last = torch.load(tmp_path / "r" / "louo_1" / "left" / "last.pt", weights_only=True)["train_state"]
    assert last["epoch"] == 2 and len(last["history"]) == 2 and last["best_epoch"] in (1, 2)
    kept = torch.load(tmp_path / "r" / "louo_1" / "left" / "model.pt", weights_only=True)["state_dict"]
    for k, v in kept.items():  # model.pt holds the kept epoch's weights
        assert torch.equal(v, last["best_state"][k].cpu()), k


def test_bad_device_in_the_config_is_refused(tiny, tmp_path):
    with pytest.raises(SurgkitError, match="device"):
        train(tiny, tmp_path / "r", fold="louo:1", tc=TrainConfig(device="gpu"))
