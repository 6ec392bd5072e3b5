"""surgkit data info / validate / split / merge."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from .data import app
