"""seed 002 Table 1 as a benchmark: the reach recipe over 2-4 hidden layers x 128-512 units.

The actor and the critic are tied (the same layers and units). ``make bench-reach-grid`` trains
the nine runs with ``surgkit train reach`` and scores each with ``surgkit eval --metric reach``;
this module only gathers their JSON into one table::

    python -m surgkit.systems.cricothyrotomy.reach_grid --runs checkpoints/reach-grid \
        --evals data/reach_grid --json-out data/reach_grid.json
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

LAYERS = (2, 3, 4)
UNITS = (128, 256, 512)


def run_name(layers: int, units: int) -> str:
    return f"l{layers}_u{units}"


def gather(runs: Path, evals: Path) -> dict:
    """One row per grid point: the training summary and the evaluation, or what is missing."""
    rows = []
    for layers in LAYERS:
        for units in UNITS:
            name = run_name(layers, units)
            row: dict = {"layers": layers, "units": units}
            for key, path in (("train", runs / name / "train.json"), ("eval", evals / f"{name}.json")):
                row[key] = json.loads(path.read_text()) if path.is_file() else None
            rows.append(row)
    done = [r for r in rows if r["eval"]]
    best = max(done, key=lambda r: (r["eval"]["success_5mm"], -r["eval"]["median_mm"]), default=None)
    return {"grid": rows, "n": len(done),
            "best": None if best is None else {"layers": best["layers"], "units": best["units"],
                                               "success_5mm": best["eval"]["success_5mm"],
                                               "median_mm": best["eval"]["median_mm"]}}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, required=True)
    ap.add_argument("--evals", type=Path, required=True)
    ap.add_argument("--json-out", type=Path, required=True)
    a = ap.parse_args(argv)
    from surgkit.core.jsonio import write_json

    res = gather(a.runs, a.evals)
    for r in res["grid"]:
        e = r["eval"] or {}
        print(f"{r['layers']} x {r['units']:>3}: success<5mm {e.get('success_5mm', float('nan')):.3f}  "
              f"<2mm {e.get('success_2mm', float('nan')):.3f}  <5cm {e.get('success_5cm', float('nan')):.3f}  "
              f"median {e.get('median_mm', float('nan')):.2f} mm")
    write_json(res, a.json_out, force=True)


if __name__ == "__main__":
    main()
