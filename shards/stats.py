"""Summary statistics of a shard folder (from the manifest and the samples' metadata)."""

from __future__ import annotations

import json
from typing import Any, Dict, List, Optional

import numpy as np

from .manifest import split_info, split_urls
from .reader import ShardError, SkipLog, read_shards

__all__ = ["split_stats"]


def _quantiles(v) -> Dict[str, float]:
    if not len(v):
        return {}
    a = np.asarray(v, dtype=np.float64)
    q = np.quantile(a, [0.0, 0.5, 0.95, 1.0])
    return {"min": float(q[0]), "median": float(q[1]), "p95": float(q[2]), "max": float(q[3]),
            "mean": float(a.mean())}


def _damage_lines(records: List[Dict[str, Any]]) -> List[str]:
    """One line per damaged shard (its first reason, and how many more problems it had)."""
    by_shard: Dict[str, List[Dict[str, Any]]] = {}
    for r in records:
        by_shard.setdefault(r["shard"], []).append(r)
    lines = []
    for shard, rs in by_shard.items():
        first = str(ShardError(shard, rs[0]["reason"], rs[0]["key"]))
        lost = sum(int(r["lost"] or 0) for r in rs)
        more = f"; {len(rs) - 1} more problem(s)" if len(rs) > 1 else ""
        lines.append(first + more + (f" [{lost} sample(s) lost]" if lost else ""))
    return lines


def split_stats(directory: str, split: str, max_shards: Optional[int] = None) -> Dict[str, Any]:
    """Counts per category and distributions of thickness, coverage, layers, unresolved rays.

    Only the ``.json`` members are decoded; ``max_shards`` limits how many shards are read.
    A damaged shard (missing, empty, truncated, corrupt, foreign, fewer samples than the
    manifest lists, or undecodable metadata) does not stop the summary: ``damaged`` holds one
    line per such shard naming it and the reason, and the statistics cover what was readable
    (``samples_read`` of ``samples``).
    """
    if max_shards is not None and int(max_shards) < 1:
        raise ValueError(f"max_shards must be >= 1 (or None for all), got {max_shards}")
    info = split_info(directory, split)
    urls = split_urls(directory, split)[: max_shards or None]
    lengths = dict(zip(urls, info.get("shard_lengths", [])))
    cats: Dict[str, int] = {}
    models = set()
    tmax, tmean, cover, layers, unresolved, proj = [], [], [], [], [], {}
    n = 0
    log = SkipLog()
    for raw in read_shards([{"url": u} for u in urls], lengths, handler=log, fields=("json",)):
        try:
            if "json" not in raw:
                raise ValueError("has no json member")
            try:
                m = json.loads(raw["json"])
            except ValueError as exc:
                raise ValueError(f"json is not valid UTF-8 JSON ({exc})") from exc
            try:
                row = (m["category"], m["model_id"], m["thickness"]["image"]["max"],
                       m["thickness"]["image"]["mean"], m["object"]["mask_coverage"],
                       m["hits"]["max_layers"], m["hits"]["unresolved"],
                       m["camera"]["projection"])
            except (KeyError, TypeError) as exc:
                raise ValueError(f"json is not thickgen metadata (no {exc})") from exc
        except ValueError as exc:
            log(ShardError(raw["__url__"], str(exc), key=raw["__key__"], lost=1))
            continue
        n += 1
        cats[row[0]] = cats.get(row[0], 0) + 1
        models.add(row[1])
        tmax.append(row[2])
        tmean.append(row[3])
        cover.append(row[4])
        layers.append(row[5])
        unresolved.append(row[6])
        proj[row[7]] = proj.get(row[7], 0) + 1
    return {
        "split": split,
        "shards": len(info["filenames"]),
        "shards_read": len(urls),
        "samples": int(info["num_samples"]),
        "samples_read": n,
        "damaged": _damage_lines(log.records),
        "bytes": int(sum(info.get("bytes", []))),
        "models": len(models),
        "categories": dict(sorted(cats.items())),
        "projections": dict(sorted(proj.items())),
        "thickness_max": _quantiles(tmax),
        "thickness_mean": _quantiles(tmean),
        "mask_coverage": _quantiles(cover),
        "max_layers": _quantiles(layers),
        "unresolved_rays": {"total": int(np.sum(unresolved)) if unresolved else 0,
                            "samples_with_any": int(np.count_nonzero(unresolved))},
    }
