"""Shared helpers for table readers (GRACE, JIGSAWS, generic CSV).

Every file is parsed once by pandas' C parser; the checks below are vectorised
and only fall back to reading single lines of the file when they have already
found a problem and need to name the exact line in the error message.

Rows are reported two ways in errors: ``line L`` is the 1-based line number in
the file (what an editor shows), ``row R`` the 1-based data row (header and
blank lines excluded).
"""
from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError

WHITESPACE = "whitespace"


def check_input_file(path: str | Path) -> Path:
    """Refuse a missing path, a folder or an empty file with a one-line error."""
    p = Path(path)
    if not p.exists():
        raise SurgkitError("no such file", path=p)
    if p.is_dir():
        raise SurgkitError("is a folder, expected a file", path=p)
    if p.stat().st_size == 0:
        raise SurgkitError("file is empty", path=p)
    return p


def _split_fields(line: str, sep: str) -> list[str]:
    if sep == WHITESPACE:
        return line.split()
    if '"' in line:
        import csv

        return next(csv.reader([line], delimiter=sep))
    return line.split(sep)


def _data_lines(path: Path, header: bool, comment: str | None) -> Iterable[tuple[int, str]]:
    """Yield (1-based line number, text) of the data lines, as pandas counts them."""
    seen_header = not header
    with open(path, "r", encoding="utf-8", errors="replace", newline="") as fh:
        for lineno, raw in enumerate(fh, 1):
            text = raw.rstrip("\r\n")
            if not text.strip() or (comment and text.lstrip().startswith(comment)):
                continue
            if not seen_header:
                seen_header = True
                continue
            yield lineno, text


def line_of_row(path: Path, row: int, *, header: bool, comment: str | None = None) -> tuple[int, str]:
    """Line number and text of 0-based data row ``row`` (error path only: scans the file)."""
    for i, (lineno, text) in enumerate(_data_lines(path, header, comment)):
        if i == row:
            return lineno, text
    return -1, ""


def where(path: Path, row: int, column: str | int | None = None, *, header: bool = True,
          comment: str | None = None) -> str:
    """The ``field`` part of an error: ``line L (row R), column C``."""
    lineno, _ = line_of_row(path, row, header=header, comment=comment)
    loc = f"line {lineno} (row {row + 1})" if lineno > 0 else f"row {row + 1}"
    if column is not None:
        loc += f", column {column!r}" if isinstance(column, str) else f", column {column + 1}"
    return loc


def _last_line(path: Path) -> str:
    """Text of the last non-blank line, reading only the file's tail."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        fh.seek(max(0, size - 65536))
        lines = fh.read().decode("utf-8", errors="replace").splitlines()
    for text in reversed(lines):
        if text.strip():
            return text
    return ""


def _line_count(path: Path) -> int:
    """1-based number of the last non-blank line (error path only)."""
    n = last = 0
    with open(path, "rb") as fh:
        for n, raw in enumerate(fh, 1):
            if raw.strip():
                last = n
    return last


def read_table(path: str | Path, *, sep: str = ",", header: bool = True, n_columns: int | None = None,
               names: Sequence[str] | None = None, comment: str | None = None, dtype=None,
               check_last_row: bool = True):
    """Parse a delimited text table once with pandas' C parser.

    :param sep: a delimiter character, or ``"whitespace"`` for runs of blanks.
    :param header: the first non-blank line holds column names.
    :param n_columns: for headerless files, the exact number of columns expected.
    :param names: column names to use for a headerless file.
    :param check_last_row: refuse a last row with fewer fields than the header
        (a truncated file), which pandas would silently pad with NaN.
    :returns: a ``pandas.DataFrame``.
    """
    import pandas as pd

    p = check_input_file(path)
    # index_col=False: never let a row with one extra field turn column 1 into an index.
    # low_memory=False: tokenise in one pass instead of chunks that are concatenated after.
    kw: dict = dict(engine="c", comment=comment, skip_blank_lines=True, index_col=False, low_memory=False)
    if sep == WHITESPACE:
        kw["sep"] = r"\s+"
    else:
        kw["sep"] = sep
    if header:
        kw["header"] = 0
    else:
        kw["header"] = None
        if names is not None:
            kw["names"] = list(names)
        elif n_columns is not None:
            kw["names"] = list(range(n_columns))
    if dtype is not None:
        kw["dtype"] = dtype
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", pd.errors.ParserWarning)
            df = pd.read_csv(p, **kw)
    except pd.errors.EmptyDataError:
        raise SurgkitError("file is empty (no header or data)", path=p) from None
    except pd.errors.ParserError as e:
        msg = " ".join(str(e).split())
        m = re.search(r"Expected (\d+) fields in line (\d+), saw (\d+)", msg)
        if m:
            raise SurgkitError(f"has {m.group(3)} fields, expected {m.group(1)}",
                               path=p, field=f"line {m.group(2)}") from None
        raise SurgkitError(f"cannot parse as a table: {msg}", path=p) from None
    except UnicodeDecodeError as e:
        raise SurgkitError(f"not a text file ({e.reason} at byte {e.start})", path=p) from None
    except ValueError as e:  # e.g. a dtype the cells cannot be converted to
        raise SurgkitError(f"cannot parse: {' '.join(str(e).split())}", path=p) from None
    if any(issubclass(w.category, pd.errors.ParserWarning) for w in caught):
        # pandas dropped fields beyond the header: find the first over-long line.
        expect = len(df.columns)
        for lineno, text in _data_lines(p, header, comment):
            got = len(_split_fields(text, sep))
            if got != expect:
                raise SurgkitError(f"has {got} fields, expected {expect}", path=p, field=f"line {lineno}")
        raise SurgkitError("rows do not match the header's column count", path=p)
    if len(df) == 0:
        raise SurgkitError("has a header but no data rows", path=p)
    if header:
        df.columns = [str(c).strip() for c in df.columns]
    if check_last_row:
        expect = len(df.columns)
        text = _last_line(p)
        got = len(_split_fields(text, sep))
        if text and got < expect:
            first = next(iter(_data_lines(p, header, comment)), (0, ""))
            if len(_split_fields(first[1], sep)) == got:  # every row is short: wrong layout, not truncation
                raise SurgkitError(f"rows have {got} fields, expected {expect}", path=p,
                                   field=f"line {first[0]}")
            raise SurgkitError(f"last row has {got} of {expect} fields (truncated file?)",
                               path=p, field=f"line {_line_count(p)} (row {len(df)})")
    return df


def require_columns(df, columns: Iterable[str], path: Path) -> None:
    """Refuse a table that lacks any of ``columns`` (naming the first missing ones)."""
    have = set(df.columns)
    missing = [c for c in columns if c not in have]
    if missing:
        more = f" (and {len(missing) - 1} more: {missing[1:4]})" if len(missing) > 1 else ""
        raise SurgkitError(f"missing column{more}; the file has {len(df.columns)} columns",
                           path=path, field=f"column {missing[0]!r}")


def numeric_block(df, columns: Sequence, path: Path, *, allow_nan: bool = False, header: bool = True,
                  comment: str | None = None, sep: str = ",") -> np.ndarray:
    """``df[columns]`` as one (N, C) float64 array, checked cell by cell (vectorised).

    Non-numeric cells are an error naming line, row and column; so are NaNs (empty
    cells) unless ``allow_nan``, and infinities always.  A row with NaNs that is
    shorter than the header is reported as truncated.
    """
    import pandas as pd

    cols = list(columns)
    sub = df if cols == list(df.columns) else df[cols]
    bad_cols = [c for c, t in zip(cols, sub.dtypes) if not (t.kind in "fiub")]
    if bad_cols:
        # Only the offending columns pay for the coercion.
        first: tuple[int, object] | None = None
        for c in bad_cols:
            raw = sub[c]
            try:
                num = pd.to_numeric(raw, errors="coerce")
            except OverflowError:  # an integer beyond float64 in an object column: cell by cell
                num = pd.Series([_float_or_nan(v) for v in raw], index=raw.index)
            bad = num.isna().to_numpy() & raw.notna().to_numpy()
            if bad.any():
                r = int(np.argmax(bad))
                if first is None or r < first[0]:
                    first = (r, c)
        if first is not None:
            r, c = first
            val = str(sub[c].iloc[r])
            raise SurgkitError(f"not a number: {val[:40]!r}", path=path,
                               field=where(path, r, c, header=header, comment=comment))
        sub = sub.apply(lambda col: _to_numeric(col))
    arr = sub.to_numpy(dtype=np.float64, na_value=np.nan)
    finite = np.isfinite(arr)
    if not finite.all():
        nan = np.isnan(arr)
        inf = ~finite & ~nan
        bad = inf | (nan if not allow_nan else False)
        if np.any(bad):
            r, j = np.unravel_index(int(np.argmax(bad.reshape(-1))), bad.shape)
            r, j = int(r), int(j)
            c = cols[j]
            lineno, text = line_of_row(path, r, header=header, comment=comment)
            n_fields = len(_split_fields(text, sep)) if text else -1
            loc = where(path, r, c if isinstance(c, str) else j, header=header, comment=comment)
            if nan[r, j] and 0 <= n_fields < len(df.columns):
                raise SurgkitError(f"row has {n_fields} of {len(df.columns)} fields (truncated?)",
                                   path=path, field=loc)
            if inf[r, j]:
                raise SurgkitError("infinite value", path=path, field=loc)
            n_nan = int(nan.sum())
            raise SurgkitError(f"missing or NaN value ({n_nan} in the file); pass --allow-nan to keep NaNs",
                               path=path, field=loc)
    return arr


def _float_or_nan(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError, OverflowError):
        return float("nan")


def _to_numeric(col):
    import pandas as pd

    try:
        return pd.to_numeric(col, errors="coerce")
    except OverflowError:
        return pd.Series([_float_or_nan(v) for v in col], index=col.index, dtype=np.float64)


def as_label_strings(values):
    """Label cells as stripped strings; whole-number floats (from NaN gaps) print as ints."""
    import pandas as pd

    s = pd.Series(values)
    if s.dtype.kind == "f":
        v = s.to_numpy()
        fin = v[np.isfinite(v)]
        if np.all(fin == np.round(fin)):
            s = s.astype("Int64")
    return s.astype("string").str.strip()


def label_codes(values, names: Sequence[str], path: Path, column: str, *,
                aliases: Mapping[str, str] | None = None, unlabelled: Sequence[str] = (),
                allow_missing: bool = False, header: bool = True, comment: str | None = None) -> np.ndarray:
    """Map a column of label strings to int16 codes (index into ``names``; -1 unlabelled).

    :param aliases: other spellings, e.g. ``{"RN": "NH"}``.
    :param unlabelled: strings that mean "no label" (code -1).
    :param allow_missing: empty cells become -1 instead of an error.
    """
    import pandas as pd

    raw = pd.Series(values)
    if raw.dtype.kind in "OUT" or isinstance(raw.dtype, pd.StringDtype):
        # Fast path: every cell is already exactly one of the names (hash lookup, no string ops).
        fast = pd.Index(list(names)).get_indexer(raw)
        if (fast >= 0).all():
            return fast.astype(np.int16)
    s = as_label_strings(raw)
    if aliases:
        s = s.replace(dict(aliases))
    missing = s.isna().to_numpy() | (s == "").fillna(False).to_numpy()
    unl = s.isin(list(unlabelled)).fillna(False).to_numpy() if unlabelled else np.zeros(len(s), bool)
    codes = pd.Index(list(names), dtype="string").get_indexer(s).astype(np.int16)  # -1 where absent
    unknown = (codes < 0) & ~missing & ~unl
    if unknown.any():
        r = int(np.argmax(unknown))
        raise SurgkitError(f"unknown label {str(s.iloc[r])!r}; expected one of {list(names)}",
                           path=path, field=where(path, r, column, header=header, comment=comment))
    if missing.any() and not allow_missing:
        r = int(np.argmax(missing))
        raise SurgkitError("empty label cell; pass --allow-nan to treat empty labels as unlabelled",
                           path=path, field=where(path, r, column, header=header, comment=comment))
    codes[missing | unl] = -1
    return codes


def check_time(t: np.ndarray, path: Path, column: str, *, header: bool = True, comment: str | None = None) -> None:
    """Time must increase strictly; name the first row where it does not."""
    if len(t) > 1:
        d = np.diff(t)
        bad = ~(d > 0)
        if bad.any():
            r = int(np.argmax(bad)) + 1
            raise SurgkitError(f"time does not increase ({t[r - 1]!r} then {t[r]!r})", path=path,
                               field=where(path, r, column, header=header, comment=comment))


def episode_summary(ep) -> dict:
    """Frames and per-label-stream counts of an episode (for CLI summaries)."""
    counts = {}
    for name, codes in ep.labels.items():
        names = ep.label_names[name]
        bc = np.bincount(codes[codes >= 0], minlength=len(names))
        counts[name] = {n: int(c) for n, c in zip(names, bc)}
        if (codes < 0).any():
            counts[name]["unlabelled"] = int((codes < 0).sum())
    return {"id": ep.id, "frames": ep.n, "label_counts": counts}
