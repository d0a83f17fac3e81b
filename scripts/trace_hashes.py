"""Hash what the tracer produces on a corpus subset, to check a change is byte-neutral.

For the first ``--limit`` meshes of every stress-corpus class (tests/corpus.py) this traces
the corpus check's random views (tests/corpus_check.py) with a fresh ``render.Tracer`` and
records, per mesh, a SHA-1 of every view's thickness/extent/hits/unresolved arrays
(``views``) and of the tracer's ``info`` (bodies judged solid, shell, uncertain: ``info``).
Run it on two checkouts and ``--compare`` the files: a refactor or a speed-up must leave
both fields identical; a fix to the inside rule should move only the meshes it targets.

Examples
--------
  python scripts/trace_hashes.py --out before.json                 # 4 meshes per class
  PYTHONPATH=/path/to/other/checkout python /path/to/other/checkout/scripts/trace_hashes.py \\
      --out after.json
  python scripts/trace_hashes.py --compare before.json after.json
  python scripts/trace_hashes.py --classes rim_open holes_r5 --limit 10 --out x.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from render import Tracer  # noqa: E402
from tests.corpus import corpus  # noqa: E402
from tests.corpus_check import (add_corpus_arguments, bounding_sphere, random_views,  # noqa: E402
                                 view_rng)


def _digest(*arrays) -> str:
    h = hashlib.sha1()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def hash_case(case, view_seed: int, px: int, n_views: int) -> dict:
    mesh = case.mesh
    centre, radius = bounding_sphere(mesh)
    out = {"faces": int(len(mesh.faces))}
    try:
        tracer = Tracer(mesh)
        info = {k: (x.tolist() if isinstance(x, np.ndarray) else x)
                for k, x in sorted(tracer.info.items())}
        out["info"] = hashlib.sha1(json.dumps(info, sort_keys=True, default=str)
                                   .encode()).hexdigest()[:16]
        views = []
        for kind, cam in random_views(centre, radius, view_rng(view_seed, case.name), px,
                                      n_views - 1, 1):
            lay = tracer.trace(cam)
            views.append(_digest(lay.thickness, lay.extent, lay.hits, lay.unresolved))
        out["views"] = views
    except Exception as exc:  # noqa: BLE001 - a raise is a result to compare too
        out["error"] = f"{type(exc).__name__}: {exc}"
    return out


def compare(a_path: str, b_path: str) -> int:
    with open(a_path) as fh:
        a = json.load(fh)
    with open(b_path) as fh:
        b = json.load(fh)
    names = sorted(set(a) | set(b))
    moved = {"views": [], "info": [], "error": [], "missing": []}
    for n in names:
        if n not in a or n not in b:
            moved["missing"].append(n)
            continue
        for k in ("views", "info", "error"):
            if a[n].get(k) != b[n].get(k):
                moved[k].append(n)
    for k, lst in moved.items():
        print(f"{k:8s} differ on {len(lst):3d} of {len(names)} meshes"
              + (": " + ", ".join(lst[:20]) + (" ..." if len(lst) > 20 else "") if lst else ""))
    return 1 if any(moved.values()) else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog=__doc__.split("Examples\n--------\n")[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_corpus_arguments(ap, "these classes only (default: all)")
    ap.add_argument("--limit", type=int, default=4, help="meshes per class (default 4)")
    ap.add_argument("--px", type=int, default=96, help="image size (default 96)")
    ap.add_argument("--views", type=int, default=3, help="views per mesh (default 3)")
    ap.add_argument("--out", help="write the hashes to this JSON file")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"),
                    help="compare two hash files; exit 1 when anything differs")
    args = ap.parse_args(argv)
    if args.compare:
        return compare(*args.compare)
    if not args.out:
        ap.error("--out is required (or --compare A B)")
    logging.basicConfig(level=logging.ERROR)
    t0 = time.perf_counter()
    res = {}
    for case in corpus(args.seed, args.classes, args.limit):
        res[case.name] = hash_case(case, args.view_seed, args.px, args.views)
    with open(args.out, "w") as fh:
        json.dump(res, fh, indent=1, sort_keys=True)
    print(f"{len(res)} meshes hashed in {time.perf_counter() - t0:.0f} s -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
