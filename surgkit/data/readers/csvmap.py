"""Any CSV -> surgkit episodes, driven by a TOML map (schema in docs/INGEST.md).

A map names the streams to build from columns (with the unit the columns are in,
converted to SI), the time axis (a column times a scale, or a fixed rate), label
columns (with a fixed name list or names discovered across all the files) and
episode attributes.  Every file becomes one episode.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data.format import Episode, FileWriter, check_unique_ids
from surgkit.data.readers._tables import (WHITESPACE, as_label_strings, check_input_file, check_time, episode_summary, label_codes, numeric_block,
                      read_table, require_columns, where)
from surgkit.data.readers.grace import expand_inputs

# unit -> (factor to SI, SI unit)
UNITS: dict[str, tuple[float, str]] = {
    "m": (1.0, "m"), "cm": (1e-2, "m"), "mm": (1e-3, "m"), "um": (1e-6, "m"),
    "rad": (1.0, "rad"), "deg": (math.pi / 180.0, "rad"),
    "s": (1.0, "s"), "ms": (1e-3, "s"), "us": (1e-6, "s"), "ns": (1e-9, "s"),
    "m/s": (1.0, "m/s"), "cm/s": (1e-2, "m/s"), "mm/s": (1e-3, "m/s"),
    "rad/s": (1.0, "rad/s"), "deg/s": (math.pi / 180.0, "rad/s"),
    "m/s^2": (1.0, "m/s^2"), "mm/s^2": (1e-3, "m/s^2"),
    "N": (1.0, "N"), "N*m": (1.0, "N*m"), "Nm": (1.0, "N*m"), "N.m": (1.0, "N*m"), "Nmm": (1e-3, "N*m"),
    "1": (1.0, "1"), "": (1.0, "1"), "px": (1.0, "px"),
}
# stream-name suffix -> the SI unit the name promises
SUFFIX_UNITS = {"_m": "m", "_mps": "m/s", "_rad": "rad", "_radps": "rad/s", "_s": "s", "_px": "px"}

TOP_KEYS = {"read", "time", "episode", "streams", "labels"}
READ_KEYS = {"sep", "header", "comment"}
TIME_KEYS = {"column", "scale", "unit", "rate_hz", "zero"}
EPISODE_KEYS = {"id", "frame", "name_pattern", "attrs"}
STREAM_KEYS = {"column", "columns", "unit", "scale", "si_unit", "names"}
LABEL_KEYS = {"column", "names", "unlabelled", "aliases", "values"}


@dataclass
class StreamSpec:
    name: str
    columns: list
    factor: float
    unit: str
    names: list[str]
    one_d: bool


@dataclass
class LabelSpec:
    name: str
    column: Any
    names: list[str] | None
    unlabelled: list[str] = field(default_factory=list)
    aliases: dict[str, str] = field(default_factory=dict)
    codes: bool = False


@dataclass
class CsvMap:
    """A parsed, checked TOML map."""

    path: Path
    sep: str = ","
    header: bool = True
    comment: str | None = None
    time_column: Any = None
    time_scale: float = 1.0
    time_zero: bool = True
    rate_hz: float | None = None
    episode_id: str = "{stem}"
    frame: str = "unknown"
    name_pattern: str | None = None
    attrs: dict[str, Any] = field(default_factory=dict)
    streams: list[StreamSpec] = field(default_factory=list)
    labels: list[LabelSpec] = field(default_factory=list)


def _check_keys(table: Any, allowed: set[str], path: Path, where_: str) -> dict:
    if not isinstance(table, dict):
        raise SurgkitError(f"expected a table, got {type(table).__name__}", path=path, field=where_)
    extra = sorted(set(table) - allowed)
    if extra:
        raise SurgkitError(f"unknown key {extra[0]!r}; allowed: {sorted(allowed)}", path=path,
                           field=f"{where_}.{extra[0]}" if where_ else extra[0])
    return table


def _column_ref(v: Any, path: Path, where_: str) -> Any:
    if isinstance(v, bool) or not isinstance(v, (str, int)):
        raise SurgkitError(f"a column is a name or a 1-based number, got {v!r}", path=path, field=where_)
    if isinstance(v, int) and v < 1:
        raise SurgkitError(f"column numbers start at 1, got {v}", path=path, field=where_)
    return v


def _unit(unit: Any, scale: Any, si_unit: Any, path: Path, where_: str) -> tuple[float, str]:
    if scale is not None:
        if not isinstance(scale, (int, float)) or isinstance(scale, bool):
            raise SurgkitError(f"scale must be a number, got {scale!r}", path=path, field=f"{where_}.scale")
        if si_unit is None:
            raise SurgkitError("with `scale`, also give `si_unit` (the unit after scaling)", path=path,
                               field=f"{where_}.si_unit")
        return float(scale), str(si_unit)
    if unit is None:
        raise SurgkitError(f"missing `unit` (one of {sorted(k for k in UNITS if k)})", path=path,
                           field=f"{where_}.unit")
    if str(unit) not in UNITS:
        raise SurgkitError(f"unknown unit {unit!r}; use one of {sorted(k for k in UNITS if k)}, or give "
                           "`scale` and `si_unit`", path=path, field=f"{where_}.unit")
    return UNITS[str(unit)]


def load_map(path: str | Path) -> CsvMap:
    """Read and check a TOML map; every mistake names the map file and the key."""
    import tomllib

    p = check_input_file(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise SurgkitError(f"not valid TOML: {e}", path=p) from None
    except UnicodeDecodeError:
        raise SurgkitError("not a UTF-8 text file", path=p) from None
    _check_keys(raw, TOP_KEYS, p, "")
    m = CsvMap(path=p)

    rd = _check_keys(raw.get("read", {}), READ_KEYS, p, "read")
    m.sep = str(rd.get("sep", ","))
    if m.sep != WHITESPACE and len(m.sep) != 1:
        raise SurgkitError(f"sep must be one character or \"whitespace\", got {m.sep!r}", path=p, field="read.sep")
    m.header = bool(rd.get("header", True))
    m.comment = rd.get("comment")

    tm = _check_keys(raw.get("time", {}), TIME_KEYS, p, "time")
    if ("column" in tm) == ("rate_hz" in tm):
        raise SurgkitError("give exactly one of `column` (with `scale` or `unit`) or `rate_hz`", path=p, field="time")
    if "column" in tm:
        m.time_column = _column_ref(tm["column"], p, "time.column")
        if "scale" in tm and "unit" in tm:
            raise SurgkitError("give `scale` (seconds per unit) or `unit`, not both", path=p, field="time")
        if "unit" in tm:
            f, si = _unit(tm["unit"], None, None, p, "time")
            if si != "s":
                raise SurgkitError(f"time unit must be a time, got {tm['unit']!r}", path=p, field="time.unit")
            m.time_scale = f
        else:
            sc = tm.get("scale", 1.0)
            if isinstance(sc, bool) or not isinstance(sc, (int, float)):
                raise SurgkitError(f"scale must be a number, got {sc!r}", path=p, field="time.scale")
            m.time_scale = float(sc)
        if not m.time_scale > 0:
            raise SurgkitError("scale must be positive", path=p, field="time.scale")
        m.time_zero = bool(tm.get("zero", True))
    else:
        r = tm["rate_hz"]
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not r > 0:
            raise SurgkitError(f"rate_hz must be a positive number, got {r!r}", path=p, field="time.rate_hz")
        m.rate_hz = float(r)

    ep = _check_keys(raw.get("episode", {}), EPISODE_KEYS, p, "episode")
    m.episode_id = str(ep.get("id", "{stem}"))
    m.frame = str(ep.get("frame", "unknown"))
    m.name_pattern = ep.get("name_pattern")
    if m.name_pattern is not None:
        if not isinstance(m.name_pattern, str):
            raise SurgkitError(f"a regular expression is a string, got {m.name_pattern!r}", path=p,
                               field="episode.name_pattern")
        try:
            re.compile(m.name_pattern)
        except re.error as e:
            raise SurgkitError(f"not a valid regular expression: {e}", path=p, field="episode.name_pattern") from None
    attrs = ep.get("attrs", {})
    if not isinstance(attrs, dict):
        raise SurgkitError("expected a table of attributes", path=p, field="episode.attrs")
    if "" in attrs:  # HDF5 has no attribute without a name
        raise SurgkitError("an attribute needs a name", path=p, field="episode.attrs")
    m.attrs = dict(attrs)

    streams = raw.get("streams", {})
    if not isinstance(streams, dict) or not streams:
        raise SurgkitError("the map needs at least one [streams.<name>] table", path=p, field="streams")
    for name, spec in streams.items():
        w = f"streams.{name}"
        _check_keys(spec, STREAM_KEYS, p, w)
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
            raise SurgkitError("stream names use letters, digits and _ . -", path=p, field=w)
        if ("column" in spec) == ("columns" in spec):
            raise SurgkitError("give exactly one of `column` or `columns`", path=p, field=w)
        one_d = "column" in spec
        cols = [spec["column"]] if one_d else spec["columns"]
        if not isinstance(cols, list) or not cols:
            raise SurgkitError("`columns` must be a non-empty list", path=p, field=f"{w}.columns")
        cols = [_column_ref(c, p, f"{w}.columns") for c in cols]
        factor, unit = _unit(spec.get("unit"), spec.get("scale"), spec.get("si_unit"), p, w)
        for suffix, want in SUFFIX_UNITS.items():
            if name.endswith(suffix) and unit != want:
                raise SurgkitError(f"the name ends in {suffix} (so {want}) but the unit converts to {unit}",
                                   path=p, field=f"{w}.unit")
        names = spec.get("names", [str(c) for c in cols])
        if not isinstance(names, list) or len(names) != len(cols):
            raise SurgkitError(f"`names` must list one name per column ({len(cols)})", path=p, field=f"{w}.names")
        m.streams.append(StreamSpec(name, cols, factor, unit, [str(n) for n in names], one_d))

    labels = raw.get("labels", {})
    if not isinstance(labels, dict):
        raise SurgkitError("expected [labels.<name>] tables", path=p, field="labels")
    for name, spec in labels.items():
        w = f"labels.{name}"
        _check_keys(spec, LABEL_KEYS, p, w)
        if "column" not in spec:
            raise SurgkitError("missing `column`", path=p, field=f"{w}.column")
        names = spec.get("names")
        if names is not None and (not isinstance(names, list) or not names or len(set(map(str, names))) != len(names)):
            raise SurgkitError("`names` must be a non-empty list of distinct names", path=p, field=f"{w}.names")
        values = spec.get("values", "names")
        if values not in ("names", "codes"):
            raise SurgkitError(f"`values` is \"names\" or \"codes\", got {values!r}", path=p, field=f"{w}.values")
        if values == "codes" and names is None:
            raise SurgkitError("with values = \"codes\", give `names` (code i is names[i])", path=p, field=f"{w}.names")
        aliases = spec.get("aliases", {})
        if not isinstance(aliases, dict):
            raise SurgkitError("`aliases` must be a table like { RN = \"NH\" }", path=p, field=f"{w}.aliases")
        unl = spec.get("unlabelled", [])
        if not isinstance(unl, list):
            raise SurgkitError("`unlabelled` must be a list of strings", path=p, field=f"{w}.unlabelled")
        m.labels.append(LabelSpec(name, _column_ref(spec["column"], p, f"{w}.column"),
                                  [str(n) for n in names] if names is not None else None,
                                  [str(u) for u in unl], {str(k): str(v) for k, v in aliases.items()},
                                  values == "codes"))
    return m


def _resolve(df, ref: Any, m: CsvMap, path: Path) -> Any:
    """A map column reference -> the DataFrame column key."""
    if isinstance(ref, int):
        if ref > len(df.columns):
            raise SurgkitError(f"the file has {len(df.columns)} columns", path=path, field=f"column {ref}")
        return df.columns[ref - 1]
    if not m.header:
        raise SurgkitError(f"the map sets header = false, so refer to columns by number, not {ref!r}",
                           path=m.path, field="read.header")
    require_columns(df, [ref], path)
    return ref


def _episode_attrs(m: CsvMap, path: Path) -> tuple[str, dict]:
    stem = path.stem
    groups: dict[str, str] = {}
    if m.name_pattern:
        mt = re.fullmatch(m.name_pattern, stem)
        if mt is None:
            raise SurgkitError(f"file name {stem!r} does not match name_pattern {m.name_pattern!r}",
                               path=path, field="episode.name_pattern")
        groups = {k: v for k, v in mt.groupdict().items() if v is not None}
    fill = {"stem": stem, **groups}
    try:
        eid = m.episode_id.format(**fill)
        attrs = {k: (v.format(**fill) if isinstance(v, str) else v) for k, v in m.attrs.items()}
    except (KeyError, IndexError, ValueError) as e:
        raise SurgkitError(f"cannot fill {{...}} placeholder {e}; known: {sorted(fill)}", path=m.path,
                           field="episode") from None
    for k in ("user", "trial"):
        if k in groups and k not in attrs:
            attrs[k] = groups[k]
    attrs.setdefault("user", "unknown")
    attrs.setdefault("trial", stem)
    return eid, attrs


def read_csv_episode(path: Path, m: CsvMap, *, allow_nan: bool = False,
                     label_names: dict[str, list[str]] | None = None) -> Episode:
    """Parse one file with map ``m`` into an Episode.

    Label streams whose names are neither in the map nor in ``label_names`` are left
    in ``attrs["_pending_labels"]`` as raw columns, for :func:`ingest_csv` to code
    once the names of every file are known.
    """
    df = read_table(path, sep=m.sep, header=m.header, comment=m.comment)
    hdr = m.header
    streams, sattrs = {}, {}
    for s in m.streams:
        keys = [_resolve(df, c, m, path) for c in s.columns]
        a = numeric_block(df, keys, path, allow_nan=allow_nan, header=hdr, comment=m.comment, sep=m.sep) * s.factor
        streams[s.name] = a[:, 0].copy() if s.one_d else a
        sattrs[s.name] = {"unit": s.unit, "columns": s.names, "source_columns": [str(k) for k in keys]}
    n = len(df)
    if m.time_column is not None:
        key = _resolve(df, m.time_column, m, path)
        # Integer stamps (e.g. ROS ns) lose precision as float64, so subtract the first in integers.
        raw = df[key].to_numpy()
        tv = numeric_block(df, [key], path, header=hdr, comment=m.comment, sep=m.sep)[:, 0]
        if raw.dtype.kind in "iu" and m.time_zero:
            t = (raw - raw[0]).astype(np.float64) * m.time_scale
        else:
            t = (tv - (tv[0] if m.time_zero else 0.0)) * m.time_scale
        check_time(t, path, str(key), header=hdr, comment=m.comment)
        rate = float(round(1.0 / float(np.median(np.diff(t))), 6)) if n > 1 else float("nan")
    else:
        t = np.arange(n, dtype=np.float64) / m.rate_hz
        rate = m.rate_hz
    eid, attrs = _episode_attrs(m, path)
    attrs = {"source_file": path.name, "rate_hz": rate, "frame": m.frame, **attrs}
    ep = Episode(id=eid, time_s=t, streams=streams, stream_attrs=sattrs, attrs=attrs)
    pending: dict[str, Any] = {}
    for lab in m.labels:
        key = _resolve(df, lab.column, m, path)
        names = lab.names if lab.names is not None else (label_names or {}).get(lab.name)
        if names is None:  # names are discovered across all files before coding
            pending[lab.name] = df[key]
            continue
        ep.labels[lab.name] = _codes(df[key], lab, names, path, str(key), m, allow_nan)
        ep.label_names[lab.name] = list(names)
    if pending:
        ep.attrs["_pending_labels"] = pending  # removed by ingest_csv before writing
    return ep


def _codes(col, lab: LabelSpec, names: Sequence[str], path: Path, key: str, m: CsvMap, allow_nan: bool) -> np.ndarray:
    import pandas as pd

    if not lab.codes:
        return label_codes(col, names, path, key, aliases=lab.aliases, unlabelled=lab.unlabelled,
                           allow_missing=allow_nan, header=m.header, comment=m.comment)
    v = pd.to_numeric(col, errors="coerce").to_numpy(dtype=np.float64)
    bad_text = np.isnan(v) & col.notna().to_numpy()
    missing = np.isnan(v) & ~bad_text
    ok = ~bad_text & (missing | ((v == np.round(v)) & (v >= -1) & (v < len(names))))
    if not ok.all():
        r = int(np.argmax(~ok))
        raise SurgkitError(f"label code {str(col.iloc[r])!r} is not -1 or 0..{len(names) - 1}", path=path,
                           field=where(path, r, key, header=m.header, comment=m.comment))
    if missing.any() and not allow_nan:
        r = int(np.argmax(missing))
        raise SurgkitError("empty label cell; pass --allow-nan to treat empty labels as unlabelled", path=path,
                           field=where(path, r, key, header=m.header, comment=m.comment))
    return np.where(missing, -1, v).astype(np.int16)


def _discover(lab: LabelSpec, cols: Sequence) -> list[str]:
    seen: set[str] = set()
    for c in cols:
        s = as_label_strings(c)
        if lab.aliases:
            s = s.replace(lab.aliases)
        seen.update(str(v) for v in s.dropna().unique() if str(v) != "")
    return sorted(seen - set(lab.unlabelled))


def ingest_csv(paths: Sequence[str | Path], map_path: str | Path, out: str | Path, *, force: bool = False,
               allow_nan: bool = False, compression_level: int = 0) -> dict:
    """Ingest CSV files with a TOML map into one surgkit file (one episode per file).

    Label names not fixed in the map are discovered across all files first (sorted),
    so every episode shares one code table.  ``compression_level`` 0 (default) stores
    the streams uncompressed; 1-9 gzip them.
    """
    from surgkit.core.progress import track

    m = load_map(map_path)
    files = expand_inputs(paths)
    episodes = [read_csv_episode(check_input_file(f), m, allow_nan=allow_nan) for f in track(files, description="CSV")]
    discovered: dict[str, list[str]] = {}
    for lab in m.labels:
        if lab.names is not None:
            continue
        discovered[lab.name] = _discover(lab, [ep.attrs["_pending_labels"][lab.name] for ep in episodes])
        for ep, f in zip(episodes, files):
            col = ep.attrs["_pending_labels"][lab.name]
            ep.labels[lab.name] = _codes(col, lab, discovered[lab.name], f, str(col.name), m, allow_nan)
            ep.label_names[lab.name] = discovered[lab.name]
    for ep in episodes:
        ep.attrs.pop("_pending_labels", None)
    check_unique_ids(episodes, files, hint="set episode.id in the map")
    with FileWriter(out, "csv", force=force, compression_level=compression_level,
                    attrs={"csv_map": m.path.name}) as w:
        for ep in episodes:
            w.add_episode(ep)
    return {"out": str(out), "episodes": [episode_summary(ep) for ep in episodes],
            "label_names": {k: v for k, v in discovered.items()}}
