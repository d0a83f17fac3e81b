"""Check a shard folder against its manifest and the sample schema.

:func:`verify_split` re-hashes every shard listed in ``_info.json``, counts its samples,
decodes and validates each one (:func:`shards.schema.validate_sample`), and checks that keys
are unique across the split, that the manifest's sample counts add up, and that no stray
``{split}-*.tar`` files or temporary files are lying around.
"""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from .manifest import parse_shard_name, read_manifest
from .reader import iter_raw_samples
from .schema import SchemaError, validate_sample
from .writer import sha256_file

__all__ = ["SplitReport", "verify_split", "verify_dataset"]


@dataclass
class SplitReport:
    """Result of :func:`verify_split`; ``ok`` when ``problems`` is empty."""

    split: str
    shards: int = 0
    samples: int = 0
    bytes: int = 0
    complete: Optional[bool] = None
    planned_shards: Optional[int] = None
    problems: List[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> Dict[str, Any]:
        return {"split": self.split, "shards": self.shards, "samples": self.samples,
                "bytes": self.bytes, "complete": self.complete,
                "planned_shards": self.planned_shards, "ok": self.ok,
                "problems": list(self.problems)}


def verify_split(directory: str, split: str, *, deep: bool = True, checksum: bool = True,
                 require_complete: bool = True, max_problems: int = 50) -> SplitReport:
    """Verify one split.

    Parameters
    ----------
    deep : bool
        Decode and validate every sample (otherwise only count members and keys).
    checksum : bool
        Compare each shard's sha256 with the manifest.
    require_complete : bool
        Report a problem when the manifest says shards of the plan are missing.
    """
    m = read_manifest(directory)
    rep = SplitReport(split)
    if split not in m["splits"]:
        rep.problems.append(f"manifest has no split {split!r} (has {sorted(m['splits'])})")
        return rep
    info = m["splits"][split]
    tg = info.get("thickgen", {})
    rep.complete = tg.get("complete")
    rep.planned_shards = tg.get("planned_shards")
    if require_complete and rep.complete is False:
        rep.problems.append(f"split {split!r} is incomplete: {len(info['filenames'])} of "
                            f"{rep.planned_shards} planned shards present (rerun generate)")
    names = list(info["filenames"])
    lengths = list(info.get("shard_lengths", []))
    shas = list(info.get("sha256", [None] * len(names)))
    if len(lengths) != len(names) or len(shas) != len(names):
        rep.problems.append("manifest: filenames, shard_lengths and sha256 differ in length")
    if sum(lengths) != info.get("num_samples"):
        rep.problems.append(f"manifest: num_samples {info.get('num_samples')} != sum of "
                            f"shard_lengths {sum(lengths)}")
    keys_seen: Dict[str, str] = {}
    for name, length, sha in zip(names, lengths, shas):
        path = os.path.join(directory, name)
        if not os.path.isfile(path):
            rep.problems.append(f"{name}: listed in the manifest but missing")
            continue
        rep.shards += 1
        rep.bytes += os.path.getsize(path)
        if checksum and sha and sha256_file(path) != sha:
            rep.problems.append(f"{name}: sha256 differs from the manifest")
        n = 0
        try:
            for raw in iter_raw_samples(path):
                n += 1
                k = raw["__key__"]
                if k in keys_seen:
                    rep.problems.append(f"{name}: duplicate key {k!r} (also in {keys_seen[k]})")
                keys_seen[k] = name
                if deep:
                    try:
                        validate_sample(raw, rgb_size=tg.get("rgb_size"),
                                        thickness_size=tg.get("thickness_size"),
                                        grid=tg.get("grid"))
                    except SchemaError as exc:
                        rep.problems.append(f"{name}: {exc}")
                if len(rep.problems) >= max_problems:
                    break
        except ValueError as exc:
            rep.problems.append(str(exc))
        rep.samples += n
        if n != length:
            rep.problems.append(f"{name}: {n} samples, manifest says {length}")
        if len(rep.problems) >= max_problems:
            rep.problems.append("... (stopping after too many problems)")
            break
    listed = set(names)
    for path in sorted(glob.glob(os.path.join(directory, f"{split}-*.tar"))):
        nm = os.path.basename(path)
        if parse_shard_name(nm) and nm not in listed:
            rep.problems.append(f"{nm}: shard file not in the manifest (stale or unfinished run)")
    tmps = glob.glob(os.path.join(directory, f".{split}-*.tmp"))
    if tmps:
        rep.problems.append(f"{len(tmps)} temporary files from an interrupted writer "
                            f"(e.g. {os.path.basename(tmps[0])}); rerun generate to clean up")
    return rep


def verify_dataset(directory: str, splits: Optional[List[str]] = None, **kwargs) -> List[SplitReport]:
    """:func:`verify_split` for the given splits (default: all in the manifest)."""
    m = read_manifest(directory)
    return [verify_split(directory, s, **kwargs) for s in (splits or sorted(m["splits"]))]
