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
"""

from __future__ import annotations

import logging
import os
import tarfile
from typing import Any, Callable, Dict, Iterator, List, Optional

from .manifest import read_manifest, split_info, split_urls
from .schema import decode_sample

__all__ = ["open_split", "iter_samples", "iter_raw_samples", "split_urls", "split_info",
           "num_samples"]

log = logging.getLogger(__name__)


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


def iter_raw_samples(path: str) -> Iterator[Dict[str, Any]]:
    """Raw samples (``__key__``, ``__url__``, field -> bytes) of one tar, in order.

    Plain ``tarfile`` grouping of consecutive members by key (the writer's layout);
    raises ``ValueError`` naming the file on a corrupt tar or a member name without a
    field extension.
    """
    cur: Optional[Dict[str, Any]] = None
    try:
        with tarfile.open(path, "r:") as tf:
            for ti in tf:
                if not ti.isfile():
                    continue
                base = os.path.basename(ti.name)
                if "." not in base:
                    raise ValueError(f"{path}: member {ti.name!r} has no field extension")
                key, field = base.split(".", 1)
                data = tf.extractfile(ti).read()
                if cur is None or cur["__key__"] != key:
                    if cur is not None:
                        yield cur
                    cur = {"__key__": key, "__url__": path}
                if field in cur:
                    raise ValueError(f"{path}: sample {key!r} has field {field!r} twice")
                cur[field] = data
    except tarfile.TarError as exc:
        raise ValueError(f"{path}: corrupt tar ({exc})") from exc
    if cur is not None:
        yield cur


def iter_samples(directory: str, split: str = "train", *, decode: bool = True
                 ) -> Iterator[Dict[str, Any]]:
    """All samples of a split in manifest order (no shuffling, single process)."""
    for url in split_urls(directory, split):
        for raw in iter_raw_samples(url):
            yield decode_sample(raw) if decode else raw


def splits(directory: str) -> List[str]:
    """Split names in the manifest."""
    return sorted(read_manifest(directory)["splits"])
