"""Mutations for the reader fuzzer (:mod:`fuzzing.fuzz`), drawn from hypothesis strategies.

Each function takes hypothesis' interactive ``data`` object (``st.data()``) and a valid value
(bytes, a table of cells, a JSON document, an XML tree) and returns a mutated copy, so one
fuzz input starts from a small valid file and then breaks it the ways real files break:
truncation, flipped and inserted bytes, cells replaced by text, NaN, infinities, huge or
negative numbers, dropped / duplicated / reordered columns and rows, other text encodings,
JSON values of the wrong type and XML with missing, repeated or hostile parts.
"""
from __future__ import annotations

import math
from typing import Any

from hypothesis import strategies as st

# cells that have broken readers elsewhere: empty, non-finite, out of range, separators, quotes,
# control characters, a BOM, non-ASCII, long text
TOKENS = ["", " ", "nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e309", "-1e309", "1e308", "-1e308",
          "-1", "0", "-0", "1e-320", "5e-324", "99999999999999999999999", "-9223372036854775809",
          "9223372036854775807", "18446744073709551616", "0x1F", "1,5", "1.2.3", "+", "-", ".", "e5",
          "\t", '"', '""', '"a', "'", ",", ";", "\n", "\r", "\r\n", "\x00", "\x1b[31m", "é", "\ufeff",
          "\u2028", "💉", "G99", "G1", "NH", "ST", "TB", "user1_1", "true", "null", "[", "{", "<", "&lt;",
          "]]>", "%s%n", "{stem}", "{0}", "{x!r:>{y}}", "../../etc/passwd", "a" * 300, "9" * 400]

ENCODINGS = ["utf-8-sig", "utf-16", "latin-1", "cp1252", "utf-32"]


def token(data) -> str:
    """One hostile or odd text value."""
    kind = data.draw(st.integers(0, 4), label="token kind")
    if kind == 0:
        return data.draw(st.text(max_size=24), label="text")
    if kind == 1:
        return repr(data.draw(st.floats(allow_nan=True, allow_infinity=True), label="float"))
    if kind == 2:
        return str(data.draw(st.integers(-2 ** 70, 2 ** 70), label="int"))
    return data.draw(st.sampled_from(TOKENS), label="token")


def number(data) -> Any:
    """A number for a numeric field: finite, NaN, infinite, huge, tiny, negative, or an int."""
    return data.draw(st.one_of(
        st.floats(allow_nan=True, allow_infinity=True),
        st.integers(-2 ** 70, 2 ** 70),
        st.sampled_from([0, -1, 1, 0.5, -0.0, 1e-300, 1e300, math.nan, math.inf, -math.inf, 2 ** 31, 2 ** 63])),
        label="number")


def encode(data, text: str) -> bytes:
    """``text`` in UTF-8, or one time in ten in another encoding."""
    if data.draw(st.integers(0, 9), label="other encoding") != 0:
        return text.encode("utf-8", errors="surrogatepass")
    return text.encode(data.draw(st.sampled_from(ENCODINGS), label="encoding"), errors="replace")


def mutate_bytes(data, b: bytes, max_ops: int = 4) -> bytes:
    """Up to ``max_ops`` byte edits: truncate, flip a bit, overwrite, insert, delete, duplicate a range."""
    b = bytearray(b)
    for _ in range(data.draw(st.integers(0, max_ops), label="byte ops")):
        op = data.draw(st.sampled_from(["truncate", "flip", "set", "insert", "delete", "dup", "zero"]), label="op")
        n = len(b)
        pos = data.draw(st.integers(0, n), label="pos")
        if op == "truncate":
            del b[pos:]
        elif op == "flip" and n:
            i = min(pos, n - 1)
            b[i] ^= 1 << data.draw(st.integers(0, 7), label="bit")
        elif op == "set" and n:
            i = min(pos, n - 1)
            b[i] = data.draw(st.sampled_from([0, 0xFF, 0x7F, 0x80, 0x0A, 0x2C, 0x22]), label="byte")
        elif op == "insert":
            b[pos:pos] = data.draw(st.binary(min_size=1, max_size=16), label="inserted")
        elif op == "delete":
            del b[pos:pos + data.draw(st.integers(1, 64), label="len")]
        elif op == "dup":
            k = data.draw(st.integers(1, 64), label="len")
            b[pos:pos] = b[pos:pos + k]
        elif op == "zero":
            k = data.draw(st.integers(1, 64), label="len")
            b[pos:pos + k] = bytes(len(b[pos:pos + k]))
    return bytes(b)


def maybe_raw(data, valid: bytes, byte_ops: int = 3) -> bytes:
    """Mostly ``valid`` with byte edits; sometimes raw random bytes or an empty file."""
    kind = data.draw(st.integers(0, 29), label="raw kind")
    if kind == 0:
        return data.draw(st.binary(max_size=4096), label="raw bytes")
    if kind == 1:
        return b""
    if kind == 2:  # a valid head and a random tail (a file cut during a copy, then overwritten)
        cut = data.draw(st.integers(0, len(valid)), label="cut")
        return valid[:cut] + data.draw(st.binary(max_size=512), label="tail")
    return mutate_bytes(data, valid, byte_ops) if kind < 10 else valid


# ------------------------------------------------------------------------------------ tables

def mutate_table(data, rows: list[list[str]], max_ops: int = 3) -> list[list[str]]:
    """Cell and shape edits on a table (row 0 is the header when the format has one)."""
    rows = [list(r) for r in rows]
    for _ in range(data.draw(st.integers(0, max_ops), label="table ops")):
        op = data.draw(st.sampled_from(["cell", "cell", "cell", "drop_col", "dup_col", "swap_cols", "drop_row",
                                        "dup_row", "swap_rows", "short_row", "long_row", "header_only",
                                        "rename"]), label="table op")
        if not rows:
            break
        r = data.draw(st.integers(0, len(rows) - 1), label="row")
        width = max(len(x) for x in rows) or 1
        c = data.draw(st.integers(0, width - 1), label="col")
        if op == "cell" and c < len(rows[r]):
            rows[r][c] = token(data)
        elif op == "drop_col":
            rows = [x[:c] + x[c + 1:] for x in rows]
        elif op == "dup_col":
            rows = [x[:c + 1] + x[c:] for x in rows]
        elif op == "swap_cols":
            d = data.draw(st.integers(0, width - 1), label="col2")
            for x in rows:
                if c < len(x) and d < len(x):
                    x[c], x[d] = x[d], x[c]
        elif op == "drop_row":
            del rows[r]
        elif op == "dup_row":
            rows.insert(r, list(rows[r]))
        elif op == "swap_rows":
            s = data.draw(st.integers(0, len(rows) - 1), label="row2")
            rows[r], rows[s] = rows[s], rows[r]
        elif op == "short_row":
            rows[r] = rows[r][:c]
        elif op == "long_row":
            rows[r] = rows[r] + [token(data)]
        elif op == "header_only":
            rows = rows[:1]
        elif op == "rename" and rows[0]:
            rows[0][min(c, len(rows[0]) - 1)] = token(data)
    return rows


def table_bytes(data, rows: list[list[str]], sep: str = ",", line_end: str = "\n") -> bytes:
    """Join a (mutated) table, sometimes with another separator or line ending, then encode and byte-edit."""
    if data.draw(st.integers(0, 9), label="odd layout") == 0:
        sep = data.draw(st.sampled_from([",", ";", "\t", " ", "  ", "|", ""]), label="sep")
        line_end = data.draw(st.sampled_from(["\n", "\r\n", "\r", "\n\n"]), label="eol")
    text = line_end.join(sep.join(r) for r in rows)
    if data.draw(st.booleans(), label="final eol"):
        text += line_end
    return maybe_raw(data, encode(data, text), byte_ops=2)


def table_file(data, rows: list[list[str]], sep: str = ",") -> bytes:
    """A table mutated in cells and shape, then joined and encoded (the common case for CSV readers)."""
    return table_bytes(data, mutate_table(data, rows), sep)


# ------------------------------------------------------------------------------------ JSON / TOML

def _nested(data, leaves, depth: int, size: int, key_size: int, max_leaves: int, label: str) -> Any:
    """A leaf (``depth <= 0``) or a tree of lists and string-keyed tables over ``leaves``."""
    if depth <= 0:
        return data.draw(leaves, label="leaf")
    return data.draw(st.recursive(leaves, lambda kids: st.one_of(st.lists(kids, max_size=size),
                                                                 st.dictionaries(st.text(max_size=key_size), kids,
                                                                                 max_size=size)),
                                  max_leaves=max_leaves), label=label)


def json_value(data, depth: int = 2) -> Any:
    """A JSON value of any type (numbers include NaN and infinities, which Python's json writes)."""
    leaves = st.one_of(st.none(), st.booleans(), st.integers(-2 ** 70, 2 ** 70),
                       st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
                       st.sampled_from(TOKENS))
    return _nested(data, leaves, depth, 4, 8, 8, "json value")


def _paths(doc: Any, here: tuple = ()) -> list[tuple]:
    out = [here]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, here + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _paths(v, here + (i,))
    return out


def mutate_doc(data, doc: Any, max_ops: int = 3, value=json_value) -> Any:
    """Replace, delete, duplicate or add entries at drawn places of a JSON-like document."""
    import copy

    doc = copy.deepcopy(doc)
    for _ in range(data.draw(st.integers(0, max_ops), label="doc ops")):
        paths = _paths(doc)
        path = data.draw(st.sampled_from(paths), label="path")
        op = data.draw(st.sampled_from(["replace", "replace", "delete", "dup", "add"]), label="doc op")
        if not path:
            if op == "replace":
                doc = value(data)
            continue
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        key = path[-1]
        if op == "replace":
            parent[key] = value(data)
        elif op == "delete":
            del parent[key]
        elif op == "dup" and isinstance(parent, list):
            parent.insert(key, copy.deepcopy(parent[key]))
        elif op == "add" and isinstance(parent, dict):
            parent[data.draw(st.text(max_size=8), label="new key")] = value(data)
        elif op == "add" and isinstance(parent, list):
            parent.append(value(data))
    return doc


def toml_value(data, depth: int = 1) -> Any:
    """A value TOML can hold (no null), including nan and inf."""
    leaves = st.one_of(st.booleans(), st.integers(-2 ** 63, 2 ** 63 - 1), st.floats(allow_nan=True, allow_infinity=True),
                       st.text(max_size=12), st.sampled_from(TOKENS))
    return _nested(data, leaves, depth, 3, 6, 6, "toml value")


def _toml_scalar(v: Any) -> str:
    import json

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_scalar(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_scalar(x)}" for k, x in v.items()) + "}"
    return json.dumps(str(v))  # a JSON string is a valid TOML basic string


def to_toml(doc: dict) -> str:
    """A small TOML writer (tables of tables, inline values) for the fuzzer's maps."""
    import json

    lines: list[str] = []

    def table(d: dict, name: str) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict) or not v}  # {} is written inline
        subs = {k: v for k, v in d.items() if k not in scalars}
        if name:
            lines.append(f"[{name}]")
        for k, v in scalars.items():
            lines.append(f"{json.dumps(str(k))} = {_toml_scalar(v)}")
        for k, v in subs.items():
            table(v, f"{name}.{json.dumps(str(k))}" if name else json.dumps(str(k)))

    table(doc if isinstance(doc, dict) else {"value": doc}, "")  # a table's own values come before its sub-tables, as TOML requires
    return "\n".join(lines) + "\n"
