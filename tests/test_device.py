"""The --device option's resolver."""
from __future__ import annotations

import pytest
import torch

from surgkit.core.device import resolve_device
from surgkit.core.errors import SurgkitError


def test_cpu_resolves():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" CPU ") == torch.device("cpu")


def test_unknown_name_is_one_line():
    with pytest.raises(SurgkitError) as e:
        resolve_device("tpu")
    assert "\n" not in str(e.value) and "tpu" in str(e.value)


def test_cuda_without_gpu_is_one_line(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(SurgkitError) as e:
        resolve_device("cuda")
    assert "\n" not in str(e.value) and "cuda" in str(e.value)
