"""Locks on an output folder: one run per shard, one manifest writer at a time.

* :class:`ShardLocks` -- a run holds an exclusive POSIX record lock (``fcntl.lockf``) on
  byte ``i`` of ``_state/{split}.lock`` for every shard ``i`` it builds, for as long as it
  runs. A second run on any of those shards refuses at once (:class:`ShardsBusy`, naming
  the shards and the other run's pid); runs on disjoint ``--shard-range`` s of one folder
  (the SLURM array pattern) lock disjoint bytes and run side by side. The kernel drops
  the locks when the holder dies, even by ``kill -9``, so a stale lock cannot block a
  resume. One file descriptor per run, whatever the number of shards.
* :func:`manifest_lock` -- an exclusive ``fcntl.flock`` on ``_state/manifest.lock``
  around rebuilding ``_info.json``, so concurrent runs finishing together never write
  a manifest that misses the other's shards.

Record locks belong to a process (two runs inside one process do not exclude each
other) and work on local file systems and on NFS with lockd.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import struct
from typing import Iterator, List, Optional, Sequence

from thickgen.runstate import state_dir

__all__ = ["ShardLocks", "ShardsBusy", "manifest_lock"]

log = logging.getLogger(__name__)


class ShardsBusy(ValueError):
    """Another run is generating some of the shards this run was asked for."""


def _holder(fd: int, index: int) -> Optional[int]:
    """Pid of the process holding byte ``index`` (F_GETLK), or None."""
    try:
        fmt = "hhqqi"  # struct flock on Linux: l_type, l_whence, l_start, l_len, l_pid
        req = struct.pack(fmt, fcntl.F_WRLCK, os.SEEK_SET, index, 1, 0)
        got = struct.unpack(fmt, fcntl.fcntl(fd, fcntl.F_GETLK, req))
    except (OSError, struct.error):
        return None
    return got[4] if got[0] != fcntl.F_UNLCK and got[4] > 0 else None


def _ranges(names: Sequence[str]) -> str:
    return names[0] if len(names) == 1 else f"{names[0]} .. {names[-1]} ({len(names)} shards)"


class ShardLocks:
    """Exclusive locks on some shards of one split of an output folder.

    Parameters
    ----------
    out : str
        The output folder (``_state`` must exist).
    split : str

    Examples
    --------
    >>> locks = ShardLocks(out, "train")                       # doctest: +SKIP
    >>> locks.acquire([(0, "train-000000.tar"), (1, "train-000001.tar")])
    >>> locks.release()
    """

    def __init__(self, out: str, split: str):
        self.path = os.path.join(state_dir(out), f"{split}.lock")
        self.out = out
        self._fd: Optional[int] = None

    def acquire(self, shards: Sequence[tuple]) -> None:
        """Lock ``(index, name)`` pairs, all or none; :class:`ShardsBusy` if any is held."""
        if self._fd is None:
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        busy: List[tuple] = []
        for index, name in shards:
            try:
                fcntl.lockf(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB, 1, int(index))
            except OSError as exc:
                if exc.errno in (errno.EACCES, errno.EAGAIN):  # held by another process
                    busy.append((index, name))
                    continue
                # no record locks here (NFS without lockd): run unguarded, say so once
                log.warning("%s: cannot lock shards (%s); concurrent runs on this folder are "
                            "not detected", self.path, exc.strerror or exc)
                break
        if busy:
            pids = sorted({p for p in (_holder(self._fd, i) for i, _ in busy) if p})
            self.release()
            who = f" (pid {', '.join(map(str, pids))})" if pids else ""
            raise ShardsBusy(f"{self.out}: {_ranges([n for _, n in busy])} are being generated "
                             f"by another run{who}; wait for it to finish, or give this run a "
                             f"--shard-range disjoint from the other's")

    def release(self) -> None:
        """Drop every lock of this object (closing the descriptor drops them)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "ShardLocks":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


@contextlib.contextmanager
def manifest_lock(out: str) -> Iterator[None]:
    """Hold an exclusive lock on ``out``'s manifest while the block runs (waits for it)."""
    fd = os.open(os.path.join(state_dir(out), "manifest.lock"), os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError as exc:  # no locks on this file system: rebuild unguarded
            log.warning("%s: cannot lock the manifest (%s)", out, exc.strerror or exc)
        yield
    finally:
        os.close(fd)
