"""GRACE against SCAN (seed 001 §III-B): ECM path, tools in view and jerk on every GRACE trial.

The paper reports a shorter ECM path for GRACE than for SCAN (p < 0.001, Wilcoxon signed rank
over the user study's paired repetitions). This module replays every labelled GRACE trial in
the MuJoCo camera loop (:func:`surgkit.sim.loop.run_episode`, 100 Hz, ECM tip measured in the
simulation) under a grid of conditions and reports, per condition and trial:

* ``ecm_path_m``: the measured ECM tip's path, sum of |x[k+1] - x[k]| over the 100 Hz frames
  (:func:`surgkit.sim.metrics.path_length`; the authors' metrics script sums the measured
  ECM position over its callbacks the same way); ``cmd_path_m``: the same over the commanded tip;
* ``insertion_path_m``: the part of that path along the keyhole ray (insertion changes);
* ``frames_both_tools_in_view`` and ``ecm_jerk`` (:mod:`surgkit.sim.metrics`);
* the same figures over the first ``--prefix-s`` seconds of each trial (the controllers are
  causal and every episode starts from the same state, so the prefix of a full run is the
  run of the prefix).

Conditions (:data:`CONDITIONS`): ``scan`` is surgkit's fixed-distance midpoint tracker;
``scan_eq1`` is the paper's SCAN (midpoint + eq. 1 zoom, :class:`ScanEq1`); GRACE runs on the
recorded labels (an oracle) and on the gestures recognised online by the fold model that never
saw the trial's user. ``line`` is a preferential line fitted to the trial's recorded
tissue-bite midpoints (the stitches lie on it; the users drew theirs along the suture path),
``f`` puts the same :class:`Follower` (1 Hz critically damped, 5 cm/s) between law and ECM,
``centre`` is GRACE's ``hold="centre"`` (the authors' released script), ``fixed`` runs GRACE at
SCAN's fixed 10 cm instead of eq. 1, and ``b6.5`` is eq. 1 with the 6.5 cm base of the authors'
released SCAN script. The paired comparison is the paper's test, the exact two-sided Wilcoxon
signed rank over trials (with 5 trials its smallest possible p is 2/32 = 0.0625).

Run: ``python -m surgkit.systems.gestures.scan_study --grace-data G.h5 --run RUN --out J.json``.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.systems.gestures.policies import Follower, GraceCamera, ScanEq1

FOLLOW = {"follow_hz": 1.0, "max_speed_mps": 0.05}  # GraceCamera's defaults
NO_FOLLOW = {"follow_hz": 0.0, "max_speed_mps": 0.0}
FIXED_DISTANCE_M = 0.10  # SceneConfig.init_distance_m: the distance surgkit's scan measures and keeps


@dataclass(frozen=True)
class Condition:
    name: str
    controller: str  # scan | scan_eq1 | grace
    gestures: str | None = None  # grace: labels | model
    weight: float = 0.5
    line: bool = False
    follow: bool = True
    hold: str = "pose"
    zoom: bool = True  # False: GRACE at SCAN's fixed distance (eq. 1 with z = 0 and a 10 cm base)
    base_m: float | None = None  # scan_eq1: eq. 1's base (None: the paper's 9 cm)


CONDITIONS: tuple[Condition, ...] = (
    Condition("scan", "scan", follow=False),
    Condition("scan+f", "scan", follow=True),
    Condition("scan_eq1", "scan_eq1", follow=False),
    Condition("scan_eq1+f", "scan_eq1", follow=True),
    Condition("scan_eq1 b6.5 f", "scan_eq1", follow=True, base_m=0.065),  # the authors' released SCAN script
    Condition("grace_lab w.5 f", "grace", "labels", 0.5),
    Condition("grace_lab w.5", "grace", "labels", 0.5, follow=False),
    Condition("grace_lab w1 f", "grace", "labels", 1.0),
    Condition("grace_lab w.5 line f", "grace", "labels", 0.5, line=True),
    Condition("grace_lab w1 line f", "grace", "labels", 1.0, line=True),
    Condition("grace_lab w1 line f centre", "grace", "labels", 1.0, line=True, hold="centre"),
    Condition("grace_lab w.5 f fixed", "grace", "labels", 0.5, zoom=False),
    Condition("grace_lab w1 line f fixed", "grace", "labels", 1.0, line=True, zoom=False),
    Condition("grace_rec w.5 f", "grace", "model", 0.5),
    Condition("grace_rec w1 line f", "grace", "model", 1.0, line=True),
)
REFERENCES = ("scan", "scan+f", "scan_eq1", "scan_eq1+f", "scan_eq1 b6.5 f")


def preferential_line(mid: np.ndarray, mask: np.ndarray) -> dict[str, Any] | None:
    """Least-squares 3D line through the midpoints ``mid[mask]`` (principal axis), as two end points.

    The ends are the extreme projections of the masked points, so the segment spans them.
    Returns None with fewer than two distinct points.
    """
    pts = np.asarray(mid, float)[np.asarray(mask, bool)]
    if len(pts) < 2:
        return None
    c = pts.mean(axis=0)
    _, s, vt = np.linalg.svd(pts - c, full_matrices=False)
    if s[0] <= 1e-12:
        return None
    u = vt[0]
    t = (pts - c) @ u
    resid = pts - c - np.outer(t, u)
    return {"points": [c + t.min() * u, c + t.max() * u], "length_m": float(t.max() - t.min()),
            "rms_off_line_m": float(np.sqrt(np.mean(np.sum(resid ** 2, axis=1)))), "n": int(len(pts))}


class Smoothed:
    """Any tip policy followed by a :class:`Follower` (starting at the measured ECM tip)."""

    def __init__(self, inner: Any, follow_hz: float, max_speed_mps: float):
        self.inner, self.follower = inner, Follower(follow_hz, max_speed_mps)
        self.name = f"{getattr(inner, 'name', 'policy')}+f"
        self.reset()

    def reset(self) -> None:
        self.inner.reset()
        self.follower.reset()
        self._last_t: float | None = None

    def step(self, obs: dict[str, Any]) -> np.ndarray:
        t = float(obs.get("t_s", 0.0))
        if self.follower.x is None and obs.get("ecm_tip_m") is not None:
            self.follower.reset(obs["ecm_tip_m"])
        dt = float(obs.get("dt_s", 0.01)) if self._last_t is None else max(t - self._last_t, 0.0)
        self._last_t = t
        return self.follower.step(self.inner.step(obs), dt)


def build(c: Condition, *, run: str | Path | None, user: str, line: Sequence | None) -> Any:
    """The policy of condition ``c`` for one trial (``user`` picks the fold model)."""
    from surgkit.systems.camera.policies.scan import Scan

    fk = FOLLOW if c.follow else NO_FOLLOW
    if c.controller == "scan":
        return Smoothed(Scan(), **fk) if c.follow else Scan()
    if c.controller == "scan_eq1":
        return ScanEq1(**fk, **({} if c.base_m is None else {"zoom_base_m": c.base_m}))
    if c.gestures == "model" and run is None:
        raise SurgkitError("recognised-gesture conditions need --run (a LOUO gesture run)", field="--run")
    zk = {} if c.zoom else {"zoom_base_m": FIXED_DISTANCE_M, "zoom_gain": 0.0}
    return GraceCamera(run if c.gestures == "model" else None, gestures=c.gestures or "labels",
                       fold=user if c.gestures == "model" else None, weight=c.weight,
                       line=line if c.line else None, hold=c.hold, fusion="joint", smooth_s=0.0, **fk, **zk)


def trial_figures(rec: Any, cfg: Any, n: int | None = None) -> dict[str, Any]:
    """Path (measured and commanded), tools in view and jerk over the first ``n`` frames of ``rec``."""
    from surgkit.sim.loop import figures
    from surgkit.sim.metrics import path_length

    if n is not None and n < rec.n:
        rec = dataclasses.replace(rec, **{k: getattr(rec, k)[:n] for k in (
            "t_s", "psm1", "psm2", "ecm_tip", "cam_pos", "cam_R", "desired", "q", "blind", "ik_clamped")})
    f = figures(rec, cfg)
    ins = np.linalg.norm(rec.ecm_tip - cfg.keyhole(), axis=1)
    return {"frames": f["frames"], "ecm_path_m": f["ecm_path_m"],
            "cmd_path_m": path_length(rec.desired[np.all(np.isfinite(rec.desired), axis=1)]),
            # the part along the keyhole ray: the insertion changes (eq. 1's zoom, and the tools'
            # motion toward or away from the keyhole, which reaches the tip 1:1 where lateral
            # motion is scaled down by the lever about the keyhole)
            "insertion_path_m": float(np.abs(np.diff(ins)).sum()) if len(ins) > 1 else 0.0,
            "frames_both_tools_in_view": f["frames_both_tools_in_view"],
            "ecm_jerk": f["ecm_jerk"], "zoom_m_mean": f["zoom_m"]["mean"], "blind_frames": f["blind_frames"],
            "ik_clamped_frames": f["ik_clamped_frames"]}


def signed_rank_p(diff: Sequence[float]) -> float:
    """Exact two-sided Wilcoxon signed-rank p of paired differences (zeros dropped; average ranks for ties)."""
    d = np.asarray([x for x in diff if x != 0.0], float)
    n = len(d)
    if n == 0:
        return 1.0
    a = np.abs(d)
    order = np.argsort(a, kind="stable")
    ranks = np.empty(n)
    ranks[order] = np.arange(1, n + 1, dtype=float)
    for v in np.unique(a):  # average ranks of ties
        ranks[a == v] = ranks[a == v].mean()
    w_obs = float(ranks[d > 0].sum())
    centre = ranks.sum() / 2.0
    dev = abs(w_obs - centre)
    hits = sum(1 for signs in itertools.product((0, 1), repeat=n)
               if abs(float(np.dot(signs, ranks)) - centre) >= dev - 1e-12)
    return hits / 2.0 ** n


def compare(rows: dict[str, dict[str, Any]], a: str, b: str, key: str = "ecm_path_m",
            part: str = "full") -> dict[str, Any]:
    """``a`` against ``b`` on ``key`` over the trials both ran: ratio of totals, per-trial wins, p."""
    trials = [t for t in rows[a]["trials"] if t in rows[b]["trials"]]
    xa = [rows[a]["trials"][t][part][key] for t in trials]
    xb = [rows[b]["trials"][t][part][key] for t in trials]
    return {"n": len(trials), "ratio": float(sum(xa) / sum(xb)) if sum(xb) else float("nan"),
            "a_shorter": int(sum(x < y for x, y in zip(xa, xb))),
            "p_signed_rank": signed_rank_p([x - y for x, y in zip(xa, xb)])}


def _seed(seed: int) -> None:
    """Every episode from the same seed, as ``surgkit sim camera`` runs them."""
    import random

    random.seed(seed)
    np.random.seed(seed)
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(seed)


def run_study(grace_data: str | Path, *, run: str | Path | None, conditions: Sequence[Condition] = CONDITIONS,
              trials: Sequence[str] | None = None, seconds: float | None = None, prefix_s: float = 45.0,
              seed: int = 0, log: Any = None) -> dict[str, Any]:
    """Every condition on every trial; the JSON-ready result (per-trial figures and comparisons)."""
    from surgkit.data.format import open_file
    from surgkit.sim.config import SceneConfig
    from surgkit.sim.loop import CameraSim, run_episode
    from surgkit.sim.replay import load_motion

    sim = CameraSim(SceneConfig())
    sf = open_file(grace_data)
    try:
        def labelled(e: str) -> bool:
            g = sf.group(e)
            return "labels" in g and {"gesture_left", "gesture_right"} <= set(g["labels"].keys())

        ids = list(trials) if trials else [e for e in sf.episode_ids() if labelled(e)]
        if not ids or not all(labelled(e) for e in ids):
            raise SurgkitError("every trial needs gesture_left and gesture_right labels", path=grace_data,
                               field="labels")
        whole = {e: load_motion(sf, e, sim.cfg) for e in ids}
        motions = whole if seconds is None else {e: load_motion(sf, e, sim.cfg, seconds=seconds) for e in ids}
        users = {e: str(sf.episode_attrs(e)["user"]) for e in ids}
        tb = {e: sf.label_names(e, "gesture_right").index("TB") for e in ids}
    finally:
        sf.close()
    # the line stands for the one the user draws along the suture path before the task: it is
    # fitted on the whole trial's bites, also when the replay is cut
    lines = {e: preferential_line(m.midpoint(), m.labels["gesture_right"] == tb[e]) for e, m in whole.items()}
    n_prefix = int(round(prefix_s * sim.cfg.control_rate_hz))
    out: dict[str, Any] = {"data": str(grace_data), "run": str(run) if run else None, "seconds": seconds,
                           "prefix_s": prefix_s, "rate_hz": sim.cfg.control_rate_hz,
                           "trials": {e: {"user": users[e], "frames": motions[e].n,
                                          "line": lines[e]} for e in ids}, "conditions": {}}
    label_logs: dict[str, list[str]] = {}
    for c in conditions:
        if c.gestures == "model" and run is None:
            continue
        row: dict[str, Any] = {"spec": dataclasses.asdict(c), "trials": {}}
        t0 = time.perf_counter()
        for e in ids:
            line = lines[e]["points"] if lines[e] else None
            if c.line and line is None:
                raise SurgkitError("no tissue-bite frames to fit a preferential line", path=grace_data, field=e)
            pol = build(c, run=run, user=users[e], line=line)
            _seed(seed)
            rec = run_episode(sim, pol, motions[e])
            r: dict[str, Any] = {"full": trial_figures(rec, sim.cfg), "prefix": trial_figures(rec, sim.cfg, n_prefix)}
            if isinstance(pol, GraceCamera):
                g = [x for _, x in pol.log]
                r["gesture_share"] = {k: g.count(k) / max(1, len(g)) for k in ("NH", "NP", "TB", "ST")}
                if c.gestures == "labels":
                    label_logs.setdefault(e, g)
                elif e in label_logs and len(label_logs[e]) == len(g):
                    # the recogniser's fused gesture against the recorded one at the same 30 Hz updates
                    r["gesture_agreement"] = float(np.mean([x == y for x, y in zip(g, label_logs[e])]))
            row["trials"][e] = r
        row["wall_s"] = round(time.perf_counter() - t0, 1)
        for part in ("full", "prefix"):
            row[part] = {k: float(sum(row["trials"][e][part][k] for e in ids))
                         for k in ("ecm_path_m", "cmd_path_m", "insertion_path_m", "frames_both_tools_in_view",
                                   "frames")}
            jn = [(row["trials"][e][part]["ecm_jerk"], row["trials"][e][part]["frames"]) for e in ids]
            row[part]["ecm_jerk"] = float(sum(j * n for j, n in jn) / sum(n for _, n in jn))
        out["conditions"][c.name] = row
        if log:
            log(f"{c.name:28s} path {row['full']['ecm_path_m']:.3f} m  ({row['wall_s']:.0f} s)")
    rows = out["conditions"]
    out["comparisons"] = {
        name: {ref: {part: compare(rows, name, ref, part=part) for part in ("full", "prefix")}
               for ref in REFERENCES if ref in rows}
        for name in rows if name not in REFERENCES}
    return out


def table(res: dict[str, Any]) -> str:
    """One row per condition: path, ratios and wins against the two SCANs, tools in view, jerk."""
    rows = res["conditions"]
    n_tr = len(res["trials"])
    pre = f"{res['prefix_s']:g}s /eq1+f"
    head = (f"{'condition':28s} {'path m':>7s} {'ins m':>6s} {'/scan':>6s} {'/eq1':>6s} {'/eq1+f':>6s} "
            f"{'<eq1+f':>6s} {'p':>6s} {pre:>10s} {'both in view':>13s} {'jerk':>7s}")
    lines = [f"GRACE against SCAN: {n_tr} trials, {sum(t['frames'] for t in res['trials'].values())} frames at "
             f"{res['rate_hz']:g} Hz; path = measured ECM tip, ins = its part along the keyhole ray (insertion); "
             f"<eq1+f, p: trials where the row is shorter than scan_eq1+f, signed-rank p", head, "-" * len(head)]
    for name, r in rows.items():
        f = r["full"]

        def ratio(ref: str, part: str = "full") -> str:
            return f"{f['ecm_path_m'] / rows[ref][part]['ecm_path_m']:.2f}" if ref in rows and part == "full" else (
                f"{r[part]['ecm_path_m'] / rows[ref][part]['ecm_path_m']:.2f}" if ref in rows else "-")
        cmp_ = res["comparisons"].get(name, {}).get("scan_eq1+f", {}).get("full")
        wins = f"{cmp_['a_shorter']}/{cmp_['n']}" if cmp_ else "-"
        p = f"{cmp_['p_signed_rank']:.3f}" if cmp_ else "-"
        lines.append(f"{name:28s} {f['ecm_path_m']:7.3f} {f['insertion_path_m']:6.3f} {ratio('scan'):>6s} "
                     f"{ratio('scan_eq1'):>6s} {ratio('scan_eq1+f'):>6s} {wins:>6s} {p:>6s} "
                     f"{ratio('scan_eq1+f', 'prefix'):>10s} "
                     f"{int(f['frames_both_tools_in_view']):>6d}/{int(f['frames']):<6d} {f['ecm_jerk']:7.2f}")
    return "\n".join(lines)


PER_TRIAL_ROWS = ("scan", "scan_eq1+f", "grace_lab w.5 f", "grace_rec w.5 f", "grace_lab w1 line f",
                  "grace_rec w1 line f")


def per_trial_table(res: dict[str, Any], names: Sequence[str] = PER_TRIAL_ROWS) -> str:
    """ECM path (m) per trial for the main rows, and the recogniser's agreement with the labels."""
    rows = res["conditions"]
    names = [n for n in names if n in rows]
    trials = list(res["trials"])
    head = f"{'ECM path (m)':28s} " + " ".join(f"{t:>8s}" for t in trials) + f" {'total':>8s}"
    out = [head, "-" * len(head)]
    for n in names:
        out.append(f"{n:28s} " + " ".join(f"{rows[n]['trials'][t]['full']['ecm_path_m']:8.3f}" for t in trials)
                   + f" {rows[n]['full']['ecm_path_m']:8.3f}")
    for n in names:
        ag = [rows[n]["trials"][t].get("gesture_agreement") for t in trials]
        if all(a is not None for a in ag):
            out.append(f"{'agreement ' + n.split()[0]:28s} " + " ".join(f"{a:8.3f}" for a in ag))
            break
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grace-data", type=Path, required=True, help="ingested GRACE trials (surgkit ingest grace)")
    ap.add_argument("--run", type=Path, default=None,
                    help="LOUO gesture run (surgkit train gesture --all-folds); without it no recognised-gesture rows")
    ap.add_argument("--out", type=Path, default=Path("data/grace_scan_study.json"))
    ap.add_argument("--trials", nargs="*", default=None, help="episode ids (default: every labelled trial)")
    ap.add_argument("--seconds", type=float, default=None, help="cut each trial (default: whole trials)")
    ap.add_argument("--prefix-s", type=float, default=45.0, help="also report the first N s of each trial")
    ap.add_argument("--conditions", nargs="*", default=None, help=f"subset of: {', '.join(c.name for c in CONDITIONS)}")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--force", action="store_true", help="overwrite --out")
    a = ap.parse_args(argv)
    from surgkit.core.fileio import check_output
    from surgkit.core.jsonio import write_json

    try:
        check_output(a.out, a.force)
        conds = CONDITIONS
        if a.conditions:
            known = {c.name: c for c in CONDITIONS}
            bad = [n for n in a.conditions if n not in known]
            if bad:
                raise SurgkitError(f"unknown conditions {bad}", field="--conditions")
            conds = tuple(known[n] for n in a.conditions)
        if a.run is not None and not (a.run / "gesture_run.json").exists():
            raise SurgkitError("not a gesture run (no gesture_run.json)", path=a.run, field="--run")
        import torch

        torch.set_num_threads(1)
        t0 = time.time()
        res = run_study(a.grace_data, run=a.run, conditions=conds, trials=a.trials, seconds=a.seconds,
                        prefix_s=a.prefix_s, seed=a.seed, log=lambda m: print(m, file=sys.stderr, flush=True))
        res["total_s"] = round(time.time() - t0, 1)
        res["table"] = table(res) + "\n\n" + per_trial_table(res)
        write_json(res, a.out, force=a.force)
    except SurgkitError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(res["table"])
    print(f"wrote {a.out} ({res['total_s']} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
