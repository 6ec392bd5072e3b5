"""User-facing errors.

A :class:`SurgkitError` is a mistake the user can act on (bad input file, unknown
model name, corrupt checkpoint...).  The CLI turns it into one line on stderr and
exit code 2, with no traceback.  Library code raises it; it never prints.
"""
from __future__ import annotations

from pathlib import Path


class SurgkitError(Exception):
    """An error caused by user input. ``str(err)`` is the one-line message."""

    exit_code = 2

    def __init__(self, message: str, *, path: str | Path | None = None, field: str | None = None):
        parts = []
        if path is not None:
            parts.append(str(path))
        if field is not None:
            parts.append(str(field))
        # Keep it to one line whatever the caller passed: a field named after a user's key or a
        # file name may hold a line break too.
        prefix = " ".join(": ".join(parts).splitlines())
        message = " ".join(str(message).split())
        super().__init__(f"{prefix}: {message}" if prefix else message)
        self.path = path
        self.field = field


class MetricBelowBar(Exception):
    """Raised when ``--fail-under`` finds a metric below its bar (exit code 1)."""

    exit_code = 1
