"""The report of ``make reproduce-detection``: seed 004's figures next to the paper's, with their bars.

The target writes one JSON per step under ``data/`` (``reproduce_detection_<step>.json``); this
module reads them, checks the bars of ``configs/detection/bars.toml`` (:mod:`surgkit.core.bars`),
prints the table of the issue (figure, paper, bar, goal, measured) and writes
``data/reproduce_detection.json`` with the provenance: the commit, every seed the target used and a
sha256 of the data. A synthetic HDF5 file stores its creation time, so its content is digested
instead (the encoded images, the depth maps and the boxes, which the seed fixes); the raccoon
photographs are digested as the source files the target ingested.

``python -m surgkit.systems.detection.reproduce DATA_DIR T0_FILE OUT [RACCOON_DIR]``
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from surgkit.core.errors import SurgkitError

TASKS = ("sort", "stack", "pack")
DIGESTED = ("encoded", "depth", "boxes_xyxy_px", "boxes_frame", "boxes_class")  # what the seed fixes
SEEDS = {"synth_train_set": 0, "synth_other_set": 1, "train": 0, "raccoon_split": 1, "raccoon_train": 0, "sim": 0}

# figure, paper, bar, goal, how the measured value is printed
ROWS = [
    ("mAP@0.5, other seed", "map_seed1.map50", "0.93 (IoU not stated)", ">= 0.97", ">= 0.99", "{:.3f}"),
    ("COCO mAP@[.5:.95], other seed", "map_seed1.map", "-", ">= 0.75", ">= 0.85", "{:.3f}"),
    ("accuracy, Fig. 4b rule, other seed", "map_seed1.accuracy", "97.4 %", ">= 98 %", ">= 99.5 %", "{:.1%}"),
    ("ms per image, 1 CPU thread (CPU time)", "map_seed1.latency_ms.total_cpu_ms", "68 (GPU)", "<= 40", "<= 15",
     "{:.1f}"),
    ("median 3D localisation, worst task (mm)", "closed_loop.localisation_median_mm", "-", "<= 3", "<= 1", "{:.2f}"),
    ("pick success, all tasks", "closed_loop.pick_success", '"no errors"', ">= 97 %", "100 %", "{:.1%}"),
    ("sort accuracy, all tasks", "closed_loop.sort_accuracy", '"no errors"', ">= 99 %", "100 %", "{:.1%}"),
    ("calibrated K vs true K (px)", "calibrate.max_abs_error_px", "-", "<= 1", "<= 0.2", "{:.2f}"),
    ("raccoon mAP@0.5 (mean box: see baseline)", "raccoon.map50", "-", "> mean box", "-", "{:.3f}"),
]


def h5_content_digest(path: str | Path) -> str:
    """sha256 of a conveyor file's images, depth maps and boxes (not of its creation time)."""
    from surgkit.models.checkpoint import content_digest

    return content_digest(path, DIGESTED)


def closed_loop(sims: dict[str, dict]) -> dict:
    """The three tasks pooled: pick success and sort accuracy over every object, the worst task's median
    localisation and placement errors."""
    n = sum(s["n_objects"] for s in sims.values())
    picked = sum(round(s["pick_success"] * s["n_objects"]) for s in sims.values())
    n_placed = sum(s["n_placed"] for s in sims.values())
    sorted_ok = sum(round((s["sort_accuracy"] or 0.0) * s["n_placed"]) for s in sims.values())
    return {
        "n_objects": n, "picked": picked, "pick_success": picked / n if n else None,
        "n_placed": n_placed, "sorted_right": sorted_ok, "sort_accuracy": sorted_ok / n_placed if n_placed else None,
        "localisation_median_mm": max(s["localisation_error_mm"]["median"] for s in sims.values()),
        "placement_median_mm": max(s["placement_error_mm"]["median"] for s in sims.values()),
        "per_task": {t: {k: s.get(k) for k in ("n_objects", "n_placed", "pick_success", "sort_accuracy",
                                                "localisation_error_mm", "placement_error_mm", "sim_s_per_pick",
                                                "wall_s_per_pick")} for t, s in sims.items()},
    }


def summary(data_dir: str | Path = "data", t0_file: str | Path | None = None,
            out: str | Path = "data/reproduce_detection.json", raccoon_dir: str | Path | None = None,
            bars: str | Path | None = None) -> dict:
    """Collect the target's JSONs into one report, check its bars and print the table."""
    from surgkit.core.bars import check_bars, load_bars, lookup
    from surgkit.core.config import recipe_path
    from surgkit.core.fileio import write_text_atomic
    from surgkit.models.checkpoint import git_commit, source_digest

    bars_path = Path(bars) if bars is not None else recipe_path("detection/bars.toml")
    bar_list = load_bars(bars_path)
    d = Path(data_dir)

    def load(name: str) -> dict:
        p = d / f"reproduce_detection_{name}.json"
        try:
            return json.loads(p.read_text())
        except (OSError, ValueError) as e:
            raise SurgkitError(f"cannot read the step's report ({e})", path=p) from None

    reports = {k: load(k) for k in ("map_seed1", "map_test", "calibrate", "raccoon", "raccoon_meanbox")}
    reports["closed_loop"] = closed_loop({t: load(f"sim_{t}") for t in TASKS})
    reports["raccoon"]["baseline_map50"] = reports["raccoon_meanbox"]["map50"]
    reports["raccoon"]["over_baseline_map50"] = reports["raccoon"]["map50"] - reports["raccoon_meanbox"]["map50"]
    met = check_bars(bar_list, reports, manifest=bars_path)
    digests = {name: h5_content_digest(d / f"{name}.h5") for name in ("conveyor", "conveyor_seed1")}
    if raccoon_dir is not None:
        root = Path(raccoon_dir)
        digests["voc_raccoon"] = source_digest(sorted(p for p in root.rglob("*") if p.is_file()), root)
    keep = ("map", "map50", "per_class_ap", "per_class_ap50", "accuracy", "confusion_matrix", "n_images", "n_gt", "n",
            "latency_ms")
    rep = {
        "bars_met": met,
        "table": [{"figure": f, "paper": p, "bar": b, "goal": g, "measured": lookup(reports, key)[1]}
                  for f, key, p, b, g, _ in ROWS],
        "map_seed1": {k: reports["map_seed1"].get(k) for k in keep},
        "map_test": {k: reports["map_test"].get(k) for k in keep},
        "calibrate": {k: reports["calibrate"].get(k) for k in ("n_views", "n_used", "error_px", "max_abs_error_px",
                                                                "rms_reprojection_px")},
        "raccoon": {k: reports["raccoon"].get(k) for k in ("map", "map50", "accuracy", "n_images",
                                                             "baseline_map50", "over_baseline_map50")},
        "raccoon_meanbox": {k: reports["raccoon_meanbox"].get(k) for k in ("map", "map50", "accuracy", "n_images")},
        "closed_loop": reports["closed_loop"],
        "provenance": {"commit": git_commit(), "seeds": SEEDS, "data_sha256": digests},
    }
    if t0_file is not None and Path(t0_file).exists():
        rep["wall_s"] = round(time.time() - float(Path(t0_file).read_text().strip()), 1)
    write_text_atomic(out, json.dumps(rep, indent=2, default=float) + "\n")
    _print(rep)
    return rep


def _print(rep: dict) -> None:
    fmt = {f: spec for f, _, _, _, _, spec in ROWS}
    print(f"{'figure':42s} {'paper':22s} {'bar':12s} {'goal':10s} measured")
    for row in rep["table"]:
        v = row["measured"]
        shown = "-" if v is None else fmt[row["figure"]].format(v)
        print(f"{row['figure']:42s} {row['paper']:22s} {row['bar']:12s} {row['goal']:10s} {shown}")
    print(f"raccoon mean-box baseline mAP@0.5 {rep['raccoon']['baseline_map50']:.3f}; "
          f"closed loop: {rep['closed_loop']['picked']}/{rep['closed_loop']['n_objects']} picked, "
          f"{rep['closed_loop']['sorted_right']}/{rep['closed_loop']['n_placed']} placed right")
    prov = rep["provenance"]
    print(f"commit {prov['commit']}; seeds {prov['seeds']}; data sha256 "
          + ", ".join(f"{k} {v[:16]}" for k, v in prov["data_sha256"].items()))
    if "wall_s" in rep:
        print(f"wall time {rep['wall_s'] / 60:.1f} min")
    print("bars: " + ", ".join(f"{k} {'met' if v else 'MISSED'}" for k, v in rep["bars_met"].items()))


if __name__ == "__main__":
    try:
        summary(*sys.argv[1:5])
    except SurgkitError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
