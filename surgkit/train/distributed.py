"""Data-parallel training on ``torch.distributed``, started by ``torchrun``.

``torchrun --nproc-per-node N -m surgkit train ...`` starts N copies of the same command with
``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK`` and a rendezvous address in their environment. Every
surgkit trainer calls :func:`init` and, from then on, runs the same program on every rank:

- the same seed, so the same initial weights (:func:`broadcast_weights` makes sure of it when a
  checkpoint or ``--init-from`` is read) and the same random stream: every rank draws the same
  *global* batch of windows from the same HDF5 file, then fits only its rows of it
  (:func:`shard`: rows ``rank, rank + N, ...``);
- :class:`GradientSync` all-reduces the gradients before every optimiser step, each rank's
  weighted by its row count, so the step is the one a single process takes on the global batch
  (up to the order of the float sums). It is the arithmetic of torch's
  ``DistributedDataParallel``, done as one flat all-reduce in an optimiser pre-step hook rather
  than by wrapping the module, because the GRU's truncated back-propagation and its closed-loop
  fits call the model through methods other than ``forward`` and step several times per batch;
- validation runs on every rank over the same data and weights, so every rank takes the same
  selection and early-stopping decisions without a message;
- rank 0 alone writes (and so alone takes the output lock of) checkpoints, curves and logs.

The checkpoint holds nothing per rank (the weights, optimiser and random state are the same on
every rank), so ``--resume`` works across a change of N. Backends: ``gloo`` on the CPU, ``nccl``
on CUDA (one GPU per rank, ``cuda:LOCAL_RANK``).

Without ``torchrun`` (``WORLD_SIZE`` unset or 1) every function here is a no-op.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from surgkit.core.errors import SurgkitError

if TYPE_CHECKING:  # pragma: no cover
    import torch


@dataclass(frozen=True)
class World:
    """This process's place: ``rank`` of ``size`` processes (``local_rank`` on this machine)."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0
    backend: str | None = None

    @property
    def main(self) -> bool:
        """The rank that writes outputs and logs."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.size > 1


_world = World()


def _env_int(name: str, default: int) -> int:
    v = os.environ.get(name)
    if v is None or v == "":
        return default
    try:
        return int(v)
    except ValueError:
        raise SurgkitError(f"must be an integer, got {v!r}", field=name) from None


def world() -> World:
    """The world :func:`init` set up (one process before it, or without ``torchrun``)."""
    return _world


def world_size() -> int:
    """The number of processes ``torchrun`` starts (from the environment, before :func:`init`)."""
    return max(1, _env_int("WORLD_SIZE", 1))


def init(device: "torch.device | str" = "cpu") -> World:
    """Join the process group ``torchrun`` describes in the environment (once per process).

    :param device: the device the trainer resolved; CUDA selects ``nccl`` and ``cuda:LOCAL_RANK``.
    :raises SurgkitError: for an inconsistent environment.
    """
    global _world
    import torch
    import torch.distributed as dist

    size = _env_int("WORLD_SIZE", 1)
    if size <= 1:
        return _world
    if dist.is_initialized():
        return _world
    rank, local = _env_int("RANK", 0), _env_int("LOCAL_RANK", 0)
    if not 0 <= rank < size:
        raise SurgkitError(f"RANK {rank} is outside WORLD_SIZE {size}", field="RANK")
    cuda = torch.device(device).type == "cuda"
    backend = "nccl" if cuda else "gloo"
    if cuda:
        torch.cuda.set_device(local)
    dist.init_process_group(backend=backend, init_method="env://")
    _world = World(rank=rank, size=size, local_rank=local, backend=backend)
    import atexit

    atexit.register(_shutdown)
    return _world


def _shutdown() -> None:
    import torch.distributed as dist

    if dist.is_initialized():
        dist.destroy_process_group()


def rank_device(device: "torch.device") -> "torch.device":
    """``cuda:LOCAL_RANK`` under ``torchrun`` on CUDA; ``device`` otherwise."""
    import torch

    if _world.active and device.type == "cuda":
        return torch.device("cuda", _world.local_rank)
    return device


def shard(n: int) -> np.ndarray:
    """This rank's rows of a global batch of ``n`` rows: ``rank, rank + size, ...``."""
    return np.arange(_world.rank, n, _world.size)


def broadcast_weights(model: "torch.nn.Module") -> None:
    """Copy rank 0's parameters and buffers to every rank."""
    if not _world.active:
        return
    import torch
    import torch.distributed as dist

    with torch.no_grad():
        for t in model.state_dict().values():
            dist.broadcast(t, src=0)


def all_sum(*values: float) -> tuple[float, ...]:
    """Each value summed over the ranks (a loss sum and its count, say)."""
    if not _world.active:
        return tuple(float(v) for v in values)
    import torch
    import torch.distributed as dist

    t = torch.tensor([float(v) for v in values], dtype=torch.float64)
    dist.all_reduce(t)
    return tuple(float(v) for v in t.tolist())


def all_sum_(t: "torch.Tensor") -> "torch.Tensor":
    """Sum a tensor over the ranks, in place (each rank filled its own rows, zeros elsewhere)."""
    if _world.active:
        import torch.distributed as dist

        dist.all_reduce(t)
    return t


def barrier() -> None:
    if _world.active:
        import torch.distributed as dist

        dist.barrier()


class GradientSync:
    """Before every step of ``optimizer``, replace each gradient by the weighted mean of the ranks'
    gradients: ``g = sum_r w_r g_r / sum_r w_r``, where ``w_r`` (:attr:`weight`) is the number of
    rows the rank fitted. A loss that is a mean over rows then steps exactly as the mean over
    the global batch. A parameter without a gradient on a rank counts as a zero gradient there
    and keeps ``None`` where it was ``None``.

    :param model: the module whose parameters ``optimizer`` steps.
    :param optimizer: the optimiser; the sync runs as its step pre-hook. Without a model and an
        optimiser (or in one process) the object only holds :attr:`weight`.
    """

    def __init__(self, model: "torch.nn.Module | None" = None, optimizer: "torch.optim.Optimizer | None" = None):
        self.weight = 1.0
        self.params = [] if model is None else [p for p in model.parameters() if p.requires_grad]
        self._active = bool(_world.active and self.params)
        hook = self._active and optimizer is not None
        self._handle = optimizer.register_step_pre_hook(self._sync) if hook else None
        self._reduced = False

    def reduce(self) -> None:
        """Average the gradients now (before clipping them, or inside an L-BFGS closure); the next
        step's hook then does not again."""
        if self._active:
            self._sync()
            self._reduced = self._handle is not None

    def _sync(self, *_: Any) -> None:
        import torch
        import torch.distributed as dist

        if self._reduced:
            self._reduced = False
            return
        with torch.no_grad():
            ref = self.params[0]
            parts = [(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in self.params]
            w = float(self.weight)
            has = torch.tensor([p.grad is not None for p in self.params], dtype=ref.dtype, device=ref.device)
            flat = torch.cat([torch.cat(parts) * w, has, torch.tensor([w], dtype=ref.dtype, device=ref.device)])
            dist.all_reduce(flat)
            k = len(self.params)
            total = float(flat[-1])
            if total <= 0:
                raise SurgkitError("no rank fitted any rows in this step", field="batch_size")
            grads, has = flat[:-1 - k] / total, flat[-1 - k:-1]
            i = 0
            for j, p in enumerate(self.params):
                n = p.numel()
                if has[j] > 0:  # some rank had a gradient: every rank steps this parameter
                    if p.grad is None:
                        p.grad = torch.zeros_like(p)
                    p.grad.copy_(grads[i:i + n].view_as(p))
                i += n

    def idle_step(self, optimizer: "torch.optim.Optimizer") -> None:
        """Take part in a step without rows of this rank's own (a global batch smaller than the
        world): contribute nothing, then step with the others' mean gradient."""
        optimizer.zero_grad(set_to_none=True)
        self.weight = 0.0
        optimizer.step()

    def remove(self) -> None:
        if self._handle is not None:
            self._handle.remove()
