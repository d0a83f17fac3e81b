"""Run the thickness stress corpus (tests/corpus.py) and print the per-class table.

Every corpus mesh (real YCB and pybullet meshes, programmatically damaged closed meshes,
sheets and open containers) is traced with ``render.Tracer`` from random views outside
its bounding sphere: orthographic views check the volume identity (closed-in-intent
meshes within 2 % of the known volume; no flood on sheets and open containers), every view
checks for exceptions and finite, non-negative, bounded thickness. Exits 1 when any mesh
fails, after listing the failures.

Examples
--------
  python scripts/stress_corpus.py                      # the full corpus (a few minutes)
  python scripts/stress_corpus.py --limit 3            # the first 3 meshes of each class
  python scripts/stress_corpus.py --classes holes_r2 rim_open --verbose
  python scripts/stress_corpus.py --list               # classes and their sizes
  python scripts/stress_corpus.py --json results.json  # per-mesh results as JSON
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from tests.corpus import CLASSES, REL_TOL, corpus  # noqa: E402
from tests.corpus_check import (add_corpus_arguments, check_case, held_failures,  # noqa: E402
                                 stated_bound_failures, summarize, table, view_rng)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog=__doc__.split("Examples\n--------\n")[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_corpus_arguments(ap, "run these classes only (default: all; see --list)")
    ap.add_argument("--limit", type=int, default=None,
                    help="at most this many meshes per class")
    ap.add_argument("--px", type=int, default=256, help="image size (default 256)")
    ap.add_argument("--ortho", type=int, default=4,
                    help="orthographic views per mesh (volume identity; default 4)")
    ap.add_argument("--persp", type=int, default=1,
                    help="perspective views per mesh (sanity checks only; default 1)")
    ap.add_argument("--list", action="store_true", help="list the classes and exit")
    ap.add_argument("--json", metavar="PATH", help="write per-mesh results to PATH")
    ap.add_argument("--verbose", action="store_true", help="print every mesh")
    args = ap.parse_args(argv)
    if args.list:
        for c in CLASSES.values():
            print(f"{c.name:22s} {c.expect:5s} up to {c.count:3d}  {c.description}")
        return 0
    if args.ortho < 4 and args.limit is None:
        ap.error("the full corpus check needs --ortho >= 4")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    results, cases = [], {}
    t0 = time.perf_counter()
    for case in corpus(args.seed, args.classes, args.limit):
        cases[case.name] = case
        r = check_case(case, view_rng(args.view_seed, case.name), px=args.px,
                       n_ortho=args.ortho, n_persp=args.persp)
        results.append(r)
        if args.verbose or not r.ok:
            err = "—" if r.max_error is None else f"{100 * r.max_error:.2f} %"
            print(f"{'ok  ' if r.ok else 'FAIL'} {r.name} ({r.faces} faces, max |err| {err}, "
                  f"{r.seconds:.2f} s){'' if r.ok else ': ' + r.failures[0]}", flush=True)
    wall = time.perf_counter() - t0
    rows = summarize(results, cases)
    print()
    print(table(rows))
    # holes beyond the stated size are held to the stated bound, not to the 2 %
    beyond = [r for r in results if r.beyond and not r.ok]
    failed = held_failures(results)
    for r in failed:
        if r.beyond:
            print(f"FAIL {r.name}: beyond the stated hole size ({'; '.join(r.beyond)}) and "
                  f"outside the stated bound: {stated_bound_failures(r)[0]}")
    n_views = sum(len(r.views) for r in results)
    print(f"\n{len(results)} meshes, {n_views} views traced, "
          f"{len([r for r in failed if not r.beyond])} meshes failed "
          f"(volume tolerance {REL_TOL:.0%}), {wall:.0f} s")
    if beyond:
        print(f"beyond the stated hole size: {len(beyond)} meshes outside {REL_TOL:.0%}, "
              f"{len([r for r in failed if r.beyond])} of them outside the stated bound "
              "(docs/thickness.md, 'Limits of the inside rule'):")
        for r in beyond:
            print(f"  {r.name}: {'; '.join(r.beyond)}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump([dict(name=r.name, cls=r.cls, expect=r.expect, faces=r.faces,
                            info=r.info, failures=r.failures, seconds=r.seconds,
                            beyond=r.beyond, reach=cases[r.name].reach,
                            split=cases[r.name].split, through=cases[r.name].through,
                            bulge=cases[r.name].bulge,
                            views=[v.__dict__ for v in r.views]) for r in results], fh,
                      indent=1)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
