"""Atomic file writes, and one message for a full disk.

:func:`atomic_write` is the one way thickgen writes a whole file: into a hidden temporary file
beside the destination (``.{name}.{pid}.tmp``), flushed, fsynced, then moved into place with
:func:`os.replace`, so readers see the old file or the new one, never half of one. On any
error the temporary file is removed; a full disk (``ENOSPC``, ``EDQUOT``) is raised as
:class:`DiskFullError`, whose message is ``no space left on device: PATH``.

:class:`AtomicFile` is the same write held open over many calls (the tar writer of
:mod:`shards.writer` streams a shard into it, then commits or aborts); :func:`write_bytes`
and :func:`write_json` are the one-call forms.

:func:`append_bytes` appends to a log (``metrics.csv``) all or nothing: a failed append is
truncated back, so a full disk never leaves half a row.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import uuid
from typing import Iterator, Optional

__all__ = ["DiskFullError", "is_disk_full", "temp_path", "AtomicFile", "atomic_write",
           "write_bytes", "write_json", "append_bytes"]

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


def temp_path(path: str, unique: bool = False) -> str:
    """The hidden temporary name used while ``path`` is being written by this process
    (``.{name}.{pid}.tmp``; with ``unique``, ``.{name}.{pid}.{random}.tmp`` so threads of one
    process writing the same path never share a temporary)."""
    d, name = os.path.split(os.path.abspath(os.fspath(path)))
    tag = f"{os.getpid()}.{uuid.uuid4().hex}" if unique else f"{os.getpid()}"
    return os.path.join(d, f".{name}.{tag}.tmp")


def _remove(path: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.remove(path)


def _reraise(exc: OSError, path: str):
    """Raise ``exc``, as a :class:`DiskFullError` for ``path`` when it means a full disk."""
    if is_disk_full(exc) and not isinstance(exc, DiskFullError):
        raise DiskFullError(path) from exc
    raise exc


class AtomicFile:
    """A file written under a hidden temporary name and moved over ``path`` on
    :meth:`commit` (flush, fsync, :func:`os.replace`); :meth:`abort` drops it.

    Parameters
    ----------
    path : str or PathLike
        Destination; its folder must exist.
    mode : {'wb', 'w'}
        Binary, or text (``encoding`` defaults to UTF-8).
    fsync : bool
        fsync the data before the rename (durable after a crash).
    unique : bool
        A temporary name unique to this call (see :func:`temp_path`).

    Attributes
    ----------
    path, tmp : str
        The destination and the temporary file.
    file : file object
        Where to write.
    """

    def __init__(self, path, mode: str = "wb", *, encoding: Optional[str] = None,
                 newline: Optional[str] = None, fsync: bool = True, unique: bool = False):
        if mode not in ("w", "wb"):
            raise ValueError(f"atomic_write mode must be 'w' or 'wb', got {mode!r}")
        self.path = os.fspath(path)
        self.tmp = temp_path(self.path, unique=unique)
        self.fsync = fsync
        kw = {} if mode == "wb" else {"encoding": encoding or "utf-8", "newline": newline}
        try:
            self.file = open(self.tmp, mode, **kw)
        except OSError as exc:
            _reraise(exc, self.path)

    def seal(self) -> None:
        """Flush, fsync and close the temporary file (its bytes are final; nothing is
        visible at ``path`` yet). :meth:`commit` seals first if this was not called.

        Raises :class:`DiskFullError` on a full disk (then call :meth:`abort`)."""
        if self.file.closed:
            return
        try:
            self.file.flush()
            if self.fsync:
                os.fsync(self.file.fileno())
            self.file.close()
        except OSError as exc:
            _reraise(exc, self.path)

    def commit(self) -> str:
        """Seal the file (:meth:`seal`) and move it into place; returns ``path``.

        Raises :class:`DiskFullError` on a full disk (then call :meth:`abort`)."""
        self.seal()
        try:
            os.replace(self.tmp, self.path)
        except OSError as exc:
            _reraise(exc, self.path)
        return self.path

    def abort(self) -> None:
        """Close and remove the temporary file (also after a failed write or commit)."""
        try:
            self.file.close()
        except OSError:  # flushing the rest failed (ENOSPC): the file is dropped anyway
            pass
        _remove(self.tmp)


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb", *, encoding: Optional[str] = None,
                 newline: Optional[str] = None, fsync: bool = True,
                 unique: bool = False) -> Iterator:
    """Context manager yielding a file object whose content replaces ``path`` on success
    (an :class:`AtomicFile`; same parameters).

    Raises
    ------
    DiskFullError
        The device is full; the temporary file has been removed and ``path`` is unchanged.
    """
    af = AtomicFile(path, mode, encoding=encoding, newline=newline, fsync=fsync, unique=unique)
    done = False
    try:
        try:
            yield af.file
        except OSError as exc:
            _reraise(exc, af.path)
        af.commit()
        done = True
    finally:
        if not done:
            af.abort()


def write_bytes(path, data: bytes, fsync: bool = True) -> str:
    """Write ``data`` to ``path`` atomically (:func:`atomic_write`); returns ``path``."""
    with atomic_write(path, "wb", fsync=fsync) as f:
        f.write(data)
    return os.fspath(path)


def write_json(path, obj, *, indent: Optional[int] = 1, end: str = "") -> str:
    """Write ``obj`` as JSON (sorted keys, ``indent``, then ``end``) atomically; returns
    ``path``."""
    with atomic_write(path, "w") as f:
        json.dump(obj, f, sort_keys=True, indent=indent)
        f.write(end)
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
