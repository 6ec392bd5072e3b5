"""surgkit data preview."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer



def data_preview(
    file: Path = typer.Argument(..., help="surgkit HDF5 file."),
    episode: str = typer.Option(..., "--episode", help="Episode id to show."),
    out: Path = typer.Option(..., "-o", "--out", help="Output: .png for a still, .mp4 for a clip."),
    frame: Optional[int] = typer.Option(None, "--frame", help="Still: the frame to show (default: the middle). "
                                                              "Clip: the first frame (default 0). Video frames, or "
                                                              "kinematics rows when there is no video."),
    seconds: Optional[float] = typer.Option(None, "--seconds", help="Clip length in seconds (default: to the end)."),
    camera: Optional[str] = typer.Option(None, "--camera", help="Camera to show (default: left, else the first one)."),
    count: int = typer.Option(48, "--count", min=1, help="Still images (an image folder or render set): how many go on the contact sheet, from --frame (default 0) on."),
    cols: int = typer.Option(8, "--cols", min=1, help="Still images: thumbnails per row of the contact sheet."),
    force: bool = typer.Option(False, "--force", help="Overwrite the output if it exists."),
) -> None:
    """Render an episode's video (or a synthetic view) with labels, a tool-tip plot and the time; for an
    episode of still images, a contact sheet (PNG) with its boxes and keypoints drawn."""
    from surgkit.data.contact_sheet import contact_sheet, is_still_camera
    from surgkit.data.preview import render_preview

    if is_still_camera(file, episode, camera):
        s = contact_sheet(file, episode, out, camera=camera, first=frame or 0, count=count, cols=cols, force=force)
        typer.echo(f"{s['out']}: contact sheet of {s['images']} image(s) from {s['first']} of {episode} "
                   f"({s['camera']}; {s['boxes']} boxes, {s['keypoints']} keypoints)")
        return

    s = render_preview(file, episode, out, frame=frame, seconds=seconds, camera=camera, force=force)
    typer.echo(f"{s['out']}: {s['frames']} frame(s) from {s['first_frame']} of {episode} "
               f"({s['camera']}, {s['size_wh'][0]}x{s['size_wh'][1]}, {s['fps']:g} fps; "
               f"labels {', '.join(s['labels']) or 'none'}; tips {', '.join(s['tips']) or 'none'})")
