"""surgkit bench latency."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from .bench import app
