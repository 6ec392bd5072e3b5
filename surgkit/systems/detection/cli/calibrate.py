"""surgkit calibrate."""
from __future__ import annotations

import json
from pathlib import Path

import typer


def calibrate_cmd(
    json_out: Path = typer.Option(None, "--json-out", help="Write the report as JSON here (default: stdout only)."),
    views: int = typer.Option(25, "--views", help="Chessboard poses to render (>= 3)."),
    seed: int = typer.Option(0, "--seed", help="Random seed of the board poses."),
    pinhole: bool = typer.Option(False, "--pinhole",
                                 help="Fit K only (no distortion coefficients); MuJoCo's camera is an ideal pinhole."),
    save_views: Path = typer.Option(None, "--save-views", help="PNG of up to 12 views with the corners found."),
    force: bool = typer.Option(False, "--force", help="Overwrite the outputs if they exist."),
) -> None:
    """Calibrate the SCARA's camera from rendered 50x50 cm chessboard views (OpenCV) and report K's error."""
    from surgkit.systems.detection.calibrate import calibrate

    report = calibrate(views, seed, json_out, save_views=save_views, distortion=not pinhole, force=force)
    typer.echo(json.dumps(report, indent=2))
