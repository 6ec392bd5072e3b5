"""``surgkit data merge``: combine several surgkit files into one.

Episode groups are copied with h5py's ``copy`` (compressed chunks are copied as
they are, not decoded).  Episode ids must be unique in the output: a clash is
refused unless ``on_clash='prefix'``, which renames *every* occurrence of a
clashing id to ``<input stem>_<id>`` (symmetric, so neither input is
privileged).  Splits of the same name are united; a split that exists in only
some inputs is kept but reported as partial, since it says nothing about the
episodes of the other inputs.
"""
from __future__ import annotations

import datetime as _dt
import json
import re
from pathlib import Path
from typing import Any, Sequence

import h5py
import numpy as np

from surgkit import __version__
from surgkit.core.errors import SurgkitError
from surgkit.core.fileio import atomic_path
from surgkit.data.format import FORMAT_VERSION, STR_DTYPE, SurgFile, duplicate_ids

CLASH_MODES = ("error", "prefix")


def _tags(paths: Sequence[Path]) -> list[str]:
    """One short, unique, HDF5-safe tag per input (its stem, numbered when stems repeat)."""
    tags: list[str] = []
    for p in paths:
        base = re.sub(r"[^A-Za-z0-9_.-]", "_", p.stem) or "file"
        tag, k = base, 2
        while tag in tags:
            tag, k = f"{base}{k}", k + 1
        tags.append(tag)
    return tags


_LOUO = re.compile(r"((?:.+/)?)louo/([^/]+)/(train|test)")


def _users(f: SurgFile, eids: Sequence[str]) -> dict[str, str | None]:
    with f:
        out = {}
        for e in eids:
            u = f.episode_attrs(e).get("user")
            out[e] = str(u) if u not in (None, "") and "/" not in str(u) else None
        return out


def merge_files(inputs: Sequence[str | Path], output: str | Path, *, force: bool = False,
                on_clash: str = "error") -> dict[str, Any]:
    """Merge ``inputs`` into a new file ``output`` (atomic); return a summary dict.

    :param on_clash: ``error`` refuses clashing episode ids; ``prefix`` renames them.
    :returns: ``{"output", "episodes", "renamed": {input: {old: new}}, "splits": {name: n},
        "partial_splits": [names not present in every input]}``
    """
    if on_clash not in CLASH_MODES:
        raise SurgkitError(f"unknown clash mode {on_clash!r}; use one of {list(CLASH_MODES)}", field="--on-clash")
    paths = [Path(p) for p in inputs]
    output = Path(output)
    if not paths:
        raise SurgkitError("give at least one input file", field="inputs")
    files = [SurgFile(p) for p in paths]  # raises for a missing input
    resolved = [p.resolve() for p in paths]
    for i, r in enumerate(resolved):
        if r in resolved[:i]:
            raise SurgkitError("input given twice", path=paths[i], field="inputs")
        if output.exists() and r == output.resolve():
            raise SurgkitError("the output is also an input; write to a new file", path=output, field="-o")
    ids: list[list[str]] = []
    kinds: list[str] = []
    splits_in: list[dict[str, list[str]]] = []
    for f in files:
        with f:
            ids.append(f.episode_ids())
            kinds.append(str(f.attrs.get("source_kind", "")))
            splits_in.append({name: f.split(name) for name in f.splits()})
    owners_of = duplicate_ids((e, str(paths[i])) for i, lst in enumerate(ids) for e in lst)
    clashes = sorted(owners_of)
    if clashes and on_clash == "error":
        owners = owners_of[clashes[0]]
        raise SurgkitError(f"episode id {clashes[0]!r} is in {' and '.join(owners)} ({len(clashes)} clashing ids); "
                           "pass --on-clash prefix to rename them to <file stem>_<id>",
                           path=paths[0], field="episodes")
    tags = _tags(paths)
    rename: list[dict[str, str]] = []
    taken = {e for lst in ids for e in lst if e not in owners_of}
    for i, lst in enumerate(ids):
        m = {}
        for e in lst:
            if e in clashes:
                new, k = f"{tags[i]}_{e}", 2
                while new in taken:
                    new, k = f"{tags[i]}{k}_{e}", k + 1
                taken.add(new)
                m[e] = new
        rename.append(m)

    merged: dict[str, list[str]] = {}
    present: dict[str, int] = {}
    louo_prefixes: set[str] = set()
    for i, sp in enumerate(splits_in):
        for name, members in sp.items():
            m = _LOUO.fullmatch(name)
            if m:
                louo_prefixes.add(m.group(1))
                continue
            merged.setdefault(name, []).extend(rename[i].get(e, e) for e in members)
            present[name] = present.get(name, 0) + 1
    partial = sorted(n for n, c in present.items() if c < len(paths))
    if louo_prefixes:
        # A fold's train set is "everyone else", so folds cannot be united by name: rebuild them
        # over all merged episodes from their user attributes.
        users = {rename[i].get(e, e): u for i, f in enumerate(files) for e, u in _users(f, ids[i]).items()}
        if all(users.values()):
            for pre in sorted(louo_prefixes):
                for u in sorted(set(users.values())):
                    merged[f"{pre}louo/{u}/train"] = sorted(e for e, v in users.items() if v != u)
                    merged[f"{pre}louo/{u}/test"] = sorted(e for e, v in users.items() if v == u)
        else:
            partial.append("louo (some episodes have no user attribute; folds dropped)")

    sources = [{"path": str(p), "source_kind": k, "episodes": len(lst), "renamed": r}
               for p, k, lst, r in zip(paths, kinds, ids, rename)]
    with atomic_path(output, force=force) as tmp:
        with h5py.File(tmp, "w") as dst:
            dst.attrs["format_version"] = FORMAT_VERSION
            dst.attrs["source_kind"] = kinds[0] if len(set(kinds)) == 1 else "merged"
            dst.attrs["surgkit_version"] = __version__
            dst.attrs["created_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
            dst.attrs["merged_sources"] = json.dumps(sources)
            eps = dst.create_group("episodes")
            mask = dst.create_group("mask")
            for i, f in enumerate(files):
                with f:
                    src = f.h5["episodes"]
                    for e in ids[i]:
                        new = rename[i].get(e, e)
                        try:
                            src.copy(src[e], eps, name=new)
                        except (OSError, KeyError) as exc:
                            raise SurgkitError(f"cannot copy episode ({exc.__class__.__name__})",
                                               path=paths[i], field=f"episodes/{e}") from None
                        eps[new].attrs["merged_from"] = str(paths[i])
                        if new != e:
                            eps[new].attrs["original_id"] = e
            for name, members in merged.items():
                mask.create_dataset(name, data=np.array(members, dtype=object), dtype=STR_DTYPE)
            if partial:
                mask.attrs["partial_splits"] = json.dumps(partial)
    return {"output": str(output), "episodes": sum(len(lst) for lst in ids), "renamed": {str(p): r for p, r in zip(paths, rename) if r},
            "splits": {k: len(v) for k, v in merged.items()}, "partial_splits": partial}
