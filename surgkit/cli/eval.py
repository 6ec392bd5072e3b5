"""``surgkit eval --metric NAME``: score a checkpoint, or a predictions file, on a file, write JSON.

Each system registers its metric families (``System.metrics`` in
:mod:`surgkit.models.registry`), and the shared layers register ``map`` and ``pd``
(``SHARED_METRICS``): the ``--metric`` name maps to ``"module:function"``.
The function receives the parsed options as keyword arguments and returns a
JSON-able dict (always with ``n``). A function that scores ``--predictions`` names a
``predictions`` parameter; the others are refused one.
"""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from surgkit.core.errors import SurgkitError
from surgkit.cli._common import check_fail_under, parse_fail_under
from surgkit.core.jsonio import write_json
from surgkit.models import registry


def evaluator(name: str):
    """The evaluator function registered for ``--metric name``."""
    table = registry.metrics()
    if name not in table:
        raise SurgkitError(f"unknown metric {name!r}; choose one of {sorted(table)}", field="--metric")
    return registry.resolve(table[name])


def register(app: typer.Typer) -> None:
    @app.command("eval")
    def eval_cmd(
        metric: str = typer.Option(..., "--metric", "-m", help="Metric family: " + ", ".join(sorted(registry.metrics())) + "."),
        checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", "-c", help="Run directory or checkpoint file to score (or give --predictions)."),
        predictions: Optional[Path] = typer.Option(None, "--predictions", help="Score this predictions file instead of a checkpoint: COCO results JSON for map, CSV or JSON image_id,keypoint,x,y for pd."),
        score_threshold: float = typer.Option(0.9, "--score-threshold", help="map: accuracy and the confusion matrix keep detections scoring at least this (mAP uses all)."),
        pd_px: Optional[str] = typer.Option(None, "--pd-px", help="pd: pixel thresholds n of P^PD=n, comma-separated (default 5,10,20,30)."),
        data: Optional[Path] = typer.Option(None, "--data", "-d", help="surgkit HDF5 file to score on (not for reach, whose environment draws the goals)."),
        goals: Optional[int] = typer.Option(None, "--goals", help="reach: episodes, one per goal drawn from --seed (default 1000)."),
        split: Optional[str] = typer.Option(None, "--split", help="Named split in the file (e.g. test, louo:3/test). Default: every episode."),
        episode: Optional[List[str]] = typer.Option(None, "--episode", help="Score only these episode ids (repeatable)."),
        json_out: Optional[Path] = typer.Option(None, "--json-out", help="Write the result JSON here (stdout if omitted)."),
        plot: Optional[Path] = typer.Option(None, "--plot", help="Write the metric's plot (PNG) here; default next to --json-out."),
        fail_under: Optional[List[str]] = typer.Option(None, "--fail-under", help="METRIC=VALUE (dotted keys allowed); exit 1 if the metric is below VALUE. Repeatable or comma-separated."),
        seed: int = typer.Option(0, "--seed", help="Random seed for anything stochastic in evaluation."),
        device: str = typer.Option("cpu", "--device", help="Where the model runs: cpu or cuda."),
        force: bool = typer.Option(False, "--force", help="Overwrite an existing --json-out or --plot (and the plot next to --json-out)."),
    ) -> None:
        """Score a trained checkpoint, or a predictions file, with a paper's metric and write JSON."""
        import inspect

        from surgkit.core.device import resolve_device

        bars = parse_fail_under(fail_under)
        fn = evaluator(metric)
        scores_data = bool(getattr(fn, "scores_data", False))  # it scores what --data itself holds (jerk)
        if not scores_data and (checkpoint is None) == (predictions is None):
            raise SurgkitError("give exactly one of --checkpoint and --predictions", field="--checkpoint")
        if predictions is not None and "predictions" not in inspect.signature(fn).parameters:
            raise SurgkitError(f"--metric {metric} scores a --checkpoint, not a predictions file", field="--predictions")
        if data is None and getattr(fn, "needs_data", True):
            raise SurgkitError(f"--metric {metric} needs --data", field="--data")
        if goals is not None and "goals" not in inspect.signature(fn).parameters:
            raise SurgkitError(f"--metric {metric} takes no --goals", field="--goals")
        more = {"goals": goals} if goals is not None else {}
        if pd_px is not None:
            from surgkit.metrics.keypoints import parse_thresholds

            parse_thresholds(pd_px)  # a bad list fails before any file is read
        resolve_device(device)  # an unknown or absent device fails before any file is read
        if json_out is not None and str(json_out) != "-":
            from surgkit.core.fileio import check_output

            check_output(json_out, force)  # refuse before the (long) evaluation, not after it
        if plot is not None:
            from surgkit.core.fileio import check_output

            check_output(plot, force)
        result = fn(checkpoint=checkpoint, data=data, split=split, episodes=episode,
                    json_out=json_out, plot=plot, seed=seed, device=device, predictions=predictions,
                    score_threshold=score_threshold, pd_px=pd_px, force=force, **more)
        write_json(result, json_out, force=force)
        check_fail_under(result, bars)
