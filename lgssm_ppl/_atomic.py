"""Atomic file writes and a cross-process lock, shared by every writer in the package.

A write goes to a uniquely named temp file beside its target (so two processes writing the
same target never share a temp file), is flushed and fsynced, and is renamed over the target
with ``os.replace``: a reader sees the old file or the new one, never half of one, and a crash
leaves the old file in place.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Callable, IO, Iterator

__all__ = ["atomic_write", "atomic_write_text", "file_lock"]


def atomic_write(path, write: Callable[[IO], object], *, binary: bool = True,
                 fsync: bool = True) -> Path:
    """Call ``write(file)`` on a fresh temp file beside ``path``, then rename it to ``path``.

    The temp file is removed if ``write`` raises; ``path``'s folder is created if missing.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"encoding": "utf-8"})) as f:
            write(f)
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; see :func:`atomic_write`."""
    return atomic_write(path, lambda f: f.write(text), binary=False)


@contextlib.contextmanager
def file_lock(path) -> Iterator[None]:
    """Hold an exclusive lock on ``path`` (created if missing) for the ``with`` block:
    ``flock`` on POSIX, ``msvcrt.locking`` on Windows.

    Processes on one machine (e.g. the ranks of a ``torchrun`` job) serialise on it; the lock
    is released when the block exits or the process dies.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            import fcntl
        except ImportError:  # Windows: a byte-range lock on the file's first byte
            import msvcrt

            msvcrt.locking(fd, msvcrt.LK_LOCK, 1)
            try:
                yield
            finally:
                os.lseek(fd, 0, os.SEEK_SET)
                msvcrt.locking(fd, msvcrt.LK_UNLCK, 1)
            return
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
