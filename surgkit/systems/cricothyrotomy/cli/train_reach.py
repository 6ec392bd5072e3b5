"""surgkit train reach: DDPG + HER on the JACO reaching environment (seed 002 §2.2)."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer


def reach_cmd(
    ctx: typer.Context,
    config: Optional[Path] = typer.Option(None, "--config", help="TOML recipe with a train and an env table (e.g. configs/cricothyrotomy/reach.toml); options given here override it."),
    sets: Optional[List[str]] = typer.Option(None, "--set", metavar="KEY=VALUE", help="Override one recipe value (repeatable), e.g. --set steps=500 or --set env.epsilon_m=0.005."),
    out: Path = typer.Option(..., "--out", "-o", help="Run directory (model.pt, config.json, train.json)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the environment, the networks and the exploration noise."),
    steps: int = typer.Option(50_000, "--steps", help="Environment steps in all (the budget)."),
    threads: int = typer.Option(1, "--threads", help="torch CPU threads."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing run in --out."),
) -> None:
    """Train the seed-002 reaching policy (SB3 DDPG with HerReplayBuffer) through the JACO's joint servos."""
    import json

    from surgkit.core.config import from_cli
    from surgkit.core.progress import console
    from surgkit.systems.cricothyrotomy.reach_env import EnvConfig
    from surgkit.systems.cricothyrotomy.reach_train import TrainConfig, train

    rec = from_cli(ctx, {"train": TrainConfig, "env": EnvConfig}, config, sets)
    con = console()
    summary = train(out, cfg=TrainConfig(**rec["train"]), env_cfg=EnvConfig(**rec["env"]), seed=seed,
                    device=device, force=force, log=lambda m: con.print(m, highlight=False))
    typer.echo(json.dumps(summary, indent=2))
