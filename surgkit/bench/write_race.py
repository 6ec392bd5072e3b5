"""Two ``surgkit ingest`` processes started together on one output, without ``--force``.

Each round writes two different GRACE CSVs (one episode each), starts
``surgkit ingest grace A -o out.h5`` and ``surgkit ingest grace B -o out.h5`` at once and
checks the one allowed outcome: one exits 0, the other exits 2 with a one-line error, and
``out.h5`` is exactly the winner's file (its episode, every stream equal to the winner's own
ingest), with no temporary or lock file left beside it.

    python -m surgkit.bench.write_race --runs 100 --work data/write_race --json-out data/write_race.json
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def write_csv(path: Path, rows: int, seed: int) -> None:
    """A GRACE-layout CSV (the columns of :mod:`surgkit.data.readers.grace`) with random values."""
    from surgkit.data.readers.grace import KINEMATIC_COLUMNS, LABELLED_COLUMNS

    rng = np.random.default_rng(seed)
    kin = rng.normal(size=(rows, len(KINEMATIC_COLUMNS)))
    dist = np.linalg.norm(kin[:, 0:3] - kin[:, 7:10], axis=1)
    lines = [",".join(LABELLED_COLUMNS)]
    for i in range(rows):
        lines.append(",".join(["NH" if i % 4 < 2 else "ST", ["NH", "NP", "TB"][i % 3], str(1000 + i)]
                              + [repr(float(v)) for v in kin[i]] + [repr(float(dist[i]))]))
    path.write_text("\n".join(lines) + "\n")


def streams_of(path: Path) -> dict[str, dict[str, np.ndarray]]:
    from surgkit.data import open_file

    f = open_file(path)
    try:
        return {e: {k: np.asarray(v) for k, v in f.load_episode(e).streams.items()} for e in f.episode_ids()}
    finally:
        f.close()


def same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(a[e].keys() == b[e].keys() and
                                        all(np.array_equal(a[e][k], b[e][k]) for k in a[e]) for e in a)


def one_round(surgkit: str, inputs: list[Path], refs: list[dict], out: Path) -> dict:
    """Start both ingests together; return the outcome and whether it is the allowed one."""
    if out.exists():
        out.unlink()
    procs = [subprocess.Popen([surgkit, "ingest", "grace", str(p), "-o", str(out)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True) for p in inputs]
    res = [(p.wait(), p.stderr.read()) for p in procs]
    codes = [c for c, _ in res]
    ok = sorted(codes) == [0, 2]
    problem = None if ok else f"exit codes {codes}"
    if ok:
        win, lose = codes.index(0), codes.index(2)
        err = res[lose][1].strip().splitlines()
        if len(err) > 2 or "exists" not in res[lose][1]:  # a "waiting for" line, then the one-line error
            ok, problem = False, f"loser's stderr: {res[lose][1]!r}"
        elif not out.exists() or not same(streams_of(out), refs[win]):
            ok, problem = False, "output is not the winner's file"
    left = [p.name for p in out.parent.iterdir() if p.name.endswith((".tmp", ".lock"))]
    if left:
        ok, problem = False, f"left over: {left}"
    lose_err = next((e for c, e in res if c != 0), "")
    how = ("waited for the lock" if "waiting for" in lose_err else
           "refused at publish" if "meanwhile" in lose_err else "refused before writing")
    return {"codes": codes, "ok": ok, "problem": problem, "loser": how}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--rows", type=int, default=20000, help="rows per CSV (a longer write, a wider race window)")
    ap.add_argument("--work", type=Path, default=Path("data/write_race"))
    ap.add_argument("--json-out", type=Path, default=None)
    a = ap.parse_args(argv)
    surgkit = str(Path(sys.executable).with_name("surgkit"))
    work = a.work
    if work.exists():
        shutil.rmtree(work)
    (work / "ref").mkdir(parents=True)
    inputs = [work / "user1_1.csv", work / "user2_1.csv"]
    refs = []
    for i, p in enumerate(inputs):
        write_csv(p, a.rows, seed=i)
        ref = work / "ref" / f"{p.stem}.h5"
        subprocess.run([surgkit, "ingest", "grace", str(p), "-o", str(ref)], check=True, stdout=subprocess.DEVNULL)
        refs.append(streams_of(ref))
    out = work / "race" / "out.h5"
    out.parent.mkdir()
    t0 = time.perf_counter()
    rounds = []
    for r in range(a.runs):
        o = one_round(surgkit, inputs, refs, out)
        rounds.append(o)
        print(f"round {r + 1}/{a.runs}: exit codes {o['codes']}" + ("" if o["ok"] else f"  BAD: {o['problem']}"),
              file=sys.stderr)
    rep = {"runs": a.runs, "rows_per_file": a.rows, "allowed_outcome": sum(o["ok"] for o in rounds),
           "bad": [dict(o, round=i + 1) for i, o in enumerate(rounds) if not o["ok"]],
           "first_input_won": sum(o["codes"][0] == 0 for o in rounds),
           "loser": {k: sum(o["loser"] == k for o in rounds) for k in sorted({o["loser"] for o in rounds})}, "seconds": round(time.perf_counter() - t0, 1)}
    text = json.dumps(rep, indent=2)
    print(text)
    if a.json_out is not None:
        from surgkit.core.fileio import write_text_atomic

        write_text_atomic(a.json_out, text + "\n")
    return rep


if __name__ == "__main__":
    sys.exit(0 if (lambda r: r["allowed_outcome"] == r["runs"])(main()) else 1)
