"""Output directories that appear complete or not at all.

A long job (a map build, a bag conversion) writes into a hidden sibling of its output,
``.<name>.partial-<pid>/<name>``, and only when it has finished is that moved onto the output: an
existing output is exchanged in one ``renameat2(RENAME_EXCHANGE)`` (two renames where the call is not
available), so a failure, an exception or SIGTERM midway leaves the old output exactly as it was.

A SIGKILL cannot be caught: the partial sibling stays behind. The next job writing to the same
output removes such leftovers of processes that no longer run, and refuses to start while one
that does still runs.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import logging
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from nr_reloc.errors import NrRelocError

log = logging.getLogger("nr_reloc.fsutil")

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _leftovers(out: Path) -> list[tuple[Path, str, int]]:
    """(path, kind, pid) of partial / old siblings of ``out`` that earlier jobs left."""
    pat = re.compile(rf"^\.{re.escape(out.name)}\.(partial|old)-(\d+)$")
    found = []
    if out.parent.is_dir():
        for p in out.parent.iterdir():
            m = pat.match(p.name)
            if m:
                found.append((p, m.group(1), int(m.group(2))))
    return found


def clean_leftovers(out: str | os.PathLike) -> list[Path]:
    """Remove what interrupted jobs writing to ``out`` left beside it; returns the paths removed.

    An ``.old-<pid>`` sibling (a replaced output whose removal did not finish) is put back when ``out``
    itself is missing, else removed.
    Raises:
        NrRelocError: a job that still runs is writing to ``out``.
    """
    out = Path(out)
    removed = []
    for path, kind, pid in _leftovers(out):
        if pid != os.getpid() and _pid_alive(pid):
            if kind == "partial":
                raise NrRelocError(f"another process (pid {pid}) is writing {out} (its partial output is {path}); "
                                   "wait for it or stop it")
            continue
        if kind == "old" and not out.exists():
            os.rename(path, out)
            log.warning("restored %s from %s, left by an interrupted replacement", out, path)
            continue
        shutil.rmtree(path, ignore_errors=True)
        log.warning("removed %s, left by an interrupted job (pid %d)", path, pid)
        removed.append(path)
    return removed


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths atomically (Linux renameat2); False where that is not available."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError, TypeError):
        return False
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if rc != 0:
        err = ctypes.get_errno()
        if err in (22, 38, 95):  # EINVAL, ENOSYS, EOPNOTSUPP: file system or kernel without exchange
            return False
        raise OSError(err, os.strerror(err), str(b))
    return True


def replace_directory(new: Path, out: Path) -> None:
    """Move the finished directory ``new`` onto ``out`` (replacing an existing ``out``)."""
    if not (out.exists() or out.is_symlink()):
        os.rename(new, out)
        return
    if _exchange(new, out):
        shutil.rmtree(new)  # now the old output
        return
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    os.rename(out, old)
    os.rename(new, out)
    shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def staged_directory(out: str | os.PathLike) -> Iterator[Path]:
    """Yield a path (not yet created) to build the output in; on a normal exit it replaces ``out``.

    On an exception (SystemExit from SIGTERM included) the staged path is removed and ``out`` is not
    touched. Leftovers of earlier interrupted jobs on ``out`` are cleaned first (:func:`clean_leftovers`).
    Raises:
        NrRelocError: the parent directory of ``out`` does not exist, or another job writes ``out``.
    """
    out = Path(out)
    if not out.parent.is_dir():
        raise NrRelocError(f"output directory {out.parent} does not exist")
    clean_leftovers(out)
    root = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir()
    try:
        yield root / out.name
        replace_directory(root / out.name, out)
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same directory, fsync'ed and renamed
    over ``path``: a reader sees the old content or the new one, never a part."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)
