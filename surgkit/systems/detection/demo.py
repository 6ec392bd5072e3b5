"""``make demo``'s seed-004 step: a small conveyor set, a detector trained briefly, its mAP, and the
closed loop (sort) with that detector and with ground-truth boxes beside it (about two minutes).

A detector trained for a few dozen steps rarely scores the 0.9 the loop asks for, so the oracle
run shows what the loop does once the detector is good (docs/DETECTION.md has the full recipe).
"""
from __future__ import annotations

from pathlib import Path

DEMO_IMAGES = 96
DEMO_EPOCHS = 4
DEMO_OBJECTS = 4


def demo_step(out: Path, ckpt: Path, seed: int) -> dict:
    """synth conveyor (96 images) -> train detector (the recipe, 4 epochs) -> eval map -> sim conveyor sort."""
    from surgkit.core.config import recipe_path, resolve
    from surgkit.core.jsonio import write_json
    from surgkit.metrics.image_eval import evaluate_map
    from surgkit.systems.detection.closed_loop import simulate
    from surgkit.systems.detection.data import AugmentConfig
    from surgkit.systems.detection.synth import generate
    from surgkit.systems.detection.train import ModelRecipe, TrainConfig, train

    out, ckpt = Path(out), Path(ckpt)
    data = out / "conveyor_demo.h5"
    generate(data, n_images=DEMO_IMAGES, seed=seed, force=True)
    run = ckpt / "detector"
    # the recipe's model and augmentation, with a demo's budget
    rec = resolve({"train": TrainConfig, "augment": AugmentConfig, "model": ModelRecipe},
                  config=recipe_path("detection/detector.toml"),
                  sets=[f"epochs={DEMO_EPOCHS}", "valid_fraction=0", "warmup_steps=10"])
    tr = train(data, run, cfg=TrainConfig(**rec["train"]), augment=AugmentConfig(**rec["augment"]),
               model_config=ModelRecipe(**rec["model"]).to_config(), seed=seed, force=True)
    sc = evaluate_map(run, data, split="test", json_out=out / "conveyor_map.json", force=True)
    loops = {}
    for name, source in (("detector", run), ("oracle", "oracle")):
        r = simulate("sort", DEMO_OBJECTS, seed, source, still=out / f"conveyor_sort_{name}.png", force=True)
        write_json(r, out / f"conveyor_sort_{name}.json")
        loops[name] = {"pick_success": r["pick_success"], "sort_accuracy": r["sort_accuracy"], "n_objects": r["n_objects"]}
    return {"data": str(data), "run": str(run), "steps": tr["steps"], "map50_test": round(sc["map50"], 3),
            "map_test": round(sc["map"], 3), "accuracy_test": round(sc["accuracy"], 3), "n_images": sc["n_images"],
            "sort_with_detector": loops["detector"], "sort_with_oracle": loops["oracle"]}
