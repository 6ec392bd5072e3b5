"""Progress bars: rich on stderr when it is a terminal, silent otherwise."""
from __future__ import annotations

import sys
from typing import Any, Iterable, Iterator


def enabled() -> bool:
    return sys.stderr.isatty()


def track(items: Iterable[Any] | None = None, *, total: int | None = None,
          description: str = "working") -> Iterator[Any]:
    """Iterate ``items`` with a progress bar on stderr (no output when stderr is not a TTY)."""
    if items is None:
        items = range(total or 0)
    if not enabled():
        yield from items
        return
    from rich.console import Console
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                               TimeElapsedColumn, TimeRemainingColumn)

    if total is None:
        try:
            total = len(items)  # type: ignore[arg-type]
        except TypeError:
            total = None
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=Console(stderr=True),
                  transient=False) as p:
        task = p.add_task(description, total=total)
        for it in items:
            yield it
            p.advance(task)


class Bar:
    """A manual progress bar (``update(n)``) for loops that are not simple iterables."""

    def __init__(self, total: int | None, description: str = "working"):
        self._p = None
        if enabled():
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                       TimeElapsedColumn, TimeRemainingColumn)
            self._p = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                               TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                               console=Console(stderr=True))
            self._p.start()
            self._task = self._p.add_task(description, total=total, info="")

    def update(self, n: int = 1, info: str | None = None) -> None:
        if self._p is not None:
            kw = {"info": info} if info is not None else {}
            self._p.update(self._task, advance=n, **kw)

    def close(self) -> None:
        if self._p is not None:
            self._p.stop()
            self._p = None

    def __enter__(self) -> "Bar":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def console():
    """A rich console on stderr (progress and chatter never pollute stdout/JSON)."""
    from rich.console import Console

    return Console(stderr=True)
