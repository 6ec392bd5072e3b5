"""`surgkit bench` commands."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

app = typer.Typer(no_args_is_help=True)

# Commands live in one module per system; importing them registers them on `app`.
from . import bench_ingest, bench_latency, bench_video  # noqa: E402,F401
