"""surgkit train gesture."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from .train import app
