"""surgkit ingest dvrk-bag / dvrk-csv / images."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from .ingest import app
