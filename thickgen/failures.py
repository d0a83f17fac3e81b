"""Bad models: the load error, the denylist and the failures log.

A model that cannot be loaded never stops a run. Loading raises
:class:`MeshLoadError` (the file and the reason); the generator catches it,
appends one line to the failures log (``failures.jsonl``) and moves on.

* **Denylist** -- a text file users extend by hand, one model per line::

      # id            reason
      1a2b3c4d5e6f    flipped faces, thickness meaningless
      mug_0003        (any text after the first run of blanks is the reason)

  Blank lines and lines starting with ``#`` are ignored. An id may be written
  as ``SOURCE_KIND/ID`` (``shapenet/1a2b...``) to apply to one source kind
  only. Denylisted models are left out of :meth:`Source.records`.

* **Failures log** -- JSON lines, one object per failure::

      {"id": "...", "stage": "load", "error": "...", "path": "...",
       "source": "...", "time": "2026-12-12T09:00:00Z"}

  Each line is written with a single ``os.write`` on a file opened with
  ``O_APPEND``, so concurrent workers never interleave partial lines on a
  local file system. Readers skip a torn last line.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import time
from dataclasses import dataclass
from typing import Dict, Iterable, List, Optional, Union

__all__ = [
    "MeshLoadError",
    "NodeFault",
    "node_fault",
    "exc_chain",
    "Failure",
    "read_denylist",
    "append_denylist",
    "FailureLog",
]

log = logging.getLogger(__name__)

PathLike = Union[str, os.PathLike]


class MeshLoadError(Exception):
    """A model could not be loaded or prepared.

    Parameters
    ----------
    path : str
        The file (or model folder) at fault.
    reason : str
        Why, in words (``"zero vertices"``, ``"timed out after 30 s"``...).
    stage : str
        Where it failed: ``"discover"``, ``"load"``, ``"prepare"``,
        ``"cache"``, ``"timeout"``.
    """

    def __init__(self, path, reason: str, stage: str = "load"):
        self.path = str(path)
        self.reason = str(reason)
        self.stage = str(stage)
        super().__init__(f"{self.path}: {self.reason}")

    def __reduce__(self):  # picklable across joblib workers
        return (type(self), (self.path, self.reason, self.stage))


class NodeFault(Exception):
    """The machine, not the model, is at fault: the run must stop.

    Raised for environment errors -- a renderer that cannot render a known-good solid (no
    OpenGL context, a missing GL library), ``ImportError``, ``MemoryError``, a full disk or
    quota (``ENOSPC``, ``EDQUOT``, ``EFBIG``), a read-only or vanished output folder. The
    generator never commits a shard built under one, never writes one to
    ``failures.jsonl`` or a denylist, and exits non-zero; rerunning on a healthy node
    resumes.

    Parameters
    ----------
    reason : str
        One line for the user (``"no space left on device: /data/out"``).
    """

    def __init__(self, reason: str):
        self.reason = str(reason)
        super().__init__(self.reason)

    def __reduce__(self):  # picklable across joblib workers
        return (type(self), (self.reason,))


# errno -> words; these say nothing about a model (classified by errno, never by message)
_NODE_ERRNOS = {
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EFBIG: "file too large for this file system or the process's file size limit",
    errno.EROFS: "read-only file system",
    errno.ENOMEM: "out of memory",
    errno.EMFILE: "too many open files in this process",
    errno.ENFILE: "too many open files on this system",
}


def exc_chain(exc: BaseException):
    """``exc`` and its causes / contexts, outermost first (each once)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = exc.__cause__ or exc.__context__


def node_fault(exc: BaseException, path: str = "") -> "NodeFault | None":
    """The :class:`NodeFault` behind ``exc`` (or anything in its cause chain), else None.

    Classified by exception type and ``errno`` only: :class:`NodeFault`, ``MemoryError``,
    ``ImportError`` (a library missing on this node), ``OSError`` with ``ENOSPC``,
    ``EDQUOT``, ``EFBIG``, ``EROFS``, ``ENOMEM``, ``EMFILE`` or ``ENFILE``. A model's load
    timeout (:class:`MeshLoadError` with stage ``"timeout"``) is not one.
    """
    for e in exc_chain(exc):
        if isinstance(e, NodeFault):
            return e
        if isinstance(e, MeshLoadError) and e.stage == "timeout":
            return None
        if isinstance(e, MemoryError):
            return NodeFault(f"out of memory ({type(e).__name__}{': ' + str(e) if str(e) else ''})")
        if isinstance(e, ImportError):
            return NodeFault(f"cannot import a library on this node ({type(e).__name__}: {e})")
        if isinstance(e, OSError) and e.errno in _NODE_ERRNOS:
            where = e.filename or path
            return NodeFault(f"{_NODE_ERRNOS[e.errno]}: {where}" if where
                             else _NODE_ERRNOS[e.errno])
    return None


@dataclass(frozen=True)
class Failure:
    """One recorded failure (see :class:`FailureLog`)."""

    id: str
    stage: str
    error: str
    path: str = ""
    source: str = ""
    time: str = ""

    def to_dict(self) -> dict:
        return {"id": self.id, "stage": self.stage, "error": self.error,
                "path": self.path, "source": self.source, "time": self.time}


def _utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def read_denylist(paths: Union[None, PathLike, Iterable[PathLike]],
                  source_kind: Optional[str] = None) -> Dict[str, str]:
    """Read one or more denylist files.

    Parameters
    ----------
    paths : path or list of paths or None
        Denylist files; a missing file is an error (it was asked for).
    source_kind : str, optional
        ``"shapenet"``, ``"meshes"`` or ``"solids"``: entries written as
        ``KIND/ID`` apply only to that kind.

    Returns
    -------
    dict
        ``id -> reason``.
    """
    if paths is None:
        return {}
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    out: Dict[str, str] = {}
    for path in paths:
        path = os.path.expanduser(os.fspath(path))
        if not os.path.isfile(path):
            raise ValueError(f"{path}: denylist file not found")
        with open(path, encoding="utf-8") as f:
            for lineno, line in enumerate(f, 1):
                line = line.strip()
                if not line or line.startswith("#"):
                    continue
                parts = line.split(None, 1)
                key = parts[0]
                reason = parts[1].strip() if len(parts) > 1 else "denylisted"
                if "/" in key:
                    kind, key = key.split("/", 1)
                    if source_kind is not None and kind != source_kind:
                        continue
                out[key] = reason
    return out


def _append_line(path: str, line: str) -> None:
    data = (line.rstrip("\n") + "\n").encode("utf-8")
    parent = os.path.dirname(os.path.abspath(path))
    os.makedirs(parent, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, data)  # one write per line: atomic with O_APPEND
    finally:
        os.close(fd)


def append_denylist(path: PathLike, model_id: str, reason: str) -> None:
    """Add ``model_id`` with ``reason`` to a denylist file (created if needed)."""
    if not model_id or any(c.isspace() for c in model_id):
        raise ValueError(f"denylist id must be non-empty without blanks, got {model_id!r}")
    reason = " ".join(str(reason).split()) or "denylisted"
    _append_line(os.fspath(path), f"{model_id}\t{reason}")


class FailureLog:
    """Append-only JSON-lines log of failed models (``failures.jsonl``).

    Parameters
    ----------
    path : path
        The log file; created on the first :meth:`record`.
    """

    def __init__(self, path: PathLike):
        self.path = os.fspath(path)

    def record(self, model_id: str, stage: str, error, path: str = "",
               source: str = "") -> Failure:
        """Append one failure; ``error`` may be an exception or a string."""
        if isinstance(error, MeshLoadError):
            path = path or error.path
            message = error.reason
        elif isinstance(error, BaseException):
            message = f"{type(error).__name__}: {error}"
        else:
            message = str(error)
        failure = Failure(id=str(model_id), stage=str(stage), error=message,
                          path=str(path), source=str(source), time=_utc_now())
        _append_line(self.path, json.dumps(failure.to_dict(), sort_keys=True))
        return failure

    def read(self) -> List[Failure]:
        """All failures recorded so far (a torn or garbled line is skipped)."""
        if not os.path.exists(self.path):
            return []
        out = []
        with open(self.path, encoding="utf-8", errors="replace") as f:
            for line in f:
                line = line.strip()
                if not line:
                    continue
                try:
                    d = json.loads(line)
                    out.append(Failure(**{k: str(d.get(k, "")) for k in
                                          ("id", "stage", "error", "path", "source", "time")}))
                except (ValueError, TypeError):
                    log.warning("%s: skipping unreadable line", self.path)
        return out

    def failed_ids(self) -> Dict[str, str]:
        """``id -> last error`` for every model in the log."""
        return {f.id: f.error for f in self.read()}

    def __len__(self) -> int:
        return len(self.read())
