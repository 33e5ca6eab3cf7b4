"""One process per output directory.

:func:`hold` takes an exclusive, non-blocking ``fcntl.flock`` on ``.<name>.lock`` beside ``OUT``
(beside, not inside: a finished command replaces ``OUT`` by a rename). The kernel drops the lock
when the process ends, however it ends (SIGKILL, an out-of-memory kill), so a killed run never
leaves it stuck; the file only records the holder's PID for the refusal message. A second
process on the same ``OUT`` is refused at once, and so is a location where the lock file cannot
be written (read-only, no permission, full): a :class:`QFTInputError` naming the directory, before
any work. ``qftjax`` takes the lock for every command with an ``--out`` (:mod:`experiments.cli`).
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from pathlib import Path

from qftjax.errors import QFTInputError


def lock_path(out) -> Path:
    """The lock file of output path ``out``: ``.<name>.lock`` in its (resolved) parent."""
    p = Path(out).expanduser().resolve()
    return p.parent / f".{p.name or 'root'}.lock"


def _unwritable(out, path: Path, exc: OSError, field: str) -> QFTInputError:
    reason = exc.strerror or errno.errorcode.get(exc.errno or 0, str(exc))
    return QFTInputError(field, str(out), f"a writable output location ({reason}: {exc.filename or path})")


def _holder(fd: int) -> str:
    with contextlib.suppress(OSError, ValueError):
        pid = int(os.pread(fd, 32, 0).decode().strip())
        return f"PID {pid}"
    return "another process (PID not yet recorded)"


def _acquire(path: Path, out, field: str) -> int:
    """An fd holding the flock of ``path`` (retried if the file was replaced between open and
    lock, so two processes never hold locks on two different files of one name)."""
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise _unwritable(out, path, exc, field) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            raise QFTInputError(field, str(out), f"a directory no other qftjax process is writing: {holder} "
                                f"holds it (lock {path}); wait for that process to end, or choose another "
                                f"{field}") from None
        except OSError as exc:
            os.close(fd)
            raise QFTInputError(field, str(out), f"a location that supports file locks (flock on {path}: "
                                f"{exc.strerror})") from None
        try:
            st, now = os.fstat(fd), os.stat(path)
            same = (st.st_dev, st.st_ino) == (now.st_dev, now.st_ino)
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    except OSError as exc:
        _release(path, fd)
        raise _unwritable(out, path, exc, field) from None
    return fd


def _release(path: Path, fd: int) -> None:
    with contextlib.suppress(OSError):
        os.unlink(path)             # while still holding the lock: a waiting opener retries
    os.close(fd)


@contextlib.contextmanager
def hold(out, field: str = "--out"):
    """Hold the lock of output path ``out`` for the block (QFTInputError at once when another
    process holds it or the location is not writable). Parent directories made for the lock
    file are removed again when they are left empty."""
    path = lock_path(out)
    made = [p for p in reversed(path.parents) if not p.exists()]      # outermost first
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        _remove_empty(made)
        raise _unwritable(out, path.parent, exc, field) from None
    try:
        fd = _acquire(path, out, field)
    except BaseException:
        _remove_empty(made)
        raise
    try:
        from qftjax.testhooks import pause_holding_out
        pause_holding_out()
        yield path
    finally:
        _release(path, fd)
        _remove_empty(made)


def _remove_empty(dirs) -> None:
    for d in reversed(dirs):        # innermost first
        with contextlib.suppress(OSError):
            d.rmdir()
