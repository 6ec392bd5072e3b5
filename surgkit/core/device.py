"""The ``--device cpu|cuda`` option: one place that turns the name into a ``torch.device``.

torch is imported only when a device is resolved, so the commands that never touch a model
(data info, ingest, sim) stay fast to start.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from surgkit.core.errors import SurgkitError

if TYPE_CHECKING:  # pragma: no cover
    import torch

DEVICES = ("cpu", "cuda")


def resolve_device(name: str) -> "torch.device":
    """Validate a device name and return the matching ``torch.device``.

    :param name: ``"cpu"`` or ``"cuda"`` (case and surrounding spaces ignored).
    :returns: the torch device.
    :raises SurgkitError: for an unknown name, or ``cuda`` on a machine without a usable GPU.
    """
    key = str(name).strip().lower()
    if key not in DEVICES:
        raise SurgkitError(f"unknown device {name!r}, expected one of {', '.join(DEVICES)}", field="--device")
    import torch

    if key == "cuda" and not torch.cuda.is_available():
        raise SurgkitError("cuda was requested but no CUDA GPU is available here (use --device cpu)",
                           field="--device")
    return torch.device(key)
