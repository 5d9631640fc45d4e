"""One writer per output directory: an advisory lock that says who holds it.

:func:`output_lock` takes an exclusive ``flock`` on ``<out>/.lt-lock`` and writes the holder
into it (tool, pid, host, start time). A second writer on the same directory is refused at once
with one line naming the holder. On release the file is removed. The kernel drops the lock when
its process ends — also after ``kill -9`` — so a lock file left behind by a killed writer is
*stale* by construction: the next writer simply takes it over. A lock held over NFS by a machine that died may not
be dropped; remove ``.lt-lock`` by hand then (the error line says so).

While it holds the lock a writer also removes what killed writers left in that directory:
temporary files and folders named ``.lt-tmp-*`` (see :mod:`toolkit.io.atomic`). No one else can
be writing them, because every writer of the directory holds its lock first.

:func:`output_file_lock` does the same for one output path (a PNG, a dataset an importer renames
into place) with the sibling lock file ``.lt-lock.<name>``, leaving the path itself alone.

Locks are re-entrant within one process: a stage tool that the pipeline calls in-process on a
directory inside the pipeline's locked output does not lock again.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import socket
import time
from pathlib import Path

from ..errors import InputError
from .atomic import TMP_PREFIX
from .textfiles import read_json_or

LOCK_NAME = ".lt-lock"
_held: list[Path] = []


def _inside_held(path: Path) -> bool:
    for held in _held:
        if path == held or held in path.parents:
            return True
    return False


def prepare_output_dir(out_dir, where: str = "--out") -> Path:
    """Create ``out_dir`` (and parents); a clear line when it is a file or cannot be made."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(where, f"{out_dir} exists and is not a directory", "give a directory (new or existing)")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise InputError(where, f"a parent of {out_dir} is a file", "give a directory path whose parents are folders") from None
    except NotADirectoryError:
        raise InputError(where, f"a parent of {out_dir} is a file", "give a directory path whose parents are folders") from None
    except PermissionError:
        raise InputError(where, f"cannot create {out_dir}: permission denied",
                         "choose a directory you can write to") from None
    except OSError as exc:
        raise InputError(where, f"cannot create {out_dir}: {exc.strerror}",
                         "choose a directory on a writable file system") from None
    return out_dir


def _remove_all(paths) -> int:
    """Remove these files and folders (a symlink itself, never its target); returns how many went."""
    n = 0
    for p in paths:
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
            n += 1
        except FileNotFoundError:
            pass
    return n


def sweep_temporaries(out_dir) -> int:
    """Remove ``.lt-tmp-*`` files and folders under ``out_dir``; returns how many."""
    return _remove_all(sorted(Path(out_dir).rglob(f"{TMP_PREFIX}*"), reverse=True))


def read_holder(out_dir) -> dict:
    return _read_lock(Path(out_dir) / LOCK_NAME)


def _read_lock(lock_path: Path) -> dict:
    holder = read_json_or(lock_path, {})
    return holder if isinstance(holder, dict) else {}


def _describe(holder: dict) -> str:
    if not holder:
        return "another process"
    started = holder.get("started")
    when = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(started)) if isinstance(started, (int, float)) else "?"
    return f"{holder.get('tool', '?')} (pid {holder.get('pid', '?')} on {holder.get('host', '?')}, since {when})"


@contextlib.contextmanager
def output_lock(out_dir, tool: str, where: str = "--out", sweep: bool = True):
    """Hold the output directory ``out_dir`` for ``tool`` for the duration of the block."""
    out_dir = prepare_output_dir(out_dir, where)
    real = Path(os.path.realpath(out_dir))
    if _inside_held(real):
        yield out_dir
        return
    with _holding(out_dir / LOCK_NAME, real, out_dir, tool, where):
        if sweep:
            sweep_temporaries(out_dir)
        yield out_dir


@contextlib.contextmanager
def output_file_lock(path, tool: str, where: str = "--out", sweep: bool = True):
    """Hold one output ``path`` (a file, or a directory that appears by rename) for ``tool``.

    The lock file is the sibling ``.lt-lock.<name>``, so ``path`` itself is not created (a dataset
    that an importer renames into place must not exist before the rename) and writers of other
    names in the same folder are not held up. Only the parent folder is created. While holding it,
    ``sweep`` removes what killed writers of this name left beside it: ``.lt-tmp-XXXXXXXX-<name>``
    and ``.lt-tmp-XXXXXXXX-old-<name>`` (the names :mod:`toolkit.io.atomic` and the importers use).
    """
    path = Path(path)
    parent = prepare_output_dir(path.parent, where)
    real = Path(os.path.realpath(path))
    if _inside_held(real):
        yield path
        return
    with _holding(parent / f"{LOCK_NAME}.{path.name}", real, path, tool, where):
        if sweep:
            sweep_siblings(path)
        yield path


def sweep_siblings(path) -> int:
    """Remove the temporaries of ``path`` that killed writers left beside it; returns how many."""
    path = Path(path)
    pattern = re.compile(re.escape(TMP_PREFIX) + r"[0-9a-f]{8}-(old-)?" + re.escape(path.name))
    return _remove_all([p for p in sorted(path.parent.glob(f"{TMP_PREFIX}*")) if pattern.fullmatch(p.name)])


@contextlib.contextmanager
def _holding(lock_path: Path, real: Path, target: Path, tool: str, where: str):
    fd = _acquire(lock_path, target, where)
    try:
        holder = {"tool": tool, "pid": os.getpid(), "host": socket.gethostname(), "started": round(time.time(), 3)}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(holder) + "\n").encode(), 0)
        _held.append(real)
        try:
            yield
        finally:
            _held.remove(real)
            # Unlinked while still locked: whoever opens the path next gets a new file (see _acquire).
            with contextlib.suppress(OSError):
                os.unlink(lock_path)
    finally:
        os.close(fd)        # drops the flock


def _acquire(lock_path: Path, out_dir: Path, where: str) -> int:
    """An fd holding the flock on the file that is *now* at ``lock_path``."""
    import fcntl

    for _ in range(20):
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
                raise InputError(where, f"{out_dir} is not writable ({exc.strerror})",
                                 "choose a directory you can write to, or fix its permissions") from None
            raise InputError(where, f"cannot create the lock file {lock_path}: {exc.strerror}",
                             "choose a directory on a writable local file system") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_lock(lock_path)
            os.close(fd)
            raise InputError(where, f"{out_dir} is in use by {_describe(holder)}",
                             "wait for it to finish, or give another output directory; if that process is gone "
                             f"(a crashed machine over NFS), remove {lock_path}") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(lock_path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)        # the holder released and unlinked it between our open and flock: retry
    raise InputError(where, f"could not take the lock {lock_path}", "retry; another writer keeps taking it")
