"""A tiny built-in sample so the demo and tests need no external data."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from surgkit.data.format import Episode, write_file


def sample_episodes(n_episodes: int = 3, n: int = 300, rate_hz: float = 30.0, seed: int = 0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    eps = []
    for e in range(n_episodes):
        t = np.arange(n) / rate_hz
        p1 = 0.02 * np.stack([np.sin(t + e), np.cos(t), 0.1 * t], 1) + rng.normal(0, 1e-4, (n, 3))
        p2 = p1 + np.array([0.04, 0.0, 0.0])
        lab = (np.sin(2 * t) > 0).astype(np.int16)
        lab[:5] = -1
        eps.append(Episode(
            id=f"user{e + 1}_1", time_s=t,
            streams={"psm1_tip_m": p1, "psm2_tip_m": p2},
            stream_attrs={"psm1_tip_m": {"unit": "m", "columns": ["x", "y", "z"]},
                          "psm2_tip_m": {"unit": "m", "columns": ["x", "y", "z"]}},
            labels={"gesture_right": lab}, label_names={"gesture_right": ["NH", "NP"]},
            attrs={"user": str(e + 1), "trial": "1", "source_file": "builtin-sample", "rate_hz": rate_hz,
                   "frame": "scene"},
        ))
    return eps


def demo_step(out: Path, ckpt: Path, seed: int) -> dict:
    """Write the built-in sample, then run ``data info`` and ``data validate`` on it."""
    from surgkit.data.info import info
    from surgkit.data.validate import validate_file

    p = write_file(out / "sample.h5", sample_episodes(seed=seed), "sample", force=True)
    d = info(p)
    rep = validate_file(p)
    return {"file": str(p), "episodes": len(d["episodes"]),
            "frames": sum(e["frames"] for e in d["episodes"]), "validate_ok": bool(rep.ok)}
