"""surgkit bench latency."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer



def latency_cmd(
    checkpoint_dense: Optional[Path] = typer.Option(None, "--checkpoint-dense", help="Dense run directory (default: an untrained net; latency does not depend on weights)."),
    checkpoint_gru: Optional[Path] = typer.Option(None, "--checkpoint-gru", help="GRU run directory (default: an untrained net)."),
    data: Optional[Path] = typer.Option(None, "--data", help="Drive the bench with this file's test episodes (default: a synthetic walk)."),
    ticks: int = typer.Option(3000, "--ticks", help="Timed 100 Hz ticks (after 200 warm-up ticks)."),
    seed: int = typer.Option(0, "--seed", help="Seed for the synthetic stream and untrained weights."),
    block: int = typer.Option(50, "--block", min=1, help="Ticks each variant runs in a row before the next takes over (1: interleave every tick, which times a cold cache)."),
    json_out: Optional[Path] = typer.Option(None, "--json-out", help="Write the results as JSON here (stdout if omitted)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing --json-out."),
) -> None:
    """Per-tick latency, one thread: dense, GRU windowed (50-step re-run) and GRU streaming (state carried)."""
    from surgkit.systems.camera.latency import run
    from surgkit.core.progress import console
    from surgkit.core.jsonio import write_json

    res = run(checkpoint_dense, checkpoint_gru, data=data, ticks=ticks, seed=seed, block=block)
    con = console()
    for k in ("dense", "gru_windowed", "gru_streaming", "dense_torch", "gru_streaming_torch"):
        d = res["detail"][k]
        cold = f", first tick of a block {d['cold_ms']:.4f} ms" if "cold_ms" in d else ""
        con.print(f"{k:>20}: median {d['median_ms']:.4f} ms, p99 {d['p99_ms']:.4f} ms{cold}", highlight=False)
    con.print(f"streaming speed-up over windowed: {res['streaming_speedup']:.1f}x; "
              f"streaming vs windowed output: median {res['streaming_vs_windowed_mm']['median']:.4f} mm, "
              f"p99 {res['streaming_vs_windowed_mm']['p99']:.4f} mm", highlight=False)
    write_json(res, json_out, force=force)
