"""Atomic file writes, and one message for a full disk.

:func:`atomic_write` is the one way thickgen writes a whole file: into a hidden temporary file
beside the destination (``.{name}.{pid}.tmp``), flushed, fsynced, then moved into place with
:func:`os.replace`, so readers see the old file or the new one, never half of one. On any
error the temporary file is removed; a full disk (``ENOSPC``, ``EDQUOT``) is raised as
:class:`DiskFullError`, whose message is ``no space left on device: PATH``.

:func:`append_bytes` appends to a log (``metrics.csv``) all or nothing: a failed append is
truncated back, so a full disk never leaves half a row.
"""

from __future__ import annotations

import contextlib
import errno
import os
from typing import Iterator, Optional

__all__ = ["DiskFullError", "is_disk_full", "temp_path", "atomic_write", "write_bytes",
           "append_bytes"]

_DISK_FULL = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}


class DiskFullError(OSError):
    """No space left on the device holding ``path`` (``str()``: ``no space left on device:
    PATH``)."""

    def __init__(self, path: str):
        super().__init__(errno.ENOSPC, "no space left on device", os.fspath(path))

    def __str__(self) -> str:
        return f"no space left on device: {self.filename}"

    def __reduce__(self):
        return (type(self), (self.filename,))


def is_disk_full(exc: BaseException) -> bool:
    """True for an ``OSError`` meaning the disk (or the quota) is full."""
    return isinstance(exc, OSError) and exc.errno in _DISK_FULL


def temp_path(path: str) -> str:
    """The hidden temporary name used while ``path`` is being written by this process."""
    d, name = os.path.split(os.path.abspath(os.fspath(path)))
    return os.path.join(d, f".{name}.{os.getpid()}.tmp")


def _remove(path: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.remove(path)


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb", *, encoding: Optional[str] = None,
                 newline: Optional[str] = None, fsync: bool = True) -> Iterator:
    """Context manager yielding a file object whose content replaces ``path`` on success.

    Parameters
    ----------
    path : str or PathLike
        Destination; its folder must exist.
    mode : str
        ``"wb"`` or ``"w"`` (text; ``encoding`` defaults to UTF-8).
    fsync : bool
        fsync the data before the rename (durable after a crash).

    Raises
    ------
    DiskFullError
        The device is full; the temporary file has been removed and ``path`` is unchanged.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write mode must be 'w' or 'wb', got {mode!r}")
    path = os.fspath(path)
    tmp = temp_path(path)
    done = False
    try:
        kw = {} if mode == "wb" else {"encoding": encoding or "utf-8", "newline": newline}
        with open(tmp, mode, **kw) as f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.replace(tmp, path)
        done = True
    except OSError as exc:
        if is_disk_full(exc) and not isinstance(exc, DiskFullError):
            raise DiskFullError(path) from exc
        raise
    finally:
        if not done:
            _remove(tmp)


def write_bytes(path, data: bytes, fsync: bool = True) -> str:
    """Write ``data`` to ``path`` atomically (:func:`atomic_write`); returns ``path``."""
    with atomic_write(path, "wb", fsync=fsync) as f:
        f.write(data)
    return os.fspath(path)


def append_bytes(path, data: bytes) -> None:
    """Append ``data`` to ``path`` (created when missing), all or nothing.

    A failed write (a full disk, ``DiskFullError``) is truncated back to the old length.
    """
    path = os.fspath(path)
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        size = os.fstat(fd).st_size
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
        except OSError as exc:
            os.ftruncate(fd, size)
            if is_disk_full(exc):
                raise DiskFullError(path) from exc
            raise
    finally:
        os.close(fd)
