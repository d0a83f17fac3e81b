"""The dataset manifest ``_info.json``.

The layout is the one timm's webdataset reader (``timm.data.readers.reader_wds``) reads::

    {
      "name": "thickgen",
      "splits": {
        "train": {
          "name": "train",
          "num_samples": 2000,
          "filenames": ["train-000000.tar", "train-000001.tar"],   # relative to the folder
          "shard_lengths": [1000, 1000],
          "sha256": ["<hex>", "<hex>"],                            # thickgen additions
          "bytes": [151234560, 150987776],
          "thickgen": {                                            # per split, from its config
            "schema_version": 1, "fields": ["json", "mask.png", ...],
            "rgb_size": 256, "thickness_size": 152, "grid": 19,
            "config_sha256": "...",                                # the config's fingerprint
            "planned_shards": 2, "planned_samples": 2000, "complete": true
          }
        }
      }
    }

timm ignores the extra keys. :func:`build_manifest` can also store a top-level ``"schema"``
mapping and merge ``extra`` keys, but ``thickgen generate`` writes neither (see
:func:`thickgen.generate.rebuild_manifest`). The manifest is rebuilt from the per-shard records after
every run (deterministically: no timestamps), and written atomically.
"""

from __future__ import annotations

import json
import os
import re
from typing import Any, Dict, Iterable, List, Mapping, Optional

from .atomic import write_json

__all__ = ["MANIFEST_NAME", "shard_name", "parse_shard_name", "build_manifest",
           "write_manifest", "read_manifest", "split_info", "split_urls"]

MANIFEST_NAME = "_info.json"
_SPLIT = re.compile(r"^[A-Za-z0-9_]+$")
_SHARD = re.compile(r"^([A-Za-z0-9_]+)-(\d{6,})\.tar$")


def _check_split(split: str) -> str:
    if not isinstance(split, str) or not _SPLIT.match(split):
        raise ValueError(f"split name must match [A-Za-z0-9_]+ (no '-' or '.'), got {split!r}")
    return split


def shard_name(split: str, index: int) -> str:
    """``{split}-{index:06d}.tar``."""
    index = int(index)
    if index < 0:
        raise ValueError(f"shard index must be >= 0, got {index}")
    return f"{_check_split(split)}-{index:06d}.tar"


def parse_shard_name(name: str):
    """``(split, index)`` of a shard file name, or ``None``."""
    m = _SHARD.match(os.path.basename(name))
    return (m.group(1), int(m.group(2))) if m else None


def build_manifest(entries: Iterable[Mapping[str, Any]], *, name: str = "thickgen",
                   schema: Optional[Mapping[str, Any]] = None,
                   extra: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
    """Build the manifest dict.

    Parameters
    ----------
    entries : iterable of mappings
        One per shard with ``split``, ``name`` (file name), ``count``, ``sha256``, ``size``.
        They are sorted by shard name; duplicate names are an error.
    schema, extra : mappings, optional
        Stored under ``"schema"`` / merged at the top level.
    """
    by_split: Dict[str, List[Mapping[str, Any]]] = {}
    seen = set()
    for e in entries:
        nm = e["name"]
        if nm in seen:
            raise ValueError(f"manifest: shard {nm} listed twice")
        seen.add(nm)
        by_split.setdefault(_check_split(e["split"]), []).append(e)
    splits = {}
    for split in sorted(by_split):
        es = sorted(by_split[split], key=lambda e: e["name"])
        splits[split] = {
            "name": split,
            "num_samples": int(sum(int(e["count"]) for e in es)),
            "filenames": [e["name"] for e in es],
            "shard_lengths": [int(e["count"]) for e in es],
            "sha256": [str(e["sha256"]) for e in es],
            "bytes": [int(e["size"]) for e in es],
        }
    out: Dict[str, Any] = {"name": name, "splits": splits}
    if schema is not None:
        out["schema"] = dict(schema)
    if extra:
        out.update(extra)
    return out


def write_manifest(directory: str, manifest: Mapping[str, Any]) -> str:
    """Write ``directory/_info.json`` atomically (:func:`shards.atomic.write_json`; a full
    disk raises ``DiskFullError``); returns its path."""
    path = os.path.join(directory, MANIFEST_NAME)
    return write_json(path, manifest, end="\n")


def read_manifest(directory: str) -> Dict[str, Any]:
    """Read ``directory/_info.json`` (``ValueError`` naming the file when missing or bad)."""
    path = os.path.join(directory, MANIFEST_NAME)
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no dataset manifest (is {directory} a thickgen shard folder?)")
    try:
        with open(path, encoding="utf-8") as f:
            m = json.load(f)
    except ValueError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(m, dict) or not isinstance(m.get("splits"), dict):
        raise ValueError(f"{path}: manifest has no 'splits' object")
    return m


def split_info(directory: str, split: str) -> Dict[str, Any]:
    """The manifest entry of one split (``ValueError`` listing the splits there are)."""
    m = read_manifest(directory)
    if split not in m["splits"]:
        raise ValueError(f"{os.path.join(directory, MANIFEST_NAME)}: no split {split!r} "
                         f"(has {sorted(m['splits'])})")
    return m["splits"][split]


def split_urls(directory: str, split: str) -> List[str]:
    """Absolute shard paths of a split, in manifest order."""
    info = split_info(directory, split)
    return [os.path.join(os.path.abspath(directory), f) for f in info["filenames"]]
