"""``thickgen stats``: what a shard folder holds, and what failed."""

from __future__ import annotations

import json
import os
import sys

HELP = "summarise a shard folder: samples, categories, thickness, failures"

DESCRIPTION = """\
A damaged shard (missing, empty, truncated, corrupt, foreign, fewer samples than the manifest
lists, unreadable metadata) does not stop the summary: each is reported on one line (on stderr,
"damaged shard: PATH: reason"), the statistics cover the samples that could be read, and the
exit status is 1. `thickgen verify` checks every byte against the manifest's checksums."""

EXAMPLES = """\
  thickgen stats data/solids
  thickgen stats data/sn --split train --max-shards 10 --json
"""


def add_arguments(p):
    p.description = f"{HELP}\n\n{DESCRIPTION}"
    p.add_argument("dir", help="shard folder (with _info.json)")
    p.add_argument("--split", action="append", help="split(s) (default: all)")
    p.add_argument("--max-shards", type=int, help="read at most N shards per split (N >= 1)")
    p.add_argument("--json", action="store_true", help="print JSON")


def failure_summary(directory: str) -> dict:
    """Failed models from ``failures.jsonl``: unique models per stage, and the last error."""
    from thickgen.failures import FailureLog

    fl = FailureLog(os.path.join(directory, "failures.jsonl"))
    last = {}
    for f in fl.read():
        last[f.id] = f
    stages = {}
    for f in last.values():
        stages[f.stage] = stages.get(f.stage, 0) + 1
    return {"models": len(last), "by_stage": dict(sorted(stages.items())),
            "examples": [{"id": f.id, "stage": f.stage, "error": f.error, "path": f.path}
                         for f in sorted(last.values(), key=lambda f: f.id)[:10]]}


def run(args) -> int:
    from shards.manifest import read_manifest
    from shards.stats import split_stats

    try:
        m = read_manifest(args.dir)
        splits = args.split or sorted(m["splits"])
        out = {"dir": os.path.abspath(args.dir),
               "splits": [split_stats(args.dir, s, args.max_shards) for s in splits],
               "failures": failure_summary(args.dir)}
    except ValueError as exc:
        print(f"thickgen stats: error: {exc}", file=sys.stderr)
        return 2
    damaged = [line for s in out["splits"] for line in s["damaged"]]
    for line in damaged:
        print(f"thickgen stats: damaged shard: {line}", file=sys.stderr)
    rc = 1 if damaged else 0
    if args.json:
        print(json.dumps(out, indent=1))
        return rc
    for s in out["splits"]:
        print(f"{s['split']}: {s['samples']} samples in {s['shards']} shards "
              f"({s['bytes'] / 1e6:.1f} MB), {s['models']} models"
              + (f" (from {s['shards_read']} shards read)" if s["shards_read"] < s["shards"] else ""))
        cats = ", ".join(f"{k} {v}" for k, v in s["categories"].items())
        print(f"  categories: {cats}")
        print(f"  projections: {s['projections']}")
        for k in ("thickness_max", "thickness_mean", "mask_coverage", "max_layers"):
            q = s[k]
            if q:
                print(f"  {k:15s} min {q['min']:.3f}  median {q['median']:.3f}  "
                      f"p95 {q['p95']:.3f}  max {q['max']:.3f}")
        u = s["unresolved_rays"]
        print(f"  unresolved rays: {u['total']} in {u['samples_with_any']} samples")
        if s["damaged"]:
            print(f"  damaged: {len(s['damaged'])} shards; statistics from {s['samples_read']} "
                  f"readable samples (see the lines above)")
    f = out["failures"]
    print(f"failed models: {f['models']} {f['by_stage'] or ''}")
    for e in f["examples"]:
        print(f"  - {e['id']} [{e['stage']}] {e['error']}")
    return rc
