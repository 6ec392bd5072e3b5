# ENGINE READY
"""The pieces every surgkit trainer repeats; the training loop itself stays in the trainer.

A trainer reads top to bottom (CleanRL style): it builds its data, model and optimiser,
then runs ``for epoch ...`` with its own batches and losses. What is the same in every
system lives here, each piece small enough to read on its own:

- learning rate: :func:`geometric_lr` (a pure function of the epoch, so a resumed or
  shortened run sees the same rates) and :func:`set_lr`; a plateau schedule is torch's own
  ``ReduceLROnPlateau``, whose ``state_dict`` :func:`train_state` stores;
- :class:`EMA`: Polyak averaging of the weights through an optimiser post-step hook, and
  :meth:`EMA.averaged` to validate the average;
- :class:`Selector`: the kept epoch, chosen by a validation loss or any score (lower or
  higher is better), with patience and a deep-copied best state;
- :func:`train_state` / :func:`restore_train_state`: everything ``--resume`` needs, as plain
  dicts of tensors, lists, numbers and strings, so a checkpoint loads with
  ``torch.load(weights_only=True)`` (:func:`check_plain` proves it);
- :func:`write_csv` and :func:`plot_curves`: the per-epoch table and loss curves, both
  written atomically;
- :class:`EpochProgress` and :func:`format_epoch`: a progress bar on a terminal and one log
  line per epoch;
- :class:`TimeBudget`: a wall-clock safety net (the budget of a run is its epochs).
"""
from __future__ import annotations

import contextlib
import copy
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Mapping, Sequence

from surgkit.core.errors import SurgkitError
from surgkit.core.fileio import atomic_path, write_text_atomic

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np
    import torch


# --- learning rate --------------------------------------------------------------------------

def geometric_lr(epoch: int, *, lr: float, lr_final: float, epochs: int) -> float:
    """Learning rate of ``epoch`` (1-based): ``lr`` at the first epoch, falling geometrically to
    ``lr_final`` at the last one; constant ``lr`` when ``lr_final <= 0`` or there is one epoch.

    :param epoch: the epoch about to run, counted from 1.
    :param lr: first rate.
    :param lr_final: last rate (``<= 0``: no decay).
    :param epochs: planned epochs; later epochs stay at ``lr_final``.
    """
    if lr_final <= 0 or epochs <= 1:
        return lr
    f = min(1.0, (epoch - 1) / (epochs - 1))
    return float(lr * (lr_final / lr) ** f)


def set_lr(optimizer: "torch.optim.Optimizer", lr: float) -> None:
    """Set the rate of every parameter group of ``optimizer``."""
    for group in optimizer.param_groups:
        group["lr"] = lr


# --- weight averaging -----------------------------------------------------------------------

class EMA:
    """Exponential moving average of a model's weights, updated after every optimiser step.

    ``avg <- decay * avg + (1 - decay) * live`` for every floating-point entry of the state
    dict (batch-norm statistics included; integer counters keep their first value). The
    average starts as a copy of the weights at construction.

    :param model: the module being trained.
    :param optimizer: its optimiser; the update runs as its step post-hook.
    :param decay: weight of the old average, in ``[0, 1)``.
    """

    def __init__(self, model: "torch.nn.Module", optimizer: "torch.optim.Optimizer", decay: float):
        if not 0.0 <= decay < 1.0:
            raise SurgkitError(f"must be in [0, 1), got {decay!r}", field="--ema")
        self.model, self.decay = model, decay
        self.weights: dict[str, torch.Tensor] = {k: v.detach().clone() for k, v in model.state_dict().items()}
        self._live = dict(model.state_dict(keep_vars=True))
        self._handle = optimizer.register_step_post_hook(self._update)

    def _update(self, *_: Any) -> None:
        import torch

        with torch.no_grad():
            for k, v in self._live.items():
                if v.dtype.is_floating_point:
                    self.weights[k].mul_(self.decay).add_(v.detach(), alpha=1.0 - self.decay)

    @contextlib.contextmanager
    def averaged(self) -> Iterator["torch.nn.Module"]:
        """Swap the average into the model for the ``with`` block, then put the live weights back."""
        live = copy.deepcopy(self.model.state_dict())
        self.model.load_state_dict(self.weights)
        try:
            yield self.model
        finally:
            self.model.load_state_dict(live)

    def state_dict(self) -> dict[str, "torch.Tensor"]:
        """The average (the tensors themselves: save it before the next step)."""
        return self.weights

    def load_state_dict(self, weights: Mapping[str, "torch.Tensor"]) -> None:
        """Restore an average saved by :meth:`state_dict`."""
        for k, v in weights.items():
            self.weights[k].copy_(v)

    def remove(self) -> None:
        """Stop updating (detach the hook)."""
        self._handle.remove()


def averaged(ema: EMA | None) -> contextlib.AbstractContextManager:
    """``ema.averaged()``, or a no-op without averaging: ``with averaged(ema): score = validate()``."""
    return ema.averaged() if ema is not None else contextlib.nullcontext()


# --- selection and patience -----------------------------------------------------------------

class Selector:
    """Keeps the epoch with the best validation score and counts the epochs since.

    :param mode: ``"min"`` (a loss, a distance) or ``"max"`` (an F1, an accuracy).
    :param patience: epochs without improvement after which :attr:`stopped` is true.
    :param min_delta: an improvement must beat the best by more than this.
    :param initial_state: weights kept until the first improvement (default: none).
    """

    def __init__(self, mode: str = "min", patience: int | float = math.inf, min_delta: float = 0.0,
                 initial_state: Mapping[str, "torch.Tensor"] | None = None):
        if mode not in ("min", "max"):
            raise ValueError(f"mode must be 'min' or 'max', got {mode!r}")
        self.mode, self.patience, self.min_delta = mode, patience, min_delta
        self.best = math.inf if mode == "min" else -math.inf
        self.best_epoch = 0
        self.bad_epochs = 0
        self.best_state = None if initial_state is None else copy.deepcopy(initial_state)

    def improves(self, score: float) -> bool:
        """Whether ``score`` would replace the best one."""
        if self.mode == "min":
            return score < self.best - self.min_delta
        return score > self.best + self.min_delta

    def update(self, score: float, epoch: int, weights: Mapping[str, "torch.Tensor"]) -> bool:
        """Record one epoch's score; on an improvement keep a deep copy of ``weights``.

        :param score: the epoch's validation score.
        :param epoch: its number (1-based), stored as :attr:`best_epoch`.
        :param weights: the weights that were scored (the average under EMA).
        :returns: whether it improved.
        """
        if self.improves(score):
            self.best, self.best_epoch, self.bad_epochs = score, epoch, 0
            self.best_state = copy.deepcopy(weights)
            return True
        self.bad_epochs += 1
        return False

    @property
    def stopped(self) -> bool:
        """Patience is used up."""
        return self.bad_epochs >= self.patience

    def state_dict(self) -> dict[str, Any]:
        return {"best": self.best, "best_epoch": self.best_epoch, "bad_epochs": self.bad_epochs,
                "best_state": self.best_state}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.best, self.best_epoch = state["best"], state["best_epoch"]
        self.bad_epochs, self.best_state = state["bad_epochs"], state["best_state"]


# --- resume ---------------------------------------------------------------------------------

def rng_state(np_rng: "np.random.Generator | None" = None, device: "torch.device | str | None" = None
              ) -> dict[str, Any]:
    """The random states a resumed run needs: torch's CPU generator, CUDA's when training on
    it, and ``np_rng``'s ``bit_generator.state`` (a plain dict of ints and strings)."""
    import torch

    out: dict[str, Any] = {"torch_rng": torch.get_rng_state()}
    if device is not None and torch.device(device).type == "cuda":
        out["cuda_rng"] = torch.cuda.get_rng_state(torch.device(device))
    if np_rng is not None:
        out["np_rng"] = np_rng.bit_generator.state
    return out


def restore_rng(state: Mapping[str, Any], np_rng: "np.random.Generator | None" = None,
                device: "torch.device | str | None" = None) -> None:
    """Put back what :func:`rng_state` saved."""
    import torch

    torch.set_rng_state(state["torch_rng"])
    if state.get("cuda_rng") is not None and device is not None and torch.device(device).type == "cuda":
        torch.cuda.set_rng_state(state["cuda_rng"], torch.device(device))
    if np_rng is not None:
        np_rng.bit_generator.state = state["np_rng"]


def train_state(*, epoch: int, history: list[dict], optimizer: "torch.optim.Optimizer",
                model: "torch.nn.Module | None" = None, scheduler: Any = None, selector: Selector | None = None,
                ema: EMA | None = None, np_rng: "np.random.Generator | None" = None,
                device: "torch.device | str | None" = None, **extra: Any) -> dict[str, Any]:
    """Everything ``--resume`` needs after ``epoch`` finished epochs, as one plain dict.

    Keys: ``epoch``, ``history``, ``optimizer``, the random states (:func:`rng_state`), and
    when given ``model`` (live weights), ``scheduler``, ``ema``, the selector's ``best``,
    ``best_epoch``, ``bad_epochs`` and ``best_state``, plus ``extra`` as is. The tensors are
    the live ones, not copies: save the dict before the next step.
    """
    state: dict[str, Any] = {"epoch": epoch, "history": history, "optimizer": optimizer.state_dict(),
                             **rng_state(np_rng, device)}
    if model is not None:
        state["model"] = model.state_dict()
    if scheduler is not None:
        state["scheduler"] = scheduler.state_dict()
    if selector is not None:
        state.update(selector.state_dict())
    state["ema"] = None if ema is None else ema.state_dict()
    state.update(extra)
    return state


def restore_train_state(state: Mapping[str, Any], *, optimizer: "torch.optim.Optimizer",
                        model: "torch.nn.Module | None" = None, scheduler: Any = None,
                        selector: Selector | None = None, ema: EMA | None = None,
                        np_rng: "np.random.Generator | None" = None, device: "torch.device | str | None" = None,
                        path: str | Path | None = None) -> tuple[int, list[dict]]:
    """Load what :func:`train_state` saved into the given objects.

    :param path: the checkpoint, for the error message.
    :returns: ``(finished epochs, history)``.
    :raises SurgkitError: when a key the objects need is missing (a state from another trainer).
    """
    need = ["epoch", "history", "optimizer", "torch_rng"]
    need += (["model"] if model is not None else []) + (["scheduler"] if scheduler is not None else [])
    need += (["best", "best_epoch", "bad_epochs", "best_state"] if selector is not None else [])
    need += (["ema"] if ema is not None else []) + (["np_rng"] if np_rng is not None else [])
    missing = [k for k in need if k not in state or (k == "ema" and state[k] is None)]
    if missing:
        raise SurgkitError(f"training state lacks {', '.join(missing)}; retrain with --force", path=path,
                           field="train_state")
    if model is not None:
        model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    if scheduler is not None:
        scheduler.load_state_dict(state["scheduler"])
    if selector is not None:
        selector.load_state_dict(state)
    if ema is not None:
        ema.load_state_dict(state["ema"])
    restore_rng(state, np_rng, device)
    return int(state["epoch"]), list(state["history"])


_PLAIN = (str, int, float, bool, type(None))


def check_plain(obj: Any, where: str = "train_state") -> None:
    """Raise ``TypeError`` naming the first value ``torch.load(weights_only=True)`` would refuse
    (anything but dicts, lists, tuples, tensors, strings, numbers, booleans and None)."""
    import torch

    if isinstance(obj, _PLAIN) or isinstance(obj, (torch.Tensor, torch.Size)):
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, _PLAIN):
                raise TypeError(f"{where}: key {k!r} is a {type(k).__name__}")
            check_plain(v, f"{where}[{k!r}]")
        return
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            check_plain(v, f"{where}[{i}]")
        return
    raise TypeError(f"{where} is a {type(obj).__module__}.{type(obj).__name__}, not a plain value")


# --- curves ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Curve:
    """One line of :func:`plot_curves`: the history key it reads, its legend, its colour."""

    key: str
    label: str
    color: str | None = None


def write_csv(path: str | Path, rows: Sequence[Mapping[str, Any]], columns: Sequence[str],
              formats: Mapping[str, str] | None = None, default: str = ".6g") -> Path:
    """Write the per-epoch table atomically: floats with ``formats[column]`` (else ``default``),
    everything else with ``str``; a missing value is empty."""
    formats = formats or {}

    def cell(k: str, v: Any) -> str:
        return format(v, formats.get(k, default)) if isinstance(v, float) else str(v)

    lines = [",".join(columns)] + [",".join(cell(k, r.get(k, "")) for k in columns) for r in rows]
    return write_text_atomic(path, "\n".join(lines) + "\n")


def plot_curves(path: str | Path, rows: Sequence[Mapping[str, Any]], curves: Sequence[Curve], *, ylabel: str,
                title: str | None = None, logy: bool = False, figsize: tuple[float, float] = (5, 3)) -> Path:
    """Plot ``row[curve.key]`` against ``row["epoch"]`` for each curve; write a PNG atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=figsize)
    try:
        ep = [r["epoch"] for r in rows]
        for c in curves:
            ax.plot(ep, [r.get(c.key) for r in rows], label=c.label, **({"color": c.color} if c.color else {}))
        if logy:
            ax.set_yscale("log")
        ax.set_xlabel("epoch")
        ax.set_ylabel(ylabel)
        if title:
            ax.set_title(title)
        ax.legend()
        fig.tight_layout()
        with atomic_path(path, force=True) as tmp:
            fig.savefig(tmp, dpi=100, format="png")
    finally:
        plt.close(fig)
    return Path(path)


# --- progress -------------------------------------------------------------------------------

def format_epoch(epoch: int, epochs: int, values: Mapping[str, Any], improved: bool = False) -> str:
    """``"epoch 3/30: train_loss 0.512, val_loss 0.601  *"`` (``*``: a new best)."""
    parts = [f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in values.items()]
    return f"epoch {epoch}/{epochs}: " + ", ".join(parts) + ("  *" if improved else "")


class EpochProgress:
    """A progress bar over epochs (stderr, on a terminal only) plus an optional log line each.

    :param epochs: planned epochs.
    :param description: the bar's label (e.g. the run's fold and arm).
    :param done: epochs already finished (resume).
    :param log: called with each epoch's line (e.g. ``console().print``); ``None``: bar only.
    """

    def __init__(self, epochs: int, description: str = "training", done: int = 0,
                 log: Callable[[str], None] | None = None):
        from surgkit.core.progress import Bar

        self.log = log
        self._bar = Bar(epochs, description)
        if done:
            self._bar.update(done)

    def epoch(self, line: str) -> None:
        """One finished epoch: advance the bar, show ``line`` beside it and log it."""
        self._bar.update(1, info=line)
        if self.log is not None:
            self.log(line)

    def close(self) -> None:
        self._bar.close()

    def __enter__(self) -> "EpochProgress":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class TimeBudget:
    """A wall-clock safety net: would one more epoch, at the mean pace so far, pass the limit?

    :param max_minutes: the limit (``0`` or ``None``: none).
    """

    def __init__(self, max_minutes: float | None):
        self.max_minutes = max_minutes or 0.0
        self.t0 = time.perf_counter()

    def spent_s(self) -> float:
        return time.perf_counter() - self.t0

    def would_overrun(self, epochs_done: int) -> bool:
        """After ``epochs_done`` epochs in this process (none done: never)."""
        if not self.max_minutes or epochs_done < 1:
            return False
        spent = self.spent_s()
        return spent + spent / epochs_done > 60 * self.max_minutes
