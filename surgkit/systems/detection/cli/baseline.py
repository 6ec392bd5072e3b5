"""surgkit bench mean-box."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer


def mean_box_cmd(
    data: Path = typer.Option(..., "--data", "-d", help="surgkit HDF5 file with boxes and image splits (data split --by image)."),
    out: Path = typer.Option(..., "--out", "-o", help="COCO results JSON to write (score it with eval --metric map --predictions)."),
    train_split: str = typer.Option("train", "--train-split", help="Image split whose boxes give the mean relative box."),
    split: str = typer.Option("test", "--split", help="Image split to predict on."),
    episode: Optional[str] = typer.Option(None, "--episode", help="The image episode, when the splits cover several."),
    force: bool = typer.Option(False, "--force", help="Overwrite --out if it exists."),
) -> None:
    """Write the mean-box baseline: one box per image at the training images' mean relative box."""
    from surgkit.core.fileio import write_text_atomic
    from surgkit.systems.detection.baseline import mean_box_results

    rec = mean_box_results(data, train_split, split, episode)
    write_text_atomic(out, json.dumps(rec.pop("results")) + "\n", force=force)
    typer.echo(json.dumps(rec, indent=2))
