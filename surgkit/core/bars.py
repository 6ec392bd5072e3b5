"""Pass bars read from a TOML manifest (e.g. ``configs/camera/bars.toml``).

The manifest holds one array of inline tables, ``bar``; each names a score in one of the reports
a reproduction writes and the bar it must meet::

    bar = [
      { name = "gru_within_1mm_test", report = "gru_test", score = "within_1mm", op = ">=", value = 0.99 },
    ]

``report`` is a key of the reports the caller passes, ``score`` a dotted key into that report,
``op`` one of ``>=``, ``>``, ``<=``, ``<``, and ``value`` a number. A bar is listed as
``name + op + value`` (``gru_within_1mm_test>=0.99``); a score that is null fails its bar. A
missing or malformed manifest, or a score its report lacks, is one :class:`SurgkitError` line.
"""
from __future__ import annotations

import operator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from surgkit.core.config import load_toml
from surgkit.core.errors import SurgkitError

OPS = {">=": operator.ge, ">": operator.gt, "<=": operator.le, "<": operator.lt}
KEYS = ("name", "report", "score", "op", "value")


@dataclass(frozen=True)
class Bar:
    """One bar: ``report[score] op value``.

    :param name: the score's name in the summary (``op`` and ``value`` are appended).
    :param report: which report holds the score.
    :param score: dotted key into that report (``active.persistence_ratio``).
    :param op: ``>=``, ``>``, ``<=`` or ``<``.
    :param value: the bar.
    """

    name: str
    report: str
    score: str
    op: str
    value: float

    @property
    def label(self) -> str:
        """``name + op + value`` (``gru_rollout_mean_mm_test<=5``)."""
        return f"{self.name}{self.op}{self.value:g}"


def load_bars(path: str | Path) -> list[Bar]:
    """The bars of the manifest ``path``, checked (one-line error naming the file and the bar)."""
    path = Path(path)
    raw = load_toml(path)
    extra = sorted(set(raw) - {"bar"})
    if extra:
        raise SurgkitError("unknown key; a bar manifest holds only the array 'bar'", path=path, field=extra[0])
    items = raw.get("bar")
    if not isinstance(items, list) or not items:
        raise SurgkitError("expected a non-empty array of bars: bar = [{ name = ..., ... }]", path=path, field="bar")
    bars: list[Bar] = []
    for i, it in enumerate(items):
        where = f"bar[{i}]"
        if not isinstance(it, dict):
            raise SurgkitError("expected an inline table { name = ..., report = ..., ... }", path=path, field=where)
        if isinstance(it.get("name"), str):
            where = f"bar {it['name']}"
        unknown = sorted(set(it) - set(KEYS))
        missing = [k for k in KEYS if k not in it]
        if unknown:
            raise SurgkitError(f"unknown key {unknown[0]!r}; a bar has {', '.join(KEYS)}", path=path, field=where)
        if missing:
            raise SurgkitError(f"missing {', '.join(missing)}", path=path, field=where)
        for k in ("name", "report", "score"):
            if not isinstance(it[k], str) or not it[k]:
                raise SurgkitError(f"{k} must be a non-empty string, got {it[k]!r}", path=path, field=where)
        if it["op"] not in OPS:
            raise SurgkitError(f"op must be one of {', '.join(OPS)}, got {it['op']!r}", path=path, field=where)
        v = it["value"]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise SurgkitError(f"value must be a number, got {v!r}", path=path, field=where)
        bars.append(Bar(it["name"], it["report"], it["score"], it["op"], float(v)))
    labels = [b.label for b in bars]
    dup = next((x for x in labels if labels.count(x) > 1), None)
    if dup is not None:
        raise SurgkitError("listed twice", path=path, field=f"bar {dup}")
    return bars


def lookup(report: Mapping[str, Any], dotted: str) -> tuple[bool, Any]:
    """``(found, value)`` of the dotted key ``dotted`` (``latency_ms.total_cpu_ms``) in a report."""
    node: Any = report
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return False, None
        node = node[part]
    return True, node


def check_bars(bars: list[Bar], reports: Mapping[str, Mapping[str, Any]], *,
               manifest: str | Path | None = None) -> dict[str, bool]:
    """``label -> met`` for every bar, in the manifest's order.

    :param bars: from :func:`load_bars`.
    :param reports: report name -> its parsed JSON.
    :param manifest: the manifest's path, for the error messages.
    """
    met: dict[str, bool] = {}
    for b in bars:
        if b.report not in reports:
            raise SurgkitError(f"no report {b.report!r}; the reports are {', '.join(reports)}", path=manifest,
                               field=f"bar {b.name}")
        found, v = lookup(reports[b.report], b.score)
        if not found:
            raise SurgkitError(f"report {b.report!r} has no score {b.score!r}", path=manifest, field=f"bar {b.name}")
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise SurgkitError(f"score {b.score!r} of report {b.report!r} is not a number: {v!r}", path=manifest,
                               field=f"bar {b.name}")
        met[b.label] = v is not None and bool(OPS[b.op](v, b.value))
    return met
