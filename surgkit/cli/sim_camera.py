"""surgkit sim camera."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from .sim import app
