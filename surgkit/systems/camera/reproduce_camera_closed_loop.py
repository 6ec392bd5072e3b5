"""``make reproduce-camera-closed-loop``: the kept GRU fine-tuned for the closed loop, and its offline bars.

``make reproduce-camera`` keeps one GRU (``train pick`` writes ``gru_pick``, copied to ``gru``). In
the closed loop that GRU backed out on the dVRK bag, whose tools are up to ~15 cm apart and never
rest together, so the autocamera never zooms there (docs/SIM.md, "Why the learned camera stood
back"). This target fine-tunes ``gru_pick`` on the reproduction's training file merged with
``synth camera`` motion of that kind (wide, fast, unbroken spreads, half of it one-armed), with
stage 2's recipe (``configs/camera/gru_closed_loop.toml``), and scores it offline with the same
evaluator and bars as ``make reproduce-camera``. Only when those bars hold does the Makefile make
it the final model, ``gru``; then ``make reproduce-closed-loop`` scores it in MuJoCo.

Its steps, each ``python -m surgkit.systems.camera.reproduce_camera_closed_loop STEP``:

- ``base RUNS``: make sure ``RUNS/gru_pick`` holds the picked GRU (from a run that predates
  ``gru_pick``, the ``gru`` it left is copied there, unless that is already a fine-tune);
- ``splits FILE``: write ``autocamera/gru/{train,valid,test}`` into FILE, the autocamera's episodes
  of each GRU split (for training on the teacher's episodes alone; not part of the target);
- ``summary RUNS DATA_DIR OUT [BARS]``: the fine-tune's offline scores next to the picked GRU's,
  the bars, the training run and the provenance, written to ``OUT``; exit 1 on a missed bar.
"""
from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path
from surgkit.core.errors import SurgkitError

BASE, FINETUNE = "gru_pick", "gru_closed_loop"
REPORTS = ("gru_test", "gru_seed1")  # the bars of configs/camera/bars.toml that score the GRU
SYNTH_FILE, MIX_FILE = "camera_closed_loop.h5", "camera_closed_loop_mix.h5"
SEEDS = {"synth_closed_loop": 2, "train": 0}  # the Makefile's
SCORES = (("within 1 mm (teacher forced)", "within_1mm", 100.0, "%"),
          ("active persistence ratio", "active.persistence_ratio", 1.0, "x"),
          ("free run mean", "rollout.mean_mm", 1.0, "mm"))


def ensure_base(runs: str | Path) -> str:
    """``runs/gru_pick`` exists afterwards; returns what was done (for the log)."""
    from surgkit.models import checkpoint as ckpt

    runs = Path(runs)
    if (runs / BASE / "model.pt").exists():
        return f"{runs / BASE}: the picked GRU"
    src = runs / "gru"
    if not (src / "model.pt").exists():
        raise SurgkitError("no picked GRU to start from: run 'make reproduce-camera' first", path=runs / BASE)
    init = Path(str(ckpt.load(src, expect_model="gru").get("extra", {}).get("init_from") or ""))
    if (init.parent.name if init.name == "model.pt" else init.name) == BASE:
        raise SurgkitError(f"{src} is already a closed-loop fine-tune of {BASE}, which is missing; "
                           "run 'make reproduce-camera' again", path=runs / BASE)
    tmp = runs / f".{BASE}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    tmp.rename(runs / BASE)
    return f"{runs / BASE}: copied from {src} (a run from before gru_pick)"


def operator_splits(path: str | Path, operator: str = "autocamera", base: str = "gru") -> dict[str, int]:
    """Write ``<operator>/<base>/{train,valid,test}`` into ``path``: the episodes of ``<base>/...``
    that ``operator`` drove. Returns split name -> episode count (one-line error on a file without
    the base splits or without such episodes)."""
    import h5py

    from surgkit.core.fileio import atomic_path
    from surgkit.data.format import SurgFile, write_split

    path = Path(path)
    with SurgFile(path) as f:
        have = set(f.splits())
        out = {}
        for part in ("train", "valid", "test"):
            src = f"{base}/{part}"
            if src not in have:
                raise SurgkitError(f"no split {src!r} to filter", path=path, field=f"mask/{src}")
            ids = [e for e in f.split(src) if str(f.episode_attrs(e).get("operator", "")) == operator]
            if not ids:
                raise SurgkitError(f"no {operator} episode in split {src!r}", path=path, field="operator")
            out[f"{operator}/{src}"] = ids
    with atomic_path(path, copy_existing=True) as tmp:
        with h5py.File(tmp, "r+") as h5:
            for name, ids in out.items():
                if "mask" in h5 and name in h5["mask"]:
                    del h5["mask"][name]
                write_split(h5, name, ids)
    return {k: len(v) for k, v in out.items()}


def summary(runs: str | Path, data_dir: str | Path, out: str | Path, bars: str | Path | None = None) -> dict:
    """Write the target's report (see the module docstring) and return it."""
    from surgkit.core.bars import check_bars, load_bars, lookup
    from surgkit.core.config import recipe_path
    from surgkit.core.fileio import write_text_atomic
    from surgkit.models import checkpoint as ckpt

    runs, d = Path(runs), Path(data_dir)
    bars_path = Path(bars) if bars is not None else recipe_path("camera/bars.toml")
    bar_list = [b for b in load_bars(bars_path) if b.report in REPORTS]

    def load(name: str) -> dict:
        p = d / name
        if not p.exists():
            raise SurgkitError("missing report", path=p)
        return json.loads(p.read_text())

    tuned = {r: load(f"reproduce_camera_closed_loop_{r.split('_')[1]}.json") for r in REPORTS}
    base = {r: load(f"reproduce_camera_{r}.json") for r in REPORTS}
    met = check_bars(bar_list, tuned, manifest=bars_path)
    p = ckpt.load(runs / FINETUNE, expect_model="gru")
    ts = p["train_state"]
    scores = {r: {key: {"picked": lookup(base[r], key)[1], "closed_loop": lookup(tuned[r], key)[1]}
                  for _, key, _, _ in SCORES} for r in REPORTS}
    files = {k: d / f for k, f in (("synth_closed_loop", SYNTH_FILE), ("train_mix", MIX_FILE))}
    rep = {
        "bars_met": met,
        "all_bars_met": all(met.values()),
        "scores": scores,
        "n": {r: tuned[r].get("n") for r in REPORTS},
        "training": {"run": str(runs / FINETUNE), "init_from": p.get("extra", {}).get("init_from"),
                     "epochs": ts["epoch"], "best_epoch": ts["best_epoch"], "train_config": ts["train_config"],
                     "train_seconds": float(sum(h["seconds"] for h in ts["history"]))},
        "provenance": {"commit": ckpt.git_commit(), "seeds": SEEDS,
                       "data_sha256": {k: ckpt.file_digest(f) for k, f in files.items() if f.exists()}},
        "files": {r: str(d / f"reproduce_camera_closed_loop_{r.split('_')[1]}.json") for r in REPORTS},
    }
    write_text_atomic(out, json.dumps(rep, indent=2, default=float) + "\n")
    return rep


def format_table(rep: dict) -> str:
    """The offline scores, picked GRU against its closed-loop fine-tune, and the bars."""
    lines = [f"{'score':34s} {'split':6s} {'picked GRU':>11s} {'fine-tuned':>11s}"]
    for r in REPORTS:
        for label, key, scale, unit in SCORES:
            s = rep["scores"][r][key]
            fmt = lambda v: "-" if v is None else f"{v * scale:.2f} {unit}"  # noqa: E731
            lines.append(f"{label:34s} {r.split('_')[1]:6s} {fmt(s['picked']):>11s} {fmt(s['closed_loop']):>11s}")
    lines += [f"{'PASS' if ok else 'FAIL'} {name}" for name, ok in rep["bars_met"].items()]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    try:
        if argv[:1] == ["base"] and len(argv) == 2:
            print(ensure_base(argv[1]))
            return 0
        if argv[:1] == ["splits"] and len(argv) == 2:
            print(json.dumps(operator_splits(argv[1])))
            return 0
        if argv[:1] == ["summary"] and 4 <= len(argv) <= 5:
            rep = summary(*argv[1:])
            print(format_table(rep))
            return 0 if rep["all_bars_met"] else 1
    except SurgkitError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print("usage: python -m surgkit.systems.camera.reproduce_camera_closed_loop base RUNS | "
          "summary RUNS DATA_DIR OUT [BARS]", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
