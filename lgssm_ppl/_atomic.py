"""Atomic file writes and a cross-process lock, shared by every writer in the package.

A write goes to a uniquely named temp file beside its target (so two processes writing the
same target never share a temp file), is flushed and fsynced, and is renamed over the target
with ``os.replace``: a reader sees the old file or the new one, never half of one, and a crash
leaves the old file in place.
"""
from __future__ import annotations

import contextlib
import errno
import os
import stat
import tempfile
from pathlib import Path
from typing import Callable, IO, Iterator

__all__ = ["atomic_write", "atomic_write_text", "file_lock", "LockedError", "remove_stale_temps"]


def atomic_write(path, write: Callable[[IO], object], *, binary: bool = True,
                 fsync: bool = True) -> Path:
    """Call ``write(file)`` on a fresh temp file beside ``path``, then rename it to ``path``.

    The temp file is removed if ``write`` raises; ``path``'s folder is created if missing.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(path))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as err:
        raise _naming(err, path) from None
    try:
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"encoding": "utf-8"})) as f:
            write(f)
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        # mkstemp makes the temp file 0600: give it the mode the file would have had if written
        # in place (the old file's, or the umask's default), so a shared model stays readable
        os.chmod(tmp, _target_mode(path))
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(err, OSError):
            raise _naming(err, path) from None
        raise
    return path


def _target_mode(path: Path) -> int:
    """The permission bits of ``path`` if it exists, else ``0o666`` less the process umask."""
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except FileNotFoundError:
        mask = os.umask(0)  # the umask can only be read by setting it: put it straight back
        os.umask(mask)
        return 0o666 & ~mask


def _naming(err: OSError, path: Path) -> OSError:
    """``err`` naming the target ``path`` where it names no file or only a temp file (a full
    disk, a read-only folder), so that the user is told which file could not be written."""
    name = None if err.filename is None else os.path.basename(os.fsdecode(err.filename))
    if err.errno is not None and (name is None or name.startswith(f".{path.name}.")):
        return OSError(err.errno, err.strerror, str(path))
    return err


def remove_stale_temps(folder, name: str) -> list[Path]:
    """Delete the temp files :func:`atomic_write` left beside ``folder/name`` when its process
    was killed mid-write (``.NAME.*.tmp``); returns those removed. Call it only while no other
    process writes ``name`` (e.g. holding the folder's lock)."""
    removed = []
    for tmp in Path(folder).glob(f".{name}.*.tmp"):
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
            removed.append(tmp)
    return removed


def atomic_write_text(path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; see :func:`atomic_write`."""
    return atomic_write(path, lambda f: f.write(text), binary=False)


class LockedError(OSError):
    """:func:`file_lock` with ``blocking=False`` found the lock held by another process."""


@contextlib.contextmanager
def file_lock(path, blocking: bool = True) -> Iterator[None]:
    """Hold an exclusive lock on ``path`` (a file, created if missing, or on POSIX an existing
    folder) for the ``with`` block: ``flock`` on POSIX, ``msvcrt.locking`` on Windows.

    Processes on one machine (e.g. the ranks of a ``torchrun`` job) serialise on it; the lock
    is released when the block exits or the process dies. With ``blocking=False`` a lock held
    elsewhere raises :class:`LockedError` at once instead of waiting.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # a folder is locked through its own descriptor (POSIX), leaving no lock file in it
    fd = os.open(path, os.O_RDONLY) if path.is_dir() else os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            import fcntl
        except ImportError:  # Windows: a byte-range lock on the file's first byte
            import msvcrt

            try:
                msvcrt.locking(fd, msvcrt.LK_LOCK if blocking else msvcrt.LK_NBLCK, 1)
            except OSError:
                raise LockedError(errno.EAGAIN, "locked by another process", str(path)) from None
            try:
                yield
            finally:
                os.lseek(fd, 0, os.SEEK_SET)
                msvcrt.locking(fd, msvcrt.LK_UNLCK, 1)
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_EX if blocking else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise LockedError(errno.EAGAIN, "locked by another process", str(path)) from None
        try:
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
