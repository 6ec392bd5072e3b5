"""Refuse HDF5 files that reach outside themselves.

HDF5 lets a file point at other files: an *external link* names an object in another HDF5
file, a dataset with *external storage* keeps its raw bytes in other (any) files, a *virtual
dataset* maps its elements from datasets of other files, and a *user-defined link* is
resolved by a plugin. Opening such a file and reading the object reads whatever file it
names, with the reader's rights, so a crafted ``.h5`` could copy ``/etc/passwd`` or another
user's recording into a "training set". surgkit writes none of these, so a file holding any
of them is refused before anything in it is read (:func:`check_contained`). Soft links are
allowed when they resolve, inside the file, to an object reached by hard links; a soft link
that dangles or runs through one of the above is refused too.

A dataset that declares far more bytes than the file holds (:data:`MAX_EXPANSION`) is refused
as well: it is unwritten space, and reading it would fill gigabytes of memory.

A global heap collection (where HDF5 keeps variable-length strings, such as surgkit's
attributes) whose walk cannot advance is refused too (:func:`check_global_heaps`): HDF5 loops
forever at 100 % CPU reading such a file (HDFGroup/hdf5 issue 1707), inside C code that no
signal can interrupt. A collection is found by its ``GCOL`` signature.

The check visits every link and every dataset's creation properties (no data is read); its
result is remembered per (file, inode, size, mtime) within a process, so a reader that
reopens a file in every DataLoader worker pays for it once per process.
"""
from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from surgkit.core.errors import SurgkitError

MAX_SOFT_DEPTH = 16
# A dataset declaring more than this many times the file's size (and over 64 MiB) is refused before it
# is read: gzip of constant data reaches ~1000x, so such a dataset is mostly unwritten chunks (fill
# values), and reading it would allocate and fill gigabytes for nothing (a file of 20 kB declaring
# 10**9 frames).
MAX_EXPANSION = 1000
MIN_REFUSED_BYTES = 64 << 20  # data info reads a stream as float64: 8x its bytes
_CHECKED: set[tuple] = set()


def _key(path: Path) -> tuple | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (os.path.realpath(path), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


def _resolve_soft(h5: h5py.File, target: str, name: str, path: Path, depth: int = 0) -> None:
    """Walk ``target`` from the root, link by link: only hard links and soft links that do the same."""
    if depth > MAX_SOFT_DEPTH:
        raise SurgkitError(f"refused: soft link /{name} -> {target} goes through more than {MAX_SOFT_DEPTH} "
                           "soft links", path=path, field=f"/{name}")
    if not target.startswith("/"):
        parent = name.rsplit("/", 1)[0] if "/" in name else ""
        target = f"/{parent}/{target}" if parent else f"/{target}"
    here = "/"
    for part in [p for p in target.split("/") if p]:
        grp = h5[here]
        if not isinstance(grp, h5py.Group) or not grp.id.links.exists(part.encode()):
            raise SurgkitError(f"refused: soft link /{name} -> {target} does not resolve inside the file",
                               path=path, field=f"/{name}")
        info = grp.id.links.get_info(part.encode())
        nxt = here.rstrip("/") + "/" + part
        if info.type == h5py.h5l.TYPE_SOFT:
            _resolve_soft(h5, grp.id.links.get_val(part.encode()).decode(), nxt.lstrip("/"), path, depth + 1)
        elif info.type != h5py.h5l.TYPE_HARD:
            raise SurgkitError(f"refused: soft link /{name} -> {target} leaves the file (through {nxt})",
                               path=path, field=f"/{name}")
        here = nxt


def check_contained(h5: h5py.File, path: str | Path) -> None:
    """Raise a one-line :class:`SurgkitError` when ``h5`` links, stores or maps data outside itself,
    or when its structure cannot be walked (damaged metadata).

    :param h5: the open file.
    :param path: its path, for the message and the per-process cache.
    """
    try:
        _check_contained(h5, Path(path))
    except (RuntimeError, OSError, ValueError, KeyError) as e:  # what h5py raises on damaged metadata
        msg = " ".join(str(e).split())[:160]
        raise SurgkitError(f"not a readable HDF5 file (damaged structure: {msg})", path=path) from None


GCOL_HEADER = 16  # "GCOL", version, 3 reserved bytes, collection size (8)
GCOL_MIN_SIZE = 4096  # HDF5 never writes a smaller collection (H5HG_MINSIZE)
OBJ_HEADER = 16  # object index (2), reference count (2), reserved (4), object size (8)


def check_global_heaps(path: str | Path) -> None:
    """Refuse a file holding a global heap collection that HDF5 would walk forever.

    HDF5 reads a collection's objects one after the other: an object of index k > 0 takes its
    16-byte header plus its size rounded up to 8 bytes, the free-space object (index 0) takes
    its size as is. When that step is 0 (a free-space object of size 0, or a size that wraps
    the 64-bit sum) the reader never reaches the end of the collection. Only what looks like a
    collection is walked: the signature, version 1 and a size of at least 4096 bytes that fits
    in the file.
    """
    import mmap

    path = Path(path)
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size < GCOL_HEADER:
            return
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as m:
            at = m.find(b"GCOL")
            while at >= 0:
                _walk_collection(m, at, size, path)
                at = m.find(b"GCOL", at + 4)


def _walk_collection(m, at: int, size: int, path: Path) -> None:
    if at + GCOL_HEADER > size or m[at + 4] != 1:
        return
    csize = int.from_bytes(m[at + 8:at + 16], "little")
    if csize < GCOL_MIN_SIZE or at + csize > size:
        return
    p, end = at + GCOL_HEADER, at + csize
    while p + OBJ_HEADER <= end:
        idx = int.from_bytes(m[p:p + 2], "little")
        osize = int.from_bytes(m[p + 8:p + 16], "little")
        step = osize if idx == 0 else OBJ_HEADER + ((osize + 7) & ~7)
        step &= (1 << 64) - 1
        if step == 0:
            raise SurgkitError(f"refused: damaged global heap at byte {at} (object {idx} at byte {p} has "
                               "size 0; HDF5 would read it forever)", path=path, field="global heap")
        p += step


def _check_contained(h5: h5py.File, path: Path) -> None:
    key = _key(path)
    if key is not None and key in _CHECKED:
        return
    check_global_heaps(path)
    links: list[tuple[str, int]] = []

    def link(name: bytes, info) -> None:  # collect only: an exception raised in here breaks h5py's lock
        links.append((name.decode(errors="replace"), info.type))

    h5.id.links.visit(link, info=True)
    for n, kind in links:
        if kind == h5py.h5l.TYPE_HARD:
            continue
        if kind == h5py.h5l.TYPE_SOFT:
            _resolve_soft(h5, h5.id.links.get_val(n.encode()).decode(errors="replace"), n, path)
            continue
        if kind == h5py.h5l.TYPE_EXTERNAL:
            fname, obj = (v.decode(errors="replace") for v in h5.id.links.get_val(n.encode()))
            why = f"an external link to {obj} in another file ({fname})"
        else:
            why = f"a user-defined link (type {kind})"
        raise SurgkitError(f"refused: {why}; a surgkit file never points outside itself", path=path, field=f"/{n}")

    file_bytes = key[3] if key is not None else 0
    objects: list[tuple[bytes, int]] = []
    # hard links only (soft links were checked above to end at these objects); the low-level
    # calls are ~5x faster than Group.visititems, which builds a Python object per node
    h5py.h5o.visit(h5.id, lambda name, info: objects.append((name, info.type)), info=True)
    for raw, kind in objects:
        if kind != h5py.h5o.TYPE_DATASET:
            continue
        name = raw.decode(errors="replace")
        dset = h5py.h5d.open(h5.id, raw)
        try:
            dcpl = dset.get_create_plist()
            space = dset.get_space()
            declared = (int(np.prod(space.get_simple_extent_dims(), dtype=np.float64))
                        if space.get_simple_extent_type() == h5py.h5s.SIMPLE else 1) * dset.get_type().get_size()
        finally:
            dset.close()
        if declared > max(MIN_REFUSED_BYTES, MAX_EXPANSION * file_bytes):
            raise SurgkitError(f"refused: the dataset declares {declared / 2 ** 30:.3g} GiB in a {file_bytes:,}-byte "
                               f"file (over {MAX_EXPANSION}x its size: unwritten, not data)", path=path,
                               field=f"/{name}")
        if dcpl.get_layout() == h5py.h5d.VIRTUAL:
            raise SurgkitError("refused: a virtual dataset (its elements are read from other files)", path=path,
                               field=f"/{name}")
        if dcpl.get_external_count() > 0:
            ext = dcpl.get_external(0)[0].decode(errors="replace")
            raise SurgkitError(f"refused: the dataset's raw data is stored in an external file ({ext})", path=path,
                               field=f"/{name}")
    if key is not None:
        _CHECKED.add(key)
