"""Training the reaching policy: stable-baselines3 DDPG with its ``HerReplayBuffer`` (seed 002 §2.2.1).

DDPG [22] learns the deterministic actor and the critic; HER [21] relabels stored transitions with
goals achieved later in the same episode ("future"), which is what makes the sparse reward
-(||ag - g|| > epsilon) learnable. Both come from SB3 unchanged (``replay_buffer_class=
HerReplayBuffer``); this module only builds the environment and the recipe, runs a fixed number
of environment steps, and exports the actor's weights.

A run directory holds ``model.pt`` (a surgkit checkpoint of the actor, :mod:`reach_policy`,
loaded without unpickling), ``config.json`` (the environment and training recipe, the seed and
the step count) and ``train.json`` (the summary). SB3's own zip is not written: it unpickles.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Literal

import numpy as np

from surgkit.core.errors import SurgkitError


@dataclass
class TrainConfig:
    """DDPG + HER settings (SB3 names).

    :param steps: environment steps in all (the budget).
    :param layers: hidden layers of the actor and of the critic (Table 1: 2, 3 or 4; tied).
    :param units: units per hidden layer (Table 1: 128, 256 or 512; tied).
    :param learning_rate: Adam learning rate of actor and critic.
    :param batch_size: minibatch size.
    :param buffer_size: replay buffer capacity (transitions).
    :param learning_starts: steps of random actions before learning.
    :param gamma: discount.
    :param tau: Polyak factor of the target networks.
    :param noise_sigma: std of the Gaussian exploration noise on the action in [-1, 1].
    :param n_sampled_goal: HER relabelled goals per real one.
    :param goal_selection_strategy: HER strategy.
    :param train_every_episode: collect one whole episode, then do ``gradient_steps`` updates;
        false: one update after every step (SB3's default).
    :param gradient_steps: updates per collected episode when ``train_every_episode``.
    :param normalize: standardise the observations and goals with running statistics (SB3's
        ``VecNormalize``; the HER paper's normaliser), clipped to +-clip_obs.
    :param clip_obs: clip of the standardised inputs.
    :param threads: torch CPU threads.
    :param snapshot_every: also save the actor every this many steps to ``RUN/snapshots/<step>/``
        (0: only at the end).
    """

    steps: int = 50_000
    layers: int = 3
    units: int = 256
    learning_rate: float = 1e-3
    batch_size: int = 256
    buffer_size: int = 1_000_000
    learning_starts: int = 1000
    gamma: float = 0.95
    tau: float = 0.05
    noise_sigma: float = 0.2
    n_sampled_goal: int = 4
    goal_selection_strategy: Literal["future", "final", "episode"] = "future"
    train_every_episode: bool = True
    gradient_steps: int = 25
    normalize: bool = True
    clip_obs: float = 5.0
    threads: int = 1
    snapshot_every: int = 0


def _check(cfg: TrainConfig) -> None:
    for name in ("steps", "layers", "units", "batch_size", "buffer_size", "gradient_steps", "threads"):
        if getattr(cfg, name) < 1:
            raise SurgkitError(f"must be >= 1, got {getattr(cfg, name)}", field=f"train.{name}")
    if cfg.snapshot_every < 0:
        raise SurgkitError(f"must be >= 0, got {cfg.snapshot_every}", field="train.snapshot_every")
    if not 0 < cfg.gamma <= 1 or not 0 < cfg.tau <= 1:
        raise SurgkitError("gamma and tau must lie in (0, 1]", field="train.gamma")


def make_agent(env, cfg: TrainConfig, seed: int, device: str = "cpu"):
    """The SB3 DDPG agent with a HER buffer over ``env`` (a goal env), behind ``VecNormalize`` if asked."""
    from stable_baselines3 import DDPG, HerReplayBuffer
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    if cfg.normalize:  # the buffer keeps raw observations; HER's rewards are computed on them
        env = VecNormalize(DummyVecEnv([lambda: env]), norm_obs=True, norm_reward=False, clip_obs=cfg.clip_obs,
                           gamma=cfg.gamma)

    n = env.action_space.shape[0]
    freq = (1, "episode") if cfg.train_every_episode else (1, "step")
    grad = cfg.gradient_steps if cfg.train_every_episode else 1
    return DDPG(
        "MultiInputPolicy", env,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=cfg.n_sampled_goal, goal_selection_strategy=cfg.goal_selection_strategy),
        policy_kwargs=dict(net_arch=[cfg.units] * cfg.layers),  # seed 002 Table 1: actor and critic tied
        learning_rate=cfg.learning_rate, buffer_size=min(cfg.buffer_size, cfg.steps + 1),
        learning_starts=cfg.learning_starts, batch_size=cfg.batch_size, tau=cfg.tau, gamma=cfg.gamma,
        train_freq=freq, gradient_steps=grad,
        action_noise=NormalActionNoise(np.zeros(n), cfg.noise_sigma * np.ones(n)),
        seed=seed, device=device, verbose=0,
    )


def _save(agent, out: Path, env_cfg, cfg: TrainConfig, seed: int, steps: int, force: bool) -> None:
    """The actor as a surgkit checkpoint plus the recipe as JSON."""
    from surgkit.core.fileio import write_text_atomic
    from surgkit.models import checkpoint
    from surgkit.systems.cricothyrotomy import reach_policy

    mcfg, state = reach_policy.from_sb3(agent)
    extra = {"env": env_cfg.to_dict(), "train": asdict(cfg), "steps_done": steps}
    checkpoint.save(out / "model.pt", model_name=reach_policy.MODEL_NAME, config=mcfg, state_dict=state,
                    seed=seed, extra=extra, force=force)
    write_text_atomic(out / "config.json", json.dumps({**extra, "seed": seed}, indent=2) + "\n", force=True)


def _progress_callback(total: int, log: Callable[[str], None] | None, snapshot: Callable[[int], None] | None,
                       snapshot_every: int):
    from stable_baselines3.common.callbacks import BaseCallback

    from surgkit.core.progress import Bar

    class _Progress(BaseCallback):
        """Progress bar; the success rate and final distance of the last 100 episodes every 5 %."""

        def _on_training_start(self) -> None:
            self.bar = Bar(total, "train reach")
            self.success: list[float] = []
            self.final_m: list[float] = []
            self.curve: list[dict] = []
            self.next_log = max(total // 20, 1)

        def _on_step(self) -> bool:
            self.bar.update(1)
            for done, info in zip(self.locals["dones"], self.locals["infos"]):
                if done:
                    self.success.append(float(info.get("is_success", 0.0)))
                    self.final_m.append(float(info.get("distance_m", np.nan)))
            if snapshot is not None and snapshot_every and self.num_timesteps % snapshot_every == 0:
                snapshot(self.num_timesteps)
            if self.num_timesteps >= self.next_log:
                self.next_log += max(total // 20, 1)
                recent, dist = self.success[-100:], self.final_m[-100:]
                point = {"step": self.num_timesteps, "episodes": len(self.success),
                         "success_eps_last100": float(np.mean(recent)) if recent else None,
                         "median_final_mm_last100": float(1000 * np.median(dist)) if dist else None}
                self.curve.append(point)
                if log is not None:
                    log(f"step {point['step']}: over the last {len(recent)} noisy episodes, success(epsilon) "
                        f"{point['success_eps_last100'] or 0:.2f}, median final distance "
                        f"{point['median_final_mm_last100'] or float('nan'):.1f} mm")
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    return _Progress()


def train(out: str | Path, *, cfg: TrainConfig, env_cfg, seed: int = 0, device: str = "cpu", force: bool = False,
          log: Callable[[str], None] | None = None) -> dict:
    """Train for ``cfg.steps`` environment steps; write ``model.pt``, ``config.json`` and ``train.json``.

    :param out: run directory (refused if it holds a run, unless ``force``).
    :param env_cfg: :class:`reach_env.EnvConfig`.
    :returns: the summary written to ``train.json``.
    """
    import torch

    from surgkit.core.device import resolve_device
    from surgkit.core.fileio import check_output, write_text_atomic
    from surgkit.systems.cricothyrotomy.reach_env import JacoReachEnv

    _check(cfg)
    dev = resolve_device(device)
    out = Path(out)
    check_output(out / "model.pt", force)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(seed)
    env = JacoReachEnv(env_cfg)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    agent = make_agent(env, cfg, seed, device=str(dev))
    t0 = time.perf_counter()
    snap = lambda n: _save(agent, out / "snapshots" / f"{n:08d}", env_cfg, cfg, seed, n, force=True)  # noqa: E731
    cb = _progress_callback(cfg.steps, log, snap, cfg.snapshot_every)
    agent.learn(total_timesteps=cfg.steps, callback=cb)
    wall = time.perf_counter() - t0
    _save(agent, out, env_cfg, cfg, seed, cfg.steps, force=force)
    recent = cb.success[-100:]
    summary = {"out": str(out), "steps": cfg.steps, "episodes": len(cb.success),
               "train_success_last100": float(np.mean(recent)) if recent else None,
               "wall_s": round(wall, 1), "steps_per_s": round(cfg.steps / wall, 1), "seed": seed,
               "layers": cfg.layers, "units": cfg.units, "curve": cb.curve}
    write_text_atomic(out / "train.json", json.dumps(summary, indent=2) + "\n", force=True)
    return summary
