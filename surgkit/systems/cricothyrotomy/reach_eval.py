"""``surgkit eval --metric reach``: the reaching policy on goals it has never seen.

The environment is rebuilt from the checkpoint's own recipe and draws N goals (and as many start
gestures) from a stream derived from ``--seed`` and a fixed tag, so that ``--seed 0`` here never
replays the goals of a training run with ``--seed 0``. Each goal gets one episode with the
deterministic actor; the score is the distance between the gripper and the goal at the final step
(seed 002 §3.2 counts an episode a success when the final error is below the threshold; the
thresholds here are strict: d < 5 mm, d < 2 mm and FetchReach's d < 5 cm).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from surgkit.core.errors import SurgkitError

EVAL_TAG = 0x5EED_0002  # mixed with --seed: the evaluation goals are a stream of their own
THRESHOLDS_M = {"success_2mm": 0.002, "success_5mm": 0.005, "success_5cm": 0.05}


def reach_scores(final_dist_m: np.ndarray) -> dict[str, Any]:
    """The metric from final-step distances (m): success fractions (strictly below), median/max in mm."""
    from surgkit.metrics.euclid import distances_mm

    d = np.asarray(final_dist_m, dtype=float).reshape(-1)
    if d.size == 0:
        raise SurgkitError("no goals to score", field="--goals")
    mm = distances_mm(d[:, None], np.zeros((d.size, 1)))  # |d| in mm
    out: dict[str, Any] = {k: float(np.mean(d < t)) for k, t in THRESHOLDS_M.items()}
    out.update(median_mm=float(np.median(mm)), p95_mm=float(np.percentile(mm, 95)), max_mm=float(mm.max()),
               mean_mm=float(mm.mean()), n_goals=int(d.size), n=int(d.size))
    return out


def run_episodes(policy, env, n_goals: int, seed: int) -> np.ndarray:
    """Final-step distance (m) of ``n_goals`` episodes of ``policy`` (obs dict -> action)."""
    from surgkit.core.progress import track

    env_seed = int(np.random.SeedSequence([seed, EVAL_TAG]).generate_state(1)[0])
    out = np.empty(n_goals)
    obs, _ = env.reset(seed=env_seed)
    for i in track(range(n_goals), description="eval reach"):
        if i:
            obs, _ = env.reset()
        truncated = False
        while not truncated:
            obs, _, _, truncated, info = env.step(policy(obs))
        out[i] = info["distance_m"]
    return out


def evaluate(*, checkpoint: str | Path | None = None, goals: int | None = None, seed: int = 0,
             device: str = "cpu", data: Any = None, predictions: Any = None, **_: Any) -> dict[str, Any]:
    """Score a reach run on ``goals`` (default 1,000) unseen goals; JSON-able dict with ``n``."""
    import torch

    from surgkit.core.device import resolve_device
    from surgkit.systems.cricothyrotomy import reach_policy
    from surgkit.systems.cricothyrotomy.reach_env import EnvConfig, JacoReachEnv

    if data is not None:
        raise SurgkitError("--metric reach draws its goals from --seed; it takes no --data", field="--data")
    if checkpoint is None:
        raise SurgkitError("--metric reach needs --checkpoint (a train reach run)", field="--checkpoint")
    n_goals = 1000 if goals is None else int(goals)
    if n_goals < 1:
        raise SurgkitError(f"must be >= 1, got {n_goals}", field="--goals")
    model, extra = reach_policy.load(checkpoint)
    dev = resolve_device(device)
    model.to(dev)
    try:
        env_cfg = EnvConfig.from_dict(extra.get("env") or {})
    except TypeError as e:
        raise SurgkitError(f"the checkpoint's environment recipe does not fit ({e})", path=checkpoint,
                           field="extra.env") from None
    env = JacoReachEnv(env_cfg)

    @torch.no_grad()
    def policy(obs: dict) -> np.ndarray:
        return model(model.flat(obs).to(dev)).cpu().numpy()[0]

    torch.set_num_threads(1)
    dist = run_episodes(policy, env, n_goals, seed)
    out = reach_scores(dist)
    out.update(seed=seed, checkpoint=str(checkpoint), steps_trained=extra.get("steps_done"),
               epsilon_m=env_cfg.epsilon_m, episode_steps=env_cfg.episode_steps)
    return out


evaluate.needs_data = False  # type: ignore[attr-defined]  # the environment draws the goals
