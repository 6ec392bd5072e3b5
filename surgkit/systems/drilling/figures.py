"""Figures of recorded drilling runs: the depth-error trace.

The depth error of a run, at every removal step (20 Hz, ``streams/burr_substeps_m``), is how far
the burr's lowest point lies below the shell's inner surface under it:

``e(t) = (outer_z(x, y) - thickness) - (z - r_b)``

negative while shell is left under the burr, 0 where it cuts through, and at most the membrane
limit (80 um) without a breakthrough. A cut succeeds when ``e`` has passed 0 all the way round
and never passed the limit; the trace shows how each controller gets there.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.systems.drilling.config import DrillConfig


def depth_error(path_m: np.ndarray, thickness_m: float, cfg: DrillConfig | None = None) -> np.ndarray:
    """(N,) depth error in metres of the burr centres ``path_m`` (N, 3) over a shell of ``thickness_m``."""
    cfg = cfg or DrillConfig()
    p = np.asarray(path_m, float).reshape(-1, 3)
    inner = cfg.outer_z(p[:, 0], p[:, 1]) - float(thickness_m)
    return inner - (p[:, 2] - cfg.burr_radius_m)


def read_trace(path: str | Path, episode: str, cfg: DrillConfig | None = None) -> dict[str, Any]:
    """One recorded run (or demonstration) of ``path``: time (s), depth error (m), outcome, thickness."""
    from surgkit.data.surgfile import open_file

    cfg = cfg or DrillConfig()
    with open_file(path) as f:
        if episode not in f.episode_ids():
            raise SurgkitError(f"no episode {episode!r}", path=path, field="--episode")
        if "burr_substeps_m" not in f.stream_names(episode):
            raise SurgkitError("no streams/burr_substeps_m (not a drilling run)", path=path, field=episode)
        attrs = f.episode_attrs(episode)
        if "shell_thickness_m" not in attrs:
            raise SurgkitError("no shell_thickness_m attribute", path=path, field=episode)
        fine = np.asarray(f.stream(episode, "burr_substeps_m"), float).reshape(-1, 3)
    rate = cfg.control_hz * cfg.substeps
    th = float(attrs["shell_thickness_m"])
    return {"t_s": (np.arange(len(fine)) + 1) / rate, "error_m": depth_error(fine, th, cfg),
            "outcome": str(attrs.get("outcome", "")), "cause": str(attrs.get("cause", "") or ""), "thickness_m": th}


def plot_depth_traces(traces: Sequence[tuple[str, str | Path, str]], out: str | Path,
                      cfg: DrillConfig | None = None, title: str = "") -> dict[str, Any]:
    """Plot the depth error of each (label, file, episode) against time in one PNG at ``out``.

    :returns: per trace its label, outcome, the deepest and the final error in um, and ``n`` samples.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from surgkit.core.fileio import atomic_path

    cfg = cfg or DrillConfig()
    rows = []
    fig, ax = plt.subplots(figsize=(7, 3.6))
    try:
        for label, path, episode in traces:
            tr = read_trace(path, episode, cfg)
            e_um = tr["error_m"] * 1e6
            end = tr["outcome"] + (f" ({tr['cause']})" if tr["cause"] else "")
            ax.plot(tr["t_s"], e_um, lw=1.0, label=f"{label}: {end}")
            rows.append({"label": label, "file": str(path), "episode": episode, "outcome": tr["outcome"],
                         "cause": tr["cause"], "thickness_um": tr["thickness_m"] * 1e6,
                         "deepest_um": float(e_um.max()), "final_um": float(e_um[-1]), "n": int(len(e_um))})
        ax.axhline(0.0, color="k", lw=0.8, ls="--")
        ax.axhline(cfg.membrane_limit_m * 1e6, color="r", lw=0.8, ls="--", label="membrane limit")
        ax.set_ylim(-450.0, cfg.membrane_limit_m * 1e6 + 40.0)  # from about the intact shell's top
        ax.set_xlabel("time (s)")
        ax.set_ylabel("burr below inner surface (µm)")
        ax.set_title(title or "depth error: the burr's lowest point against the shell's inner surface")
        ax.legend(fontsize=7, loc="upper left")
        fig.tight_layout()
        with atomic_path(out, force=True) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)
    return {"plot": str(out), "traces": rows}
