"""Online (causal, frame-by-frame) gesture recognition as a :class:`surgkit.core.policy.Policy`.

:class:`GestureRecognizer` holds one trained gesture LSTM per arm (``right``,
``left``) or one joint model (``gesture``, JIGSAWS). Each ``step(obs)`` takes one
frame of streams at the data rate (30 Hz), appends it to each model's causal
window, runs the model, and returns per-model probabilities and labels plus the
fused GRACE gesture. Offline evaluation and the camera controller both drive it.

Fusion (seed 001 §II-A.2: "the gesture recognised with the highest confidence
score from the two models") maps the two per-arm outputs to one of
``FUSED_NAMES = [NH, NP, TB, ST]``:

* ``max_conf`` -- the paper's rule: take the arm whose top probability is larger and
  report that arm's label (left NH/ST, right NH/NP/TB).
* ``joint`` -- treat the arms as independent and score each fused gesture by the
  probability of the per-arm labels that the ground-truth rule maps to it:
  ``P(ST) = pL(ST)``, ``P(g) = pL(NH) pR(g)`` for g in NH, NP, TB; take the argmax.

The fused ground truth (:func:`fused_truth`) is: ST when the left arm is in ST,
otherwise the right arm's label (NH, NP or TB). Left ST wins the few hand-over
frames where both arms are active, because the camera must follow the thread
being pulled.

Optional smoothing (``smooth_s`` > 0) is a causal exponential moving average of
each model's probabilities with that time constant, applied before fusion.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.systems.gestures import features as G

FUSED_NAMES = ["NH", "NP", "TB", "ST"]
FUSIONS = ("max_conf", "joint")
LEFT_TO_FUSED = np.array([0, 3])  # NH, ST
RIGHT_TO_FUSED = np.array([0, 1, 2])  # NH, NP, TB


def fused_truth(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Fused 4-class ground truth from the two per-arm label arrays (-1 where undefined)."""
    left, right = np.asarray(left), np.asarray(right)
    out = np.full(left.shape, -1, dtype=np.int64)
    out[(left == 0) & (right >= 0)] = right[(left == 0) & (right >= 0)]
    out[left == 1] = 3
    return out


def fuse(p_left: np.ndarray, p_right: np.ndarray, rule: str) -> int:
    """Fused gesture code (index into FUSED_NAMES) from one frame's per-arm probabilities."""
    if rule == "max_conf":
        if float(np.max(p_left)) > float(np.max(p_right)):
            return int(LEFT_TO_FUSED[int(np.argmax(p_left))])
        return int(RIGHT_TO_FUSED[int(np.argmax(p_right))])
    if rule == "joint":
        s = np.array([p_left[0] * p_right[0], p_left[0] * p_right[1], p_left[0] * p_right[2], p_left[1]])
        return int(np.argmax(s))
    raise SurgkitError(f"unknown fusion {rule!r}; choose one of {', '.join(FUSIONS)}", field="fusion")


class PostProcessor:
    """Causal smoothing + fusion of per-model probabilities, one frame at a time."""

    def __init__(self, fusion: str = "max_conf", smooth_s: float = 0.0, rate_hz: float = 30.0):
        if fusion not in FUSIONS:
            raise SurgkitError(f"unknown fusion {fusion!r}; choose one of {', '.join(FUSIONS)}", field="fusion")
        self.fusion = fusion
        self.alpha = 1.0 - float(np.exp(-1.0 / (smooth_s * rate_hz))) if smooth_s > 0 else 1.0
        self.reset()

    def reset(self) -> None:
        self._ema: dict[str, np.ndarray] = {}

    def __call__(self, probs: Mapping[str, np.ndarray]) -> tuple[dict[str, np.ndarray], int | None]:
        sm = {}
        for k, p in probs.items():
            prev = self._ema.get(k)
            sm[k] = p if prev is None else self.alpha * p + (1 - self.alpha) * prev
            self._ema[k] = sm[k]
        fused = fuse(sm["left"], sm["right"], self.fusion) if {"left", "right"} <= set(sm) else None
        return sm, fused


@dataclass
class LoadedModel:
    key: str
    spec: G.FeatureSpec
    module: Any
    names: list[str]
    label: str
    path: str
    sequence: bool = False  # a whole-trial model (seqtrain), not a windowed LSTM
    causal: bool = True
    downsample: int = 1
    tip_origin: str = "none"
    trial_norm: str = "none"
    norm_prior: tuple | None = None  # (mean, std) arrays of the running normaliser's prior
    norm_prior_frames: float = 0.0
    columns: list[int] | None = None  # the feature columns a sequence model reads (None: all)


def load_model(path: str | Path, key: str | None = None, device: str = "cpu") -> LoadedModel:
    """One gesture LSTM checkpoint with its feature spec and label names.

    :param key: the model's name in a set (default its folder's name, e.g. ``right``).
    :param device: where the module runs (``cpu`` or ``cuda``).
    """
    from surgkit.core.device import resolve_device
    from surgkit.models import checkpoint as ckpt

    p = ckpt.load(path, expect_model=("gesture_lstm", "gesture_mstcn", "gesture_gru"))
    extra = p.get("extra") or {}
    if "feature_spec" not in extra or "label_names" not in extra:
        raise SurgkitError("gesture checkpoint lacks its feature spec or label names", path=p["path"], field="extra")
    _, module = ckpt.build_model(p)
    module.to(resolve_device(device))
    spec = G.FeatureSpec.from_dict(extra["feature_spec"])
    if key is None:
        key = Path(p["path"]).parent.name
    seq = p["model"] != "gesture_lstm"
    return LoadedModel(key=key, spec=spec, module=module, names=list(extra["label_names"]),
                       label=extra.get("label", ""), path=p["path"], sequence=seq,
                       causal=bool(getattr(module.cfg, "causal", True)),
                       downsample=int(extra.get("downsample", 1)) if seq else 1,
                       tip_origin=str(extra.get("tip_origin", "none")) if seq else "none",
                       trial_norm=_trial_norm(extra.get("trial_norm", "none"), p["path"]) if seq else "none",
                       norm_prior=((np.asarray(extra["norm_prior"]["mean"], float),
                                    np.asarray(extra["norm_prior"]["std"], float)) if seq and "norm_prior" in extra
                                   else None),
                       norm_prior_frames=float(extra["norm_prior"]["frames"]) if seq and "norm_prior" in extra
                       else 0.0,
                       columns=[int(i) for i in extra.get("columns", range(spec.n_features))] if seq else None)


def _trial_norm(value: Any, path: str) -> str:
    """A checkpoint's per-trial normalisation (a true/false flag meant ``trial``/``none``)."""
    from surgkit.systems.gestures.seqtrain import TRIAL_NORMS

    v = {True: "trial", False: "none"}.get(value, value) if isinstance(value, bool) else value
    if v not in TRIAL_NORMS:
        raise SurgkitError(f"unknown trial_norm {value!r}", path=path, field="extra.trial_norm")
    return v


def find_model_sets(path: str | Path) -> dict[str, dict[str, Any]]:
    """Fold name -> {"user": ..., "models": {key: model.pt path}} for a run dir, a fold dir or a model file.

    * a run directory with ``gesture_run.json``: its folds;
    * a directory holding ``right/``, ``left/`` or ``gesture/`` sub-directories with ``model.pt``: one set;
    * a single checkpoint (``model.pt`` or a directory with one): one set of one model.
    """
    from surgkit.systems.gestures.train import MANIFEST

    p = Path(path)
    if p.is_dir() and (p / MANIFEST).exists():
        try:
            man = json.loads((p / MANIFEST).read_text())
        except json.JSONDecodeError:
            raise SurgkitError("corrupt gesture run manifest", path=p / MANIFEST) from None
        return {name: {"user": e.get("user"), "models": {k: str(p / v) for k, v in e["models"].items()},
                       "fusion": man.get("fusion"), "smooth_s": man.get("smooth_s")}
                for name, e in man.get("folds", {}).items()}
    if p.is_dir():
        sub = {k: p / k / "model.pt" for k in ("right", "left", "gesture") if (p / k / "model.pt").exists()}
        if sub:
            return {"all": {"user": None, "models": {k: str(v) for k, v in sub.items()}}}
    from surgkit.models import checkpoint as ckpt

    f = ckpt.resolve(p)
    return {"all": {"user": None, "models": {f.parent.name: str(f)}}}


class GestureRecognizer:
    """Online gesture recognition policy over one or two gesture LSTMs.

    ``step(obs)`` expects one frame at the models' rate: a dict of stream name ->
    value (e.g. ``psm1_tip_m``, ``psm1_quat_xyzw``, ..., ``tool_distance_m``).
    It returns ``{"probs": {key: p}, "labels": {key: name}, "fused": name|None,
    "fused_code": int|None, "raw_probs": {key: p}}``.
    """

    name = "gesture"

    def __init__(self, models: Mapping[str, LoadedModel], fusion: str = "max_conf", smooth_s: float = 0.0):
        import torch

        self.torch = torch
        self.models = dict(models)
        if not self.models:
            raise SurgkitError("no gesture models to run", field="checkpoint")
        seq = [m for m in self.models.values() if m.sequence]
        if seq:
            raise SurgkitError("a whole-trial sequence model does not run in the windowed recognizer",
                               path=seq[0].path, field="model")
        rate = next(iter(self.models.values())).spec.rate_hz
        self.post = PostProcessor(fusion, smooth_s, rate)
        self.windows = {k: G.OnlineWindow(m.spec) for k, m in self.models.items()}
        self.devices = {k: next(m.module.parameters()).device for k, m in self.models.items()}
        self.last_step_s = 0.0

    @classmethod
    def from_paths(cls, paths: Mapping[str, str], **kw: Any) -> "GestureRecognizer":
        return cls({k: load_model(v, k) for k, v in paths.items()}, **kw)

    def reset(self) -> None:
        for w in self.windows.values():
            w.reset()
        self.post.reset()

    def step(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        t0 = time.perf_counter()
        raw = {}
        with self.torch.no_grad():
            for k, m in self.models.items():
                w = self.windows[k].push(obs)
                x = self.torch.from_numpy(w[None]).to(self.devices[k])
                raw[k] = self.torch.softmax(m.module(x), -1)[0].cpu().numpy().astype(np.float64)
        probs, fused = self.post(raw)
        out = {"raw_probs": raw, "probs": probs,
               "labels": {k: self.models[k].names[int(np.argmax(p))] for k, p in probs.items()},
               "fused_code": fused, "fused": FUSED_NAMES[fused] if fused is not None else None}
        self.last_step_s = time.perf_counter() - t0
        return out
