"""Atomic, reproducible webdataset tar shards.

A shard is a plain POSIX tar (GNU format) whose members are ``{key}.{field}`` files, grouped
by sample in the order the samples were written and, inside a sample, in sorted field order.
Every member header is fixed: mtime :data:`MTIME`, mode 0o444, uid/gid 0, uname/gname
``thickgen``. The same samples therefore always give the same bytes.

The tar is streamed into a :class:`shards.atomic.AtomicFile` (a hidden temporary file in the
destination folder, ``.{name}.{pid}.tmp``, flushed, fsynced and then moved into place with
:func:`os.replace`), so a shard is either absent or complete; a crashed writer leaves only a
temporary file, which the next run of the shard removes. Use one writer per task/process.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import tarfile
from dataclasses import dataclass
from typing import Any, Callable, Dict, Mapping, Optional

from .atomic import AtomicFile, temp_path

__all__ = ["MTIME", "ShardInfo", "ShardWriter", "write_shard", "sha256_file", "temp_path"]

log = logging.getLogger(__name__)

MTIME = 946684800  # 2000-01-01T00:00:00Z: a fixed member mtime for reproducible tars
_UNAME = "thickgen"


@dataclass(frozen=True)
class ShardInfo:
    """What was written: file name, sample count, bytes and sha256 of the whole tar."""

    path: str
    count: int
    size: int
    sha256: str

    def to_dict(self) -> Dict[str, Any]:
        return {"path": os.path.basename(self.path), "count": self.count, "size": self.size,
                "sha256": self.sha256}


def sha256_file(path: str, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


class _HashingFile(io.RawIOBase):
    """Write-through file wrapper that hashes and counts bytes."""

    def __init__(self, f):
        self._f = f
        self.hash = hashlib.sha256()
        self.size = 0

    def writable(self):
        return True

    def tell(self):
        return self.size

    def write(self, b):
        b = bytes(b)
        self._f.write(b)
        self.hash.update(b)
        self.size += len(b)
        return len(b)


class ShardWriter:
    """Write one tar shard atomically and reproducibly.

    Parameters
    ----------
    path : str
        Final shard path (``.../train-000000.tar``); its folder must exist.
    before_rename : callable, optional
        Called with the :class:`ShardInfo` once the shard's bytes are final and synced,
        before it becomes visible at ``path`` (the generator writes its done record there).

    Examples
    --------
    >>> with ShardWriter(path) as w:              # doctest: +SKIP
    ...     for sample in samples:
    ...         w.write(sample)                    # {'__key__': ..., 'rgb.png': b'...', ...}
    >>> w.info.count                               # doctest: +SKIP

    Leaving the ``with`` block normally commits (rename into place); an exception aborts
    and removes the temporary file.
    """

    def __init__(self, path: str, before_rename: Optional[Callable[[ShardInfo], None]] = None):
        self.before_rename = before_rename
        self.path = os.path.abspath(os.fspath(path))
        if not os.path.isdir(os.path.dirname(self.path)):
            raise ValueError(f"{self.path}: output folder does not exist")
        self._af = AtomicFile(self.path, "wb")
        self.tmp = self._af.tmp
        self._hf = _HashingFile(self._af.file)
        self._tar = tarfile.open(fileobj=self._hf, mode="w", format=tarfile.GNU_FORMAT)
        self._keys = set()
        self.count = 0
        self.info: Optional[ShardInfo] = None

    def write(self, sample: Mapping[str, Any]) -> None:
        """Add one sample: ``__key__`` (str) plus field -> bytes (or str)."""
        key = sample.get("__key__")
        if not isinstance(key, str) or not key or "." in key or "/" in key:
            raise ValueError(f"{self.path}: bad sample key {key!r} (non-empty, no dots or slashes)")
        if key in self._keys:
            raise ValueError(f"{self.path}: duplicate sample key {key!r}")
        fields = sorted(k for k in sample if not k.startswith("__"))
        if not fields:
            raise ValueError(f"{self.path}: sample {key!r} has no fields")
        for field in fields:
            data = sample[field]
            if isinstance(data, str):
                data = data.encode("utf-8")
            if not isinstance(data, (bytes, bytearray, memoryview)):
                raise ValueError(f"{self.path}: sample {key!r} field {field!r} must be bytes, "
                                 f"got {type(data).__name__} (encode it first)")
            data = bytes(data)
            ti = tarfile.TarInfo(f"{key}.{field}")
            ti.size = len(data)
            ti.mtime = MTIME
            ti.mode = 0o444
            ti.uid = ti.gid = 0
            ti.uname = ti.gname = _UNAME
            ti.type = tarfile.REGTYPE
            self._tar.addfile(ti, io.BytesIO(data))
        self._keys.add(key)
        self.count += 1

    def commit(self) -> ShardInfo:
        """Finish the tar and fsync it; call ``before_rename(info)`` (e.g. to write the
        record that marks the shard done, so that a process killed between the two leaves a
        record without its shard, never a visible shard without its record); rename it
        into place."""
        self._tar.close()
        self._af.seal()
        self.info = ShardInfo(self.path, self.count, self._hf.size, self._hf.hash.hexdigest())
        if self.before_rename is not None:
            self.before_rename(self.info)
        self._af.commit()
        return self.info

    def abort(self) -> None:
        """Drop the partial shard (also when the disk is full: the temporary goes)."""
        try:
            self._tar.close()
        except Exception:  # the tar may be in any state; we are discarding it anyway
            pass
        self._af.abort()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            try:
                self.commit()
            except Exception:  # e.g. ENOSPC at the final flush or fsync: leave no .tmp
                self.abort()
                raise
        else:
            self.abort()
        return False


def write_shard(path: str, samples) -> ShardInfo:
    """Write an iterable of samples to ``path`` atomically; returns :class:`ShardInfo`."""
    with ShardWriter(path) as w:
        for s in samples:
            w.write(s)
    return w.info
