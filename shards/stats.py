"""Summary statistics of a shard folder (from the manifest and the samples' metadata)."""

from __future__ import annotations

import json
import os
import tarfile
from typing import Any, Dict, Optional

import numpy as np

from .manifest import read_manifest

__all__ = ["split_stats"]


def _quantiles(v) -> Dict[str, float]:
    if not len(v):
        return {}
    a = np.asarray(v, dtype=np.float64)
    q = np.quantile(a, [0.0, 0.5, 0.95, 1.0])
    return {"min": float(q[0]), "median": float(q[1]), "p95": float(q[2]), "max": float(q[3]),
            "mean": float(a.mean())}


def split_stats(directory: str, split: str, max_shards: Optional[int] = None) -> Dict[str, Any]:
    """Counts per category and distributions of thickness, coverage, layers, unresolved rays.

    Only the ``.json`` members are decoded; ``max_shards`` limits how many shards are read.
    """
    info = read_manifest(directory)["splits"][split]
    names = info["filenames"][: max_shards or None]
    cats: Dict[str, int] = {}
    models = set()
    tmax, tmean, cover, layers, unresolved, proj = [], [], [], [], [], {}
    n = 0
    for name in names:
        with tarfile.open(os.path.join(directory, name), "r:") as tf:
            for ti in tf:
                if not ti.name.endswith(".json"):
                    continue
                m = json.loads(tf.extractfile(ti).read())
                n += 1
                cats[m["category"]] = cats.get(m["category"], 0) + 1
                models.add(m["model_id"])
                tmax.append(m["thickness"]["image"]["max"])
                tmean.append(m["thickness"]["image"]["mean"])
                cover.append(m["object"]["mask_coverage"])
                layers.append(m["hits"]["max_layers"])
                unresolved.append(m["hits"]["unresolved"])
                p = m["camera"]["projection"]
                proj[p] = proj.get(p, 0) + 1
    return {
        "split": split,
        "shards": len(info["filenames"]),
        "shards_read": len(names),
        "samples": int(info["num_samples"]),
        "samples_read": n,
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
