"""How many views of a shard folder look into an object's opening (a visible cavity).

A hollow object's emptiness shows in a picture only where the camera sees into it: through a
mug's mouth, into a bin from above. A view is counted as *into an opening* when enough of
the object's pixels show a cavity: the ray enters the object's convex hull and travels
through air for more than ``--depth`` (default 25 %) of its chord through the hull before
it meets the surface (into a cup: most of the chord; under a rim's lip or past a handle: a
few per cent, which a threshold in image widths would count at grazing angles). That is
measured with the tracer on the mesh each sample was generated from (rebuilt from the folder's ``config-SPLIT.json``: the same source, options and
camera as the sample's JSON records), against its convex hull; nothing is read from the
object's category, so it works on any source.

Per group (all views, hollow objects, and each category) it prints the share of views into
an opening (cavity pixels >= ``--min-share`` of the object's pixels, default 10 %) and the mean
cavity share of the object's pixels; ``--json`` writes the per-view numbers too.

Examples
--------
    python scripts/opening_views.py --data heldout/shards/heldout --split test
    python scripts/opening_views.py --data heldout/shards/solids --split train --hollow-only \
        --max-views 400 --json solids_openings.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import defaultdict

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from render.camera import Camera  # noqa: E402
from render.raycast import trace  # noqa: E402
from shards.reader import iter_raw_samples  # noqa: E402
from thickgen.sources import open_source  # noqa: E402
from train_geometry.data import sample_meta, split_info  # noqa: E402


def cavity_share(mesh, camera: Camera, depth: float) -> tuple:
    """``(cavity pixels / object pixels, object pixels)`` of one view: object pixels are
    the mesh's hits; cavity pixels are those whose first hit on the mesh lies more than
    ``depth`` x the ray's chord through the convex hull behind the hull's first hit (depths
    are camera-space z: the ratio is the same along the ray)."""
    on_mesh = trace(mesh, camera)
    on_hull = trace(mesh.convex_hull, camera)
    hit = on_mesh.mask & on_hull.mask
    n = int(on_mesh.mask.sum())
    if n == 0:
        return 0.0, 0
    d_mesh, d_hull = on_mesh.depth[hit], on_hull.depth[hit]
    _, dirs = camera.rays()
    cos = np.abs(dirs.reshape(on_hull.depth.shape + (3,)) @ camera.forward)[hit]
    chord_z = on_hull.extent[hit] * cos            # the chord's camera-space depth span
    deep = (d_mesh - d_hull) > depth * np.maximum(chord_z, 1e-12)
    return float(deep.sum()) / n, n


def _source_of(folder: str, split: str):
    with open(os.path.join(folder, f"config-{split}.json")) as f:
        cfg = json.load(f)
    return open_source(cfg["source"], **(cfg.get("source_options") or {}))


def measure(folder: str, split: str, depth: float, hollow_only: bool,
            max_views: int, seed: int):
    """Per-view records ``{key, category, hollow, cavity_share, object_pixels}``."""
    source = _source_of(folder, split)
    info = split_info(folder, split)
    samples = []
    for url in info.files:
        for raw in iter_raw_samples(url, fields=("json",)):
            meta = sample_meta(raw)
            hollow = bool((meta.get("object") or {}).get("hollow"))
            if hollow_only and not hollow:
                continue
            samples.append(meta)
    if max_views and len(samples) > max_views:
        pick = np.random.default_rng(seed).choice(len(samples), max_views, replace=False)
        samples = [samples[i] for i in sorted(pick)]
    loaded, out = {}, []
    for meta in samples:
        mid = meta["model_id"]
        if mid not in loaded:
            loaded = {mid: source.load(mid)}   # samples are grouped by model: keep one
        cam = Camera.from_dict(meta["camera"])
        share, n = cavity_share(loaded[mid].trace_mesh, cam, depth)
        out.append({"key": meta["key"], "model_id": mid, "category": meta.get("category"),
                    "hollow": bool((meta.get("object") or {}).get("hollow")),
                    "elevation_deg": (meta.get("view") or {}).get("elevation_deg"),
                    "cavity_share": share, "object_pixels": n})
    return out


def summarise(rows, min_share: float):
    groups = defaultdict(list)
    for r in rows:
        groups["all"].append(r)
        if r["hollow"]:
            groups["hollow"].append(r)
        groups[f"category:{r['category']}"].append(r)
    table = {}
    for name, rs in groups.items():
        s = np.array([r["cavity_share"] for r in rs])
        table[name] = {"views": len(rs), "into_opening_share": float((s >= min_share).mean()),
                       "mean_cavity_share": float(s.mean())}
    return table


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__[__doc__.index("Examples"):])
    p.add_argument("--data", required=True, help="a thickgen shard folder")
    p.add_argument("--split", default="test")
    p.add_argument("--depth", type=float, default=0.25,
                   help="share of its chord through the convex hull that a ray must cross "
                        "in air before it meets the surface (default 0.25)")
    p.add_argument("--min-share", type=float, default=0.10,
                   help="cavity share of the object's pixels that makes a view 'into an "
                        "opening' (default 0.10)")
    p.add_argument("--hollow-only", action="store_true",
                   help="only views whose JSON marks the object hollow")
    p.add_argument("--max-views", type=int, default=0, help="measure a random subset")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the summary and the per-view numbers here")
    a = p.parse_args(argv)
    rows = measure(a.data, a.split, a.depth, a.hollow_only, a.max_views, a.seed)
    table = summarise(rows, a.min_share)
    print(f"{a.data} [{a.split}]: views into an opening (cavity >= {a.min_share:.0%} of the "
          f"object's pixels, deeper than {a.depth:.0%} of the hull's chord)")
    print(f"{'group':28s} {'views':>6s} {'into opening':>13s} {'mean cavity':>12s}")
    for name in sorted(table, key=lambda n: (n != "all", n != "hollow", n)):
        t = table[name]
        print(f"{name:28s} {t['views']:6d} {t['into_opening_share']:13.3f} "
              f"{t['mean_cavity_share']:12.3f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"args": vars(a), "summary": table, "views": rows}, f, indent=1)


if __name__ == "__main__":
    main()
