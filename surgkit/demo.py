"""``make demo``: the main pipeline on small synthetic data, end to end.

Each system contributes step functions ``step(out: Path, ckpt: Path, seed: int) -> dict``
(a short summary), listed in its ``System.demo``; :func:`steps` lists them in order as ``"module:function"``.
The demo prints a short report and writes ``<out>/demo_report.json``.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from pathlib import Path

FOUNDATION = ("foundation: synthetic sample -> HDF5 -> data info/validate", "surgkit.data.sample:demo_step")


def steps() -> list[tuple[str, str]]:
    """(title, "module:function"): the foundation step, then each registered system's steps."""
    from surgkit.models import registry

    return [FOUNDATION] + [s for system in registry.systems() for s in system.demo]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("data/demo"))
    ap.add_argument("--checkpoints", type=Path, default=Path("checkpoints/demo"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", default=None, help="comma-separated step numbers to run (1-based)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    args.checkpoints.mkdir(parents=True, exist_ok=True)
    only = {int(s) for s in args.only.split(",")} if args.only else None
    report = {"steps": []}
    t_all = time.time()
    all_steps = steps()
    for i, (title, ref) in enumerate(all_steps, 1):
        if only and i not in only:
            continue
        print(f"[{i}/{len(all_steps)}] {title}", file=sys.stderr, flush=True)
        mod, fn = ref.split(":")
        t0 = time.time()
        summary = getattr(importlib.import_module(mod), fn)(args.out, args.checkpoints, args.seed)
        report["steps"].append({"title": title, "seconds": round(time.time() - t0, 1), "summary": summary})
    report["seconds"] = round(time.time() - t_all, 1)
    (args.out / "demo_report.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    print("\nsurgkit demo report")
    for s in report["steps"]:
        print(f"- {s['title']}  ({s['seconds']} s)")
        for k, v in (s["summary"] or {}).items():
            print(f"    {k}: {v}")
    print(f"total {report['seconds']} s; report at {args.out / 'demo_report.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
