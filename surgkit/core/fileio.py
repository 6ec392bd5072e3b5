"""Output files: locked, published without a race, durable before they are visible.

Every output surgkit writes follows the same steps (docs/SAFETY.md):

1. **Lock.** The writer takes ``fcntl.flock`` on ``.<name>.lock`` beside the output
   (:func:`locked`). A second writer of the same output waits for the first (saying so on
   stderr) and then sees its result. The lock file is removed by the holder on release; a
   waiter that wakes on a removed lock file retries on the new one.
2. **Write** to ``.<name>.<pid>.<token>.tmp`` in the destination folder (:func:`temp_path`),
   so a dead process's leftover is recognisable: the next writer of that output removes
   temporary files whose process no longer runs (:func:`sweep_stale`), and
   ``surgkit data validate`` reports them (:func:`stale_temps`).
3. **Sync** the temporary file (``fsync``) before it gets the output's name.
4. **Publish.** Without ``force``, ``os.link(tmp, output)``: the kernel refuses an existing
   output, so no check-then-rename race remains. With ``force`` (or when editing a file in
   place), ``os.replace``: the old file stays whole until the new one is synced. Then the
   folder is synced so the new name survives a power loss.

An edit of an existing file (``copy_existing=True``: ``ingest video --into``, ``data split``)
holds the lock from the copy to the publish, so two edits run one after the other and neither
loses the other's change.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import glob
import os
import re
import secrets
import shutil
import sys
import threading
from pathlib import Path
from typing import Iterator

from surgkit.core.errors import SurgkitError

# (absolute path, pid, thread) -> [fd, depth]: a lock this thread already holds is re-entered
_HELD: dict[tuple[str, int, int], list[int]] = {}


def lock_path(path: str | Path) -> Path:
    """The lock file of ``path``: ``.<name>.lock`` in the same folder."""
    path = Path(path)
    return path.parent / f".{path.name}.lock"


def temp_path(path: str | Path) -> Path:
    """A fresh temporary name for ``path``: ``.<name>.<pid>.<token>.tmp`` in the same folder."""
    path = Path(path)
    return path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


_OURS = re.compile(r"(\d+)\.[0-9a-f]{8}")  # .<name>.<pid>.<token>.tmp
_LEGACY = re.compile(r"[a-z0-9_]{8}")  # tempfile.mkstemp's .<name>.XXXXXXXX.tmp (older surgkit)


def _temp_owner(path: Path, tmp: Path) -> int | None | bool:
    """The pid in a temporary file name of ``path``; None for an older surgkit's name without one;
    False when the name is not a temporary file of ``path`` (e.g. one of ``path.bak``)."""
    rest = tmp.name[len(f".{path.name}."):-len(".tmp")]
    m = _OURS.fullmatch(rest)
    if m:
        return int(m.group(1))
    return None if _LEGACY.fullmatch(rest) else False


def stale_temps(path: str | Path) -> list[tuple[Path, int | None]]:
    """Temporary files of ``path`` left by processes that no longer run, as ``(file, pid)``.

    A file without a pid in its name (written by an older surgkit) is listed with pid None.
    """
    path = Path(path)
    out = []
    for s in sorted(glob.glob(os.path.join(glob.escape(str(path.parent)), f".{glob.escape(path.name)}.*.tmp"))):
        tmp = Path(s)
        pid = _temp_owner(path, tmp)
        if pid is False:
            continue
        if pid is None or (pid != os.getpid() and not _pid_alive(pid)):
            out.append((tmp, pid))
    return out


def sweep_stale(path: str | Path) -> list[Path]:
    """Remove the temporary files of ``path`` whose writer (the pid in the name) is dead.

    Call it holding :func:`locked` on ``path``. Files without a pid are left (and reported by
    ``data validate``): their owner cannot be known.
    """
    removed = []
    for tmp, pid in stale_temps(path):
        if pid is not None:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
                removed.append(tmp)
    return removed


@contextlib.contextmanager
def locked(path: str | Path) -> Iterator[Path]:
    """Hold the exclusive lock of ``path`` (waiting for another process that holds it).

    Re-entrant within one thread, so a caller may lock a file across a read-modify-write and
    publish it with :func:`atomic_path` inside.
    """
    path = Path(path)
    key = (os.path.abspath(path), os.getpid(), threading.get_ident())
    if key in _HELD:
        _HELD[key][1] += 1
        try:
            yield path
        finally:
            _HELD[key][1] -= 1
        return
    lp = lock_path(path)
    lp.parent.mkdir(parents=True, exist_ok=True)
    told = False
    while True:
        fd = os.open(lp, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                if not told:
                    holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
                    print(f"{path}: waiting for process {holder}, which is writing it", file=sys.stderr)
                    told = True
                fcntl.flock(fd, fcntl.LOCK_EX)
            # the holder before us may have removed the file after we opened it: lock the live one
            try:
                same = os.stat(lp).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
        except BaseException:
            os.close(fd)
            raise
        if same:
            break
        os.close(fd)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _HELD[key] = [fd, 1]
    try:
        yield path
    finally:
        del _HELD[key]
        with contextlib.suppress(FileNotFoundError):
            os.unlink(lp)  # still holding the lock: a waiter will see the removal and retry
        os.close(fd)


def fsync_path(path: str | Path, directory: bool = False) -> None:
    """``fsync`` a file (or a folder, to make a new name in it durable)."""
    flags = os.O_RDONLY | (os.O_DIRECTORY if directory else 0)
    fd = os.open(path, flags)
    try:
        os.fsync(fd)
    except OSError as e:  # some filesystems cannot sync a folder; the file itself was synced
        if not (directory and e.errno in (errno.EINVAL, errno.ENOTSUP)):
            raise
    finally:
        os.close(fd)


def publish(tmp: str | Path, path: str | Path, replace: bool) -> None:
    """Give the synced file ``tmp`` the name ``path``; without ``replace`` an existing ``path`` is refused.

    Without ``replace`` the link is made by ``os.link``, which fails if ``path`` exists, so two
    writers cannot both succeed. Hold :func:`locked` on ``path`` around it.
    """
    tmp, path = Path(tmp), Path(path)
    if replace:
        os.replace(tmp, path)
    else:
        try:
            os.link(tmp, path)
        except FileExistsError:
            raise SurgkitError("output exists (written by another process meanwhile); pass --force to "
                               "overwrite", path=path) from None
        except OSError as e:
            if e.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK):
                raise
            # a filesystem without hard links: under the lock, check then rename
            if path.exists():
                raise SurgkitError("output exists; pass --force to overwrite", path=path) from None
            os.replace(tmp, path)
        else:
            tmp.unlink()
    fsync_path(path.parent, directory=True)


def check_output(path: str | Path, force: bool) -> Path:
    """Refuse to overwrite ``path`` unless ``force``; return it as a Path (its folder created).

    An early check, so a long job fails before it starts; the publish step checks again.
    """
    path = Path(path)
    if path.exists() and not force:
        raise SurgkitError("output exists; pass --force to overwrite", path=path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    return path


@contextlib.contextmanager
def atomic_path(path: str | Path, force: bool = False, *, copy_existing: bool = False) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; publish it onto ``path`` when the block succeeds.

    The lock of ``path`` is held for the whole block; the temporary file is synced before it
    is published, and removed on any failure.

    :param force: allow replacing an existing ``path``.
    :param copy_existing: start the temporary file as a copy of ``path`` (used to modify an
        existing HDF5 file atomically, e.g. adding video to it); the copy and the replace
        happen under one lock.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with locked(path):
        if copy_existing:
            if not path.exists():
                raise SurgkitError("file does not exist", path=path)
        else:
            check_output(path, force)
        sweep_stale(path)
        tmp = temp_path(path)
        try:
            if copy_existing:
                shutil.copy2(path, tmp)
            yield tmp
            if not tmp.exists():
                raise SurgkitError("the writer produced no file", path=path)
            fsync_path(tmp)
            publish(tmp, path, replace=force or copy_existing)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            raise


def write_text_atomic(path: str | Path, text: str, force: bool = True) -> Path:
    """Write a small text file (JSON, CSV) atomically."""
    with atomic_path(path, force=force) as tmp:
        Path(tmp).write_text(text)
    return Path(path)
