"""Shared CLI plumbing: error handling, progress bars, --fail-under."""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, Iterable, Sequence

import typer

from surgkit.core.errors import MetricBelowBar, SurgkitError
from surgkit.core.jsonio import write_json  # noqa: F401  (the commands' JSON output)
from surgkit.core.progress import console  # noqa: F401


def run_cli(app: typer.Typer, argv: Sequence[str]) -> None:
    """Run the typer app; user errors become one line on stderr and exit code 2."""
    try:
        rv = app(args=list(argv), prog_name="surgkit", standalone_mode=False)
        # standalone_mode=False turns typer.Exit(code) into a return value
        if isinstance(rv, int) and rv != 0:
            sys.exit(rv)
    except SurgkitError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except MetricBelowBar as e:
        print(f"FAIL: {e}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except typer.Abort:
        print("aborted", file=sys.stderr)
        sys.exit(1)
    except Exception as e:
        # Usage errors from click (typer vendors it, so match by shape, not by import).
        # One line, like every other user error: which command, which option, what is wrong.
        if hasattr(e, "format_message") and hasattr(e, "exit_code"):
            ctx = getattr(e, "ctx", None)
            where = getattr(ctx, "command_path", None) or "surgkit"
            print(f"error: {where}: {e.format_message()} (see '{where} --help')", file=sys.stderr)
            sys.exit(int(e.exit_code) or 2)
        raise


def progress(items: Iterable[Any] | None = None, *, total: int | None = None, description: str = "working"):
    """A rich progress bar on stderr that stays silent when stderr is not a TTY."""
    from surgkit.core.progress import track

    return track(items, total=total, description=description)


def parse_fail_under(specs: Sequence[str] | None) -> dict[str, float]:
    """Parse ``--fail-under key=value`` options (``key`` may be dotted, e.g. ``active.within_1mm``)."""
    out: dict[str, float] = {}
    for s in specs or []:
        for part in s.split(","):
            if not part.strip():
                continue
            if "=" not in part:
                raise SurgkitError(f"--fail-under expects METRIC=VALUE, got {part!r}", field="--fail-under")
            k, v = part.split("=", 1)
            try:
                out[k.strip()] = float(v)
            except ValueError:
                raise SurgkitError(f"--fail-under value for {k!r} is not a number: {v!r}", field="--fail-under") from None
    return out


def lookup(result: dict, dotted: str) -> Any:
    cur: Any = result
    for part in dotted.split("."):
        if not isinstance(cur, dict) or part not in cur:
            raise SurgkitError(f"metric {dotted!r} is not in the result (top-level keys: {sorted(result)})",
                               field="--fail-under")
        cur = cur[part]
    return cur


def check_fail_under(result: dict, bars: dict[str, float]) -> list[str]:
    """Return a list of failures; raise MetricBelowBar if any metric is below its bar."""
    fails = []
    for k, bar in bars.items():
        v = float(lookup(result, k))
        if not v >= bar:
            fails.append(f"{k}={v:.4g} < {bar:g}")
    if fails:
        raise MetricBelowBar("; ".join(fails))
    return fails
