"""Recipes as TOML files, checked against config dataclasses.

Schema
------
A recipe is a TOML file whose top level holds only tables. Each table fills one config dataclass
of the command that reads it, and its keys are that dataclass's field names::

    surgkit train dense|gru   [train]  TrainConfig of surgkit.systems.camera.train
                              [model]  the model's Config (gru: input_frame, out_axes, ...)
    surgkit train gesture     [train]  TrainConfig of surgkit.systems.gestures.train
                              [model]  ModelRecipe of surgkit.systems.gestures.recipe

A table may be left out, and a table holds only the keys the recipe sets. What belongs to one
run rather than to the recipe (the data file, the output folder, the seed, the split,
``--init-from``, ``--resume``, ``--force``) is given on the command line. A fine-tune
(``--init-from``) or a resumed run takes its ``[model]`` from the run it starts from.

Precedence, lowest first: the dataclass defaults < the TOML file < the options given on the
command line < ``--set``. An option left at its default does not override the file (the command
asks click where each value came from), so ``--help`` still shows the real defaults.

``--set KEY=VALUE`` (repeatable) names ``table.field``, or a bare ``field`` that only one table
has. VALUE is read as the field's type: ``bool`` (true/false, 1/0, yes/no, on/off), ``int``,
``float``, ``str``, ``X | None`` (``none`` for None) or ``Literal[...]`` (one of its values). In
the file the values are TOML's own types, checked the same way (an integer is accepted where a
float is expected).

Every mistake (no file, bad TOML, an unknown table or key, a wrong type, a bad value) is one
:class:`SurgkitError` naming the file (or ``--set``) and the key; the CLI prints it and exits 2.

The recipes of the reproductions live in ``configs/<system>/*.toml`` of the source checkout;
:func:`recipe_path` finds them.
"""
from __future__ import annotations

import dataclasses
import difflib
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence, Union

from surgkit.core.errors import SurgkitError

Tables = Mapping[str, type]  # table name -> config dataclass
Values = dict[str, dict[str, Any]]  # table name -> {field: value} of the keys that were set

_TRUE = ("true", "1", "yes", "on")
_FALSE = ("false", "0", "no", "off")
_NONE = ("none", "null")
_KIND = {bool: "a boolean", int: "an integer", float: "a number", str: "a string", Path: "a path"}


def field_types(cls: type) -> dict[str, Any]:
    """Field name -> resolved type annotation of the config dataclass ``cls``."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _toml_kind(v: Any) -> str:
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, int):
        return "an integer"
    if isinstance(v, float):
        return "a float"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, list):
        return "an array"
    if isinstance(v, dict):
        return "a table"
    return type(v).__name__


def _expected(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin in (Union, types.UnionType):
        arms = [a for a in typing.get_args(tp) if a is not type(None)]
        return " or ".join(_expected(a) for a in arms) + " or none"
    return _KIND.get(tp, getattr(tp, "__name__", str(tp)))


def coerce(value: Any, tp: Any, *, text: bool) -> Any:
    """``value`` as type ``tp``; ``text``: it is ``--set`` text, else a TOML value.

    :raises ValueError: with a short message of what was expected.
    """
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        arms = typing.get_args(tp)
        if type(None) in arms and (value is None or (text and value.strip().lower() in _NONE)):
            return None
        for arm in arms:
            if arm is type(None):
                continue
            try:
                return coerce(value, arm, text=text)
            except ValueError:
                pass
        raise ValueError(f"must be {_expected(tp)}, got {value!r}")
    if origin is Literal:
        choices = typing.get_args(tp)
        for c in choices:
            if (str(c) == value.strip()) if text else (value == c and type(value) is type(c)):
                return c
        raise ValueError(f"must be {_expected(tp)}, got {value!r}")
    if tp is bool:
        if text:
            low = value.strip().lower()
            if low in _TRUE or low in _FALSE:
                return low in _TRUE
        elif isinstance(value, bool):
            return value
    elif tp is int:
        if text:
            try:
                return int(value.strip())
            except ValueError:
                pass
        elif isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if text:
            try:
                return float(value.strip())
            except ValueError:
                pass
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif tp is str:
        if text or isinstance(value, str):
            return value
    elif tp is Path:
        if text or isinstance(value, str):
            return Path(value)
    else:
        raise TypeError(f"config fields of type {tp!r} are not supported")
    got = repr(value) if text else f"{value!r} ({_toml_kind(value)})"
    raise ValueError(f"must be {_expected(tp)}, got {got}")


def _unknown(key: str, known: Sequence[str], where: str) -> str:
    near = difflib.get_close_matches(key, list(known), n=1)
    return f"unknown key in {where}" + (f"; did you mean {near[0]!r}?" if near else "")


def _tables_list(tables: Tables) -> str:
    return " or ".join(f"[{t}]" for t in tables)


def load_toml(path: str | Path) -> dict[str, Any]:
    """The parsed TOML file ``path`` (one-line error when it is missing or not TOML)."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise SurgkitError("no such recipe file", path=path) from None
    except IsADirectoryError:
        raise SurgkitError("is a folder, not a recipe file", path=path) from None
    except tomllib.TOMLDecodeError as e:
        raise SurgkitError(f"not valid TOML ({e})", path=path) from None
    except UnicodeDecodeError:
        raise SurgkitError("not valid TOML (not UTF-8 text)", path=path) from None


def check_file(raw: Mapping[str, Any], tables: Tables, path: str | Path) -> Values:
    """Check a parsed recipe against ``tables``; return its values, coerced to the fields' types."""
    out: Values = {t: {} for t in tables}
    for name, body in raw.items():
        if not isinstance(body, dict):
            raise SurgkitError(f"a key outside any table; put it under {_tables_list(tables)}", path=path, field=name)
        if name not in tables:
            raise SurgkitError(f"unknown table; expected {_tables_list(tables)}", path=path, field=f"[{name}]")
        types_ = field_types(tables[name])
        for key, value in body.items():
            if key not in types_:
                raise SurgkitError(_unknown(key, types_, f"[{name}]"), path=path, field=f"{name}.{key}")
            try:
                out[name][key] = coerce(value, types_[key], text=False)
            except ValueError as e:
                raise SurgkitError(str(e), path=path, field=f"{name}.{key}") from None
    return out


def parse_sets(items: Sequence[str], tables: Tables) -> Values:
    """``--set KEY=VALUE`` items -> values per table, coerced to the fields' types."""
    out: Values = {t: {} for t in tables}
    types_ = {t: field_types(cls) for t, cls in tables.items()}
    for item in items:
        key, eq, text = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise SurgkitError(f"expected KEY=VALUE, got {item!r}", field="--set")
        if "." in key:
            table, _, name = key.partition(".")
            if table not in tables:
                raise SurgkitError(f"unknown table; expected {_tables_list(tables)}", field=f"--set {key}")
            if name not in types_[table]:
                raise SurgkitError(_unknown(name, types_[table], f"[{table}]"), field=f"--set {key}")
        else:
            name = key
            owners = [t for t in tables if name in types_[t]]
            if not owners:
                known = [k for t in tables for k in types_[t]]
                raise SurgkitError(_unknown(name, known, _tables_list(tables)), field=f"--set {key}")
            if len(owners) > 1:
                raise SurgkitError(f"in several tables ({_tables_list(owners)}); write TABLE.{name}",
                                   field=f"--set {key}")
            table = owners[0]
        try:
            out[table][name] = coerce(text, types_[table][name], text=True)
        except ValueError as e:
            raise SurgkitError(str(e), field=f"--set {key}") from None
    return out


def route(flags: Mapping[str, Any], tables: Tables) -> Values:
    """Command-line option values -> the table whose dataclass has a field of that name.

    Options that no table has (the data file, the output folder, the seed...) are left out.
    """
    out: Values = {t: {} for t in tables}
    types_ = {t: field_types(cls) for t, cls in tables.items()}
    for name, value in flags.items():
        owners = [t for t in tables if name in types_[t]]
        if len(owners) > 1:
            raise TypeError(f"option {name!r} is a field of several tables: {owners}")
        if owners:
            out[owners[0]][name] = value
    return out


def resolve(tables: Tables, *, config: str | Path | None = None, flags: Mapping[str, Any] | None = None,
            sets: Sequence[str] = ()) -> Values:
    """Merge a recipe file, explicit options and ``--set`` items (later wins) into values per table.

    Only the keys that were set appear; the dataclass defaults fill the rest when the caller builds
    ``cls(**values[table])``.

    :param tables: table name -> config dataclass, e.g. ``{"train": TrainConfig, "model": Config}``.
    :param config: the TOML recipe, or None.
    :param flags: the options given on the command line (see :func:`explicit_options`).
    :param sets: ``KEY=VALUE`` items.
    """
    layers = []
    if config is not None:
        layers.append(check_file(load_toml(config), tables, config))
    layers.append(route(flags or {}, tables))
    layers.append(parse_sets(sets, tables))
    out: Values = {t: {} for t in tables}
    for layer in layers:
        for t, vals in layer.items():
            out[t].update(vals)
    return out


def explicit_options(ctx: Any) -> dict[str, Any]:
    """The options of a click/typer context whose value was given, not taken from its default."""
    out = {}
    for name, value in ctx.params.items():
        src = ctx.get_parameter_source(name)
        # compared by name: typer vendors click, so its ParameterSource is not click's
        if src is not None and src.name not in ("DEFAULT", "DEFAULT_MAP"):
            out[name] = value
    return out


def from_cli(ctx: Any, tables: Tables, config: str | Path | None, sets: Sequence[str] | None) -> Values:
    """:func:`resolve` for a typer command: its ``--config``, explicit options and ``--set`` items."""
    return resolve(tables, config=config, flags=explicit_options(ctx), sets=list(sets or ()))


def recipe_path(rel: str | Path) -> Path:
    """``configs/<rel>`` of the source checkout this package runs from, else of the working directory."""
    import surgkit

    for root in (Path(surgkit.__file__).resolve().parent.parent, Path.cwd()):
        p = root / "configs" / rel
        if p.is_file():
            return p
    raise SurgkitError("recipe not found beside the surgkit package or in the working directory "
                       "(configs/ comes with the source checkout)", path=Path("configs") / rel)
