"""The ``surgkit`` command line: thin typer commands over library functions.

Heavy libraries (torch, mujoco, cv2) are imported inside commands, never here,
so ``surgkit --help`` stays fast.
"""
from __future__ import annotations

import sys

import typer

from .. import __version__
from ._common import run_cli
from .bench import app as bench_app
from .data import app as data_app
from .eval import register as register_eval
from .ingest import app as ingest_app
from .sim import app as sim_app
from .synth import app as synth_app
from .train import app as train_app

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


app.add_typer(ingest_app, name="ingest", help="Read recordings (GRACE, JIGSAWS, dVRK bags/CSV, images, video) into surgkit HDF5.")
app.add_typer(data_app, name="data", help="Inspect, validate, split and merge surgkit HDF5 files.")
app.add_typer(synth_app, name="synth", help="Generate synthetic datasets that stand in for the papers' data.")
app.add_typer(train_app, name="train", help="Train a model from a surgkit HDF5 file.")
register_eval(app)
app.add_typer(sim_app, name="sim", help="Closed-loop checks in headless MuJoCo.")
app.add_typer(bench_app, name="bench", help="Benchmarks that print ratios against an in-process baseline.")


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point."""
    run_cli(app, argv if argv is not None else sys.argv[1:])
