"""``surgkit eval --metric jerk`` and ``--metric latent-tsne`` for the drilling system.

- :func:`evaluate_jerk` scores the burr paths stored in a file (``streams/burr_substeps_m``:
  the demonstrations of ``synth drilling``, or the runs ``sim drilling --record`` writes), per
  episode and on average, with the same filter and metrics as the ``sim drilling`` report
  (:func:`jerk_figures`).
- :func:`evaluate_tsne` embeds a model's latent states over demonstrations in 2-D with
  scikit-learn's t-SNE and plots them coloured by the tick's phase in the helix's period and by
  time, as seed 003's Fig. 8 (HECO: z^p, the LSTM's state; the VAE: its z).

The jerk score (Table II's "jerk score", whose units the paper does not give) is defined here
as the root of the mean squared jerk of the low-passed burr path, in mm/s^3:
``jerk_score = 1000 * sqrt(msj_m2_s6)``.  Lower is smoother.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.metrics.smoothness import ldlj, lowpass, mean_squared_jerk

JERK_CUTOFF_HZ = 2.0


def jerk_score(msj_m2_s6: float) -> float:
    """Table II's jerk score as defined here: RMS jerk in mm/s^3."""
    return 1000.0 * math.sqrt(msj_m2_s6) if np.isfinite(msj_m2_s6) else float("nan")


def jerk_figures(path_m: np.ndarray, rate_hz: float, cutoff_hz: float = JERK_CUTOFF_HZ) -> dict[str, float]:
    """``msj_m2_s6``, ``ldlj`` and ``jerk_score`` of an (N, 3) path sampled at ``rate_hz``, low-passed first."""
    x = lowpass(np.asarray(path_m, float), rate_hz, cutoff_hz)
    msj = mean_squared_jerk(x, 1.0 / rate_hz)
    return {"msj_m2_s6": msj, "ldlj": ldlj(x, 1.0 / rate_hz), "jerk_score": jerk_score(msj)}


def _mean(v: Sequence[float]) -> float | None:
    v = [x for x in v if x is not None and np.isfinite(x)]
    return float(np.mean(v)) if v else None


def evaluate_jerk(*, data: str | Path, episodes: Sequence[str] | None = None, split: str | None = None,
                  checkpoint: Any = None, **_: Any) -> dict[str, Any]:
    """Smoothness of the stored burr paths: per episode and the means over them, with ``n``."""
    from surgkit.data.surgfile import open_file

    if checkpoint is not None:
        raise SurgkitError("--metric jerk scores the paths stored in --data; it takes no --checkpoint",
                           field="--checkpoint")
    p = Path(data)
    if not p.exists():
        raise SurgkitError("no such file", path=p)
    rows = []
    with open_file(p) as f:
        ids = list(episodes) if episodes else (f.split(split) if split else f.episode_ids())
        for eid in ids:
            if eid not in f.episode_ids():
                raise SurgkitError(f"no episode {eid!r}", path=p, field="--episode")
            if "burr_substeps_m" not in f.stream_names(eid):
                raise SurgkitError("no streams/burr_substeps_m (a drilling demonstration or sim drilling --record)",
                                   path=p, field=eid)
            g = f.group(eid)["streams/burr_substeps_m"]
            rate = float(g.attrs.get("substep_hz", 0) or 0)
            if rate <= 0:
                raise SurgkitError("burr_substeps_m has no substep_hz attribute", path=p, field=eid)
            sub = np.asarray(g[()], float)
            if sub.ndim != 2 or sub.shape[1] % 3:
                raise SurgkitError(f"burr_substeps_m must be (N, 3 S), got {sub.shape}", path=p, field=eid)
            path = sub.reshape(-1, 3)
            attrs = f.episode_attrs(eid)
            rows.append({"episode": eid, "outcome": attrs.get("outcome"), "samples": int(len(path)),
                         **jerk_figures(path, rate)})
    return {"metric": "jerk", "data": str(p), "n": len(rows),
            "msj_m2_s6": _mean([r["msj_m2_s6"] for r in rows]), "ldlj": _mean([r["ldlj"] for r in rows]),
            "jerk_score": _mean([r["jerk_score"] for r in rows]),
            "definition": {"filter": f"zero-phase Butterworth order 4 at {JERK_CUTOFF_HZ:g} Hz on the substep path",
                           "msj_m2_s6": "mean over samples of |d3x/dt3|^2 (third finite differences)",
                           "ldlj": "-ln(T^3 / v_peak^2 * integral |d2v/dt2|^2 dt)",
                           "jerk_score": "1000 * sqrt(msj_m2_s6): RMS jerk in mm/s^3"},
            "episodes": rows}


evaluate_jerk.scores_data = True  # type: ignore[attr-defined]  # no --checkpoint or --predictions


def latents(checkpoint: str | Path, data: str | Path, episodes: Sequence[str] | None = None) -> dict[str, Any]:
    """A model's latent states along demonstrations, teacher-forced (HECO: mu of z^p; VAE: mu of z)."""
    import torch

    from surgkit.models import checkpoint as ck
    from surgkit.systems.drilling.data import load_demos
    from surgkit.systems.drilling.models.heco import eq8_inputs

    payload = ck.load(checkpoint, expect_model=("heco", "vae"))
    cfg, net = ck.build_model(payload)
    demos = load_demos(data, episodes)
    zs, ticks = [], []
    with torch.no_grad():
        for x, a in zip(demos.images, demos.actions):
            img = torch.from_numpy(x)
            mu = torch.cat([net.encode(img[s:s + 256])[0] for s in range(0, len(img), 256)])
            if payload["model"] == "heco":
                at = torch.as_tensor(a, dtype=torch.float32)
                a_prev = torch.vstack([net.a_start.view(1, 3), at[:-1]])[None]
                prev, same, count = eq8_inputs(mu[None], cfg.period)
                mu, _, _ = net.dynamics(net.lstm_input(prev, same, count, a_prev))
                mu = mu[0]
            zs.append(mu.numpy())
            ticks.append(np.arange(len(x)))
    return {"model": payload["model"], "z": np.concatenate(zs), "tick": np.concatenate(ticks),
            "period": int(getattr(cfg, "period", 0) or payload.get("extra", {}).get("period") or 20),
            "episodes": demos.ids}


def evaluate_tsne(*, checkpoint: str | Path | None, data: str | Path, episodes: Sequence[str] | None = None,
                  plot: str | Path | None = None, json_out: str | Path | None = None, seed: int = 0,
                  force: bool = False, **_: Any) -> dict[str, Any]:
    """t-SNE of the latent states (Fig. 8): a PNG coloured by phase and by tick, and the embedding's size."""
    from sklearn.manifold import TSNE

    if checkpoint is None:
        raise SurgkitError("--metric latent-tsne needs --checkpoint RUN", field="--checkpoint")
    lat = latents(checkpoint, data, episodes)
    z = lat["z"]
    if len(z) < 10:
        raise SurgkitError(f"only {len(z)} latent states; t-SNE needs at least 10", path=data)
    emb = TSNE(n_components=2, perplexity=min(30.0, (len(z) - 1) / 3), random_state=seed, init="pca").fit_transform(z)
    phase = lat["tick"] % lat["period"]
    if plot is None and json_out not in (None, "-"):
        plot = Path(str(json_out)).with_suffix(".png")
    if plot is not None:
        _plot(plot, emb, phase, lat["tick"], f"{lat['model']} latent (t-SNE), T = {lat['period']}", force)
    # how well the embedding separates phases: mean distance to the phase's centroid over the overall spread
    cent = np.stack([emb[phase == k].mean(0) if (phase == k).any() else np.zeros(2) for k in range(lat["period"])])
    within = float(np.mean(np.linalg.norm(emb - cent[phase], axis=1)))
    spread = float(np.mean(np.linalg.norm(emb - emb.mean(0), axis=1)))
    return {"metric": "latent-tsne", "model": lat["model"], "n": int(len(z)), "episodes": len(lat["episodes"]),
            "period": lat["period"], "phase_spread_ratio": within / spread if spread > 0 else None,
            "plot": None if plot is None else str(plot)}


def _plot(path, emb, phase, tick, title, force) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from surgkit.core.fileio import atomic_path

    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    try:
        for ax, c, lab, cmap in ((axes[0], phase, "phase in the period (ticks)", "hsv"),
                                 (axes[1], tick, "tick", "viridis")):
            s = ax.scatter(emb[:, 0], emb[:, 1], c=c, s=2, cmap=cmap)
            fig.colorbar(s, ax=ax, label=lab)
            ax.set_xticks([])
            ax.set_yticks([])
        fig.suptitle(title)
        fig.tight_layout()
        with atomic_path(path, force=True) as tmp:
            fig.savefig(tmp, dpi=100, format="png")
    finally:
        plt.close(fig)
