"""``surgkit data export-coco``: an image episode's boxes as COCO ground truth JSON."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def export_coco_cmd(
    file: Path = typer.Argument(..., help="A surgkit HDF5 file with an image episode."),
    output: Path = typer.Option(..., "-o", "--output", help="COCO ground-truth JSON to write."),
    episode: Optional[str] = typer.Option(None, "--episode", help="The image episode to export; required when the "
                                                                  "file has several (image ids are per episode)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing output."),
) -> None:
    """Write the boxes as COCO ground truth: image_id = the image's 0-based index in its episode,
    category_id = class index + 1."""
    from surgkit.data.coco import export_coco

    res = export_coco(file, output, episode=episode, force=force)
    typer.echo(f"wrote {res['output']}: episode {res['episode']}, {res['images']} images, "
               f"{res['annotations']} boxes, {res['categories']} categories")
