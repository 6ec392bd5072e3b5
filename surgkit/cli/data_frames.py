"""surgkit data frames."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer



def data_frames(
    file: Path = typer.Argument(..., help="A surgkit HDF5 file."),
    episode: str = typer.Option(..., "--episode", help="Episode id."),
    camera: Optional[str] = typer.Option(None, "--camera", help="Camera name (default: the first one stored)."),
    index: str = typer.Option(..., "--index", help="Frames to write, counted in the camera's decode order: "
                                                   "'0,10,99', ranges 'start:stop[:step]', negative from the end."),
    output: Path = typer.Option(..., "-o", "--output", help="Folder for the PNGs, named by index (000777.png)."),
    force: bool = typer.Option(False, "--force", help="Overwrite PNGs that already exist."),
    json_out: Optional[Path] = typer.Option(None, "--json-out", help="Write the list of written files as JSON ('-' for stdout)."),
) -> None:
    """Write decoded frames of one camera as lossless PNG (RGB, no overlay), e.g. to compare with another decoder."""
    from surgkit.data.frames import export_frames
    from surgkit.cli._common import write_json

    r = export_frames(file, episode, index, output, camera=camera, force=force)
    if json_out is not None:
        write_json(r, json_out, force=True)
    if json_out is None or str(json_out) != "-":
        typer.echo(f"{output}: {len(r['written'])} PNG frames of {r['episode']}/{r['camera']} ({r['kind']})")
