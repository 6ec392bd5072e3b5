"""``make demo``'s seed-003 step: a few expert demonstrations, HECO trained briefly on them, the
jerk of the demonstrations, and the closed loop of the expert, CLC and that HECO on two test shells
(about two minutes).

HECO at a demo's budget (a few hundred steps on 8 demonstrations) is not expected to cut a window;
``make reproduce-drilling`` trains the full recipe (docs/DRILLING.md).
"""
from __future__ import annotations

from pathlib import Path

DEMO_DEMOS = 8
DEMO_SHELLS = 2
DEMO_SETS = ("steps=160", "freeze_encoder_at=101", "image_every=4", "log_every=40")


def demo_step(out: Path, ckpt: Path, seed: int) -> dict:
    """synth drilling (8 demonstrations) -> train heco (the recipe, 160 steps) -> eval jerk -> sim drilling."""
    from surgkit.core.config import recipe_path, resolve
    from surgkit.core.jsonio import write_json
    from surgkit.models import registry
    from surgkit.systems.drilling.closed_loop import simulate
    from surgkit.systems.drilling.evaluate import evaluate_jerk
    from surgkit.systems.drilling.synth import generate
    from surgkit.systems.drilling.train import TrainConfig, train

    out, ckpt = Path(out), Path(ckpt)
    data = out / "drilling_demo.h5"
    generate(data, DEMO_DEMOS, seed, force=True)
    run = ckpt / "heco"
    rec = resolve({"train": TrainConfig, "model": registry.get("heco").Config},
                  config=recipe_path("drilling/heco.toml"), sets=list(DEMO_SETS))
    tr = train("heco", data, run, cfg=TrainConfig(**rec["train"]), model_config=rec["model"], seed=seed, force=True)
    jerk = evaluate_jerk(data=data)
    loops = {}
    for name in ("expert", "clc", "heco"):
        r = simulate(name, DEMO_SHELLS, seed, checkpoint=run if name == "heco" else None, force=True,
                     still=out / f"drilling_{name}.png" if name == "heco" else None,
                     video=out / "drilling_heco.mp4" if name == "heco" else None)
        write_json(r, out / f"drilling_{name}.json", force=True)
        loops[name] = {"success": r["success"], "n": r["n"], "time_s": r["time_s"], "failures": r["failures"]}
    return {"data": str(data), "run": str(run), "steps": tr["steps"], "period_T": tr["period"],
            "final_loss": round(tr["final"]["loss"], 4), "demo_jerk_score": round(jerk["jerk_score"], 2),
            **{f"sim_{k}": v for k, v in loops.items()}}
