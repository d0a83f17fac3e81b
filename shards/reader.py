"""Read thickgen shards back (for the trainer, ``thickgen verify`` and tools).

Torch-free: samples come out as numpy arrays (see :func:`shards.schema.decode_sample`)::

    {"__key__": "mug_1a2b_003", "__url__": ".../train-000000.tar",
     "rgb": (H, W, 3) uint8, "mask": (H, W) uint8, "thick": (T, T) float32,
     "target": (G, G) float32, "thick19": same array as target, "grid": 19,
     "meta": {...}}

Two entry points:

* :func:`iter_samples` -- a plain, ordered iterator over a split (manifest order, tar order).
* :func:`open_split` -- a ``webdataset.WebDataset`` pipeline with shard/sample shuffling,
  resampling, epoch length and node/worker splitting, to wrap in a DataLoader.

Damaged data
------------
Every read error is a :class:`ShardError` (a ``ValueError``) naming the shard, the sample key
when one is known, the reason, and how many samples it cost (``lost``, from the manifest's
shard length). :func:`read_shards` is a webdataset-style stage with a ``handler=`` error policy
(webdataset's convention: the handler gets the exception and returns True to go on, False to
stop, or raises); it also reports a shard that ends early without a tar error (``tarfile``
stops silently at an invalid header) by comparing the samples read with the manifest.
:class:`SkipLog` is a handler that records each error and goes on, for callers that count
skipped samples (``train_geometry.data`` ships the records back from loader workers).
"""

from __future__ import annotations

import logging
import os
import tarfile
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional

from .manifest import split_info, split_urls
from .schema import decode_sample

__all__ = ["open_split", "iter_samples", "iter_raw_samples", "split_urls", "split_info",
           "num_samples", "ShardError", "SkipLog", "read_shards", "reraise"]

log = logging.getLogger(__name__)


class ShardError(ValueError):
    """Damaged shard data: ``str()`` is one line naming the shard (and key) and the reason.

    Attributes
    ----------
    path : str
        The shard.
    reason : str
        What is wrong (``corrupt tar (unexpected end of data)``, ``file is missing``...).
    key : str or None
        The sample concerned, when known.
    lost : int or None
        Samples this error cost (1 for one bad sample; for a shard that cannot be read to its
        end, the manifest's length minus the samples read), when known.
    """

    def __init__(self, path: str, reason: str, key: Optional[str] = None,
                 lost: Optional[int] = None):
        self.path, self.reason, self.key, self.lost = path, reason, key, lost
        super().__init__(self._message())

    def _message(self) -> str:
        where = self.path + (f": sample {self.key}" if self.key else "")
        return f"{where}: {self.reason}"

    def __str__(self) -> str:  # ``lost`` may be filled in after construction
        return self._message()

    def __reduce__(self):     # picklable across DataLoader workers
        return (type(self), (self.path, self.reason, self.key, self.lost))

    def to_dict(self) -> Dict[str, Any]:
        return {"shard": self.path, "key": self.key, "reason": self.reason, "lost": self.lost}


def reraise(exn):
    """webdataset's default policy: re-raise."""
    raise exn


class SkipLog:
    """A ``handler=`` that records every :class:`ShardError` and goes on.

    ``records`` holds one :meth:`ShardError.to_dict` per error; :meth:`drain` returns them
    and starts a new list. Anything other than a ``ShardError`` is re-raised: only damaged
    data is skipped, never a bug or an environment fault.
    """

    def __init__(self):
        self.records: List[Dict[str, Any]] = []

    def __call__(self, exn) -> bool:
        if not isinstance(exn, ShardError):
            raise exn
        self.records.append(exn.to_dict())
        return True

    def drain(self) -> List[Dict[str, Any]]:
        out, self.records = self.records, []
        return out


def _os_reason(exc: OSError) -> str:
    if isinstance(exc, FileNotFoundError):
        return "file is missing"
    return exc.strerror or str(exc)


def num_samples(directory: str, split: str = "train") -> int:
    """Number of samples of a split, from the manifest."""
    return int(split_info(directory, split)["num_samples"])


def open_split(directory: str, split: str = "train", *, shuffle: bool = False, seed: int = 0,
               epoch: int = 0, shuffle_buffer: int = 1000, shard_shuffle_buffer: int = 100,
               resampled: bool = False, epoch_length: Optional[int] = None,
               nodesplitter: Optional[Callable] = None,
               workersplitter: Optional[Callable] = None, decode: bool = True,
               handler: Optional[Callable] = None, empty_check: bool = False):
    """A webdataset pipeline over one split.

    Parameters
    ----------
    directory : str
        Folder with ``_info.json`` and the shards.
    split : str
        Split name in the manifest (``"train"``, ``"val"``...).
    shuffle : bool
        Shuffle shard order and samples (buffer ``shuffle_buffer``), seeded with
        ``seed + epoch`` (deterministic for a fixed seed, epoch and worker layout).
    resampled : bool
        Draw shards with replacement, forever; use ``epoch_length`` to end an epoch.
        The usual choice for multi-rank training (equal sample counts per rank).
    epoch_length : int, optional
        Samples per epoch (``.with_epoch``), per worker/rank as webdataset counts them.
    nodesplitter, workersplitter : callables, optional
        Defaults ``webdataset.split_by_node`` and ``webdataset.split_by_worker`` (shards are
        split, so give each rank/worker at least one shard, or use ``resampled=True``).
    decode : bool
        Decode into numpy arrays (:func:`shards.schema.decode_sample`); otherwise raw bytes.
    handler : callable, optional
        webdataset error handler (default: re-raise).

    Returns
    -------
    webdataset.WebDataset
    """
    import webdataset as wds

    urls = split_urls(directory, split)
    if not urls:
        raise ValueError(f"{directory}: split {split!r} has no shards")
    s = int(seed) + int(epoch)
    kwargs: Dict[str, Any] = dict(
        resampled=bool(resampled),
        shardshuffle=(int(shard_shuffle_buffer) if (shuffle and not resampled) else False),
        nodesplitter=nodesplitter or wds.split_by_node,
        workersplitter=workersplitter or wds.split_by_worker,
        empty_check=empty_check,
        seed=s,
    )
    if handler is not None:
        kwargs["handler"] = handler
    ds = wds.WebDataset(urls, **kwargs)
    if shuffle:
        ds = ds.shuffle(int(shuffle_buffer), seed=s)
    if decode:
        ds = ds.map(decode_sample, handler=handler) if handler else ds.map(decode_sample)
    if epoch_length is not None:
        ds = ds.with_epoch(int(epoch_length))
    return ds


def iter_raw_samples(path: str, fields: Optional[Iterable[str]] = None
                     ) -> Iterator[Dict[str, Any]]:
    """Raw samples (``__key__``, ``__url__``, field -> bytes) of one tar, in order.

    Plain ``tarfile`` grouping of consecutive members by key (the writer's layout). With
    ``fields``, only those members are read (a sample holding none of them comes out with
    just its key and url), which spares reading the images for metadata-only tools. Raises
    :class:`ShardError` (a ``ValueError``) naming the file on a missing, unreadable, empty or
    corrupt tar, or a member name without a field extension; the samples before the damage
    have been yielded by then.
    """
    cur: Optional[Dict[str, Any]] = None
    member = None
    wanted = None if fields is None else frozenset(fields)
    try:
        with tarfile.open(path, "r:") as tf:
            for ti in tf:
                member = ti.name
                if not ti.isfile():
                    continue
                base = os.path.basename(ti.name)
                if "." not in base:
                    raise ShardError(path, f"member {ti.name!r} has no field extension")
                key, field = base.split(".", 1)
                if cur is None or cur["__key__"] != key:
                    if cur is not None:
                        yield cur
                    cur = {"__key__": key, "__url__": path}
                if field in cur:
                    raise ShardError(path, f"field {field!r} twice", key=key)
                if wanted is None or field in wanted:
                    cur[field] = tf.extractfile(ti).read()
    except tarfile.TarError as exc:
        reason = str(exc) or type(exc).__name__
        if member is None:
            reason = f"not a readable tar ({reason})"
        else:
            reason = f"corrupt tar ({reason}) at or after member {member!r}"
        raise ShardError(path, reason) from exc
    except OSError as exc:
        raise ShardError(path, _os_reason(exc)) from exc
    if cur is not None:
        yield cur


def read_shards(src, lengths: Optional[Dict[str, int]] = None, handler: Callable = reraise,
                fields: Optional[Iterable[str]] = None):
    """Stage: ``dict(url=..., [length=...])`` stream -> raw samples, with a ``handler=`` policy.

    Parameters
    ----------
    src : iterable of dicts
        ``url`` (shard path) and optionally ``length`` (the manifest's sample count).
    lengths : dict, optional
        url -> manifest sample count, for items without ``length``.
    handler : callable
        Called with a :class:`ShardError` when a shard cannot be read to its end (``lost`` =
        manifest length - samples read) or holds another number of samples than the manifest
        lists; returns True to go on with the next shard, False to stop, or raises.
    fields : iterable of str, optional
        Read only these members (see :func:`iter_raw_samples`).
    """
    lengths = lengths or {}
    for item in src:
        url = item["url"]
        want = item.get("length", lengths.get(url))
        n = 0
        try:
            for raw in iter_raw_samples(url, fields):
                n += 1
                yield raw
        except ShardError as exn:
            if exn.lost is None and want is not None:
                exn.lost = max(1, int(want) - n)
            if not handler(exn):
                return
            continue
        if want is not None and n != int(want):
            reason = f"{n} samples, the manifest lists {int(want)}"
            if n < int(want):
                reason += " (damaged tar: reading stopped early)"
            exn = ShardError(url, reason, lost=max(0, int(want) - n))
            if not handler(exn):
                return


def iter_samples(directory: str, split: str = "train", *, decode: bool = True
                 ) -> Iterator[Dict[str, Any]]:
    """All samples of a split in manifest order (no shuffling, single process)."""
    for url in split_urls(directory, split):
        for raw in iter_raw_samples(url):
            yield decode_sample(raw) if decode else raw
