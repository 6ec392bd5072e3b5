"""The ``surgkit`` command line: thin typer commands over library functions.

Heavy libraries (torch, mujoco, cv2) are imported inside commands, never here,
so ``surgkit --help`` stays fast.
"""
from __future__ import annotations

import importlib
import sys

import typer

from surgkit import __version__
from surgkit.cli import (bench_ingest, bench_video, data_cmds, data_preview, ingest_dvrk, ingest_tables,
                         ingest_video)
from surgkit.cli import bench_images
from surgkit.cli import data_coco
from surgkit.cli._common import run_cli
from surgkit.cli.eval import register as register_eval
from surgkit.models import registry

app = typer.Typer(
    name="surgkit",
    help="Surgical-robot learning toolkit: ingest, synthesise, train, evaluate and simulate.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"surgkit {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    """Surgical-robot learning toolkit."""


GROUPS: dict[str, tuple[typer.Typer, str]] = {
    name: (typer.Typer(no_args_is_help=True), help_) for name, help_ in (
        ("ingest", "Read recordings (GRACE, JIGSAWS, dVRK bags/CSV, images, video) into surgkit HDF5."),
        ("data", "Inspect, validate, split and merge surgkit HDF5 files."),
        ("synth", "Generate synthetic datasets that stand in for the papers' data."),
        ("train", "Train a model from a surgkit HDF5 file."),
        ("sim", "Closed-loop checks in headless MuJoCo."),
        ("bench", "Benchmarks that print ratios against an in-process baseline."),
    )
}


def _mount() -> None:
    """The shared layers' commands, then each registered system's (found by import string)."""
    g = {name: grp for name, (grp, _) in GROUPS.items()}
    g["ingest"].command("grace")(ingest_tables.grace_cmd)
    g["ingest"].command("jigsaws")(ingest_tables.jigsaws_cmd)
    g["ingest"].command("csv")(ingest_tables.csv_cmd)
    g["ingest"].command("dvrk-bag")(ingest_dvrk.dvrk_bag)
    g["ingest"].command("dvrk-csv")(ingest_dvrk.dvrk_csv)
    g["ingest"].command("images")(ingest_dvrk.images)
    g["ingest"].command("video")(ingest_video.ingest_video)
    g["data"].command("info")(data_cmds.info_cmd)
    g["data"].command("validate")(data_cmds.validate_cmd)
    g["data"].command("split")(data_cmds.split_cmd)
    g["data"].command("merge")(data_cmds.merge_cmd)
    g["data"].command("upgrade")(data_cmds.upgrade_cmd)
    g["data"].command("preview")(data_preview.data_preview)
    g["data"].command("export-coco")(data_coco.export_coco_cmd)
    g["data"].command("frames")(importlib.import_module("surgkit.cli.data_frames").data_frames)
    g["bench"].command("ingest")(bench_ingest.ingest_cmd)
    g["bench"].command("video")(bench_video.bench_video_cmd)
    g["bench"].command("images")(bench_images.bench_images_cmd)
    g["root"] = app  # a system may add a top-level command (``surgkit calibrate``)
    for system in registry.systems():
        if system.cli:
            importlib.import_module(system.cli).register(g)
    for name in ("ingest", "data", "synth", "train"):
        app.add_typer(GROUPS[name][0], name=name, help=GROUPS[name][1])
    register_eval(app)
    for name in ("sim", "bench"):
        app.add_typer(GROUPS[name][0], name=name, help=GROUPS[name][1])


_mount()


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point."""
    run_cli(app, argv if argv is not None else sys.argv[1:])
