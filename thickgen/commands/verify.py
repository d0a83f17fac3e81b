"""``thickgen verify``: check shards against the manifest and the sample schema."""

from __future__ import annotations

import json

HELP = "check a shard folder: checksums, counts, unique keys, every sample's schema"

EXAMPLES = """\
  thickgen verify data/solids
  thickgen verify data/sn --split val --quick        # counts and keys, no decoding
  thickgen verify data/sn --allow-incomplete --json  # part of a SLURM array still running
"""


def add_arguments(p):
    p.add_argument("dir", help="shard folder (with _info.json)")
    p.add_argument("--split", action="append", help="split(s) to check (default: all)")
    p.add_argument("--quick", action="store_true", help="skip decoding the samples")
    p.add_argument("--no-checksum", action="store_true", help="skip sha256 of the shards")
    p.add_argument("--allow-incomplete", action="store_true",
                   help="do not fail when planned shards are still missing")
    p.add_argument("--json", action="store_true", help="print the report as JSON")


def run(args) -> int:
    from shards.verify import verify_dataset

    try:
        reports = verify_dataset(args.dir, args.split, deep=not args.quick,
                                 checksum=not args.no_checksum,
                                 require_complete=not args.allow_incomplete)
    except ValueError as exc:
        print(f"thickgen verify: error: {exc}")
        return 2
    if not reports:  # a manifest without splits: nothing was ever committed
        print(f"thickgen verify: {args.dir}: the manifest lists no shards (no split was "
              f"generated, or every shard is still missing)")
        return 1
    if args.json:
        print(json.dumps([r.to_dict() for r in reports], indent=1))
    else:
        for r in reports:
            state = "OK" if r.ok else f"FAILED ({len(r.problems)} problems)"
            print(f"{r.split}: {r.shards} shards, {r.samples} samples, "
                  f"{r.bytes / 1e6:.1f} MB: {state}")
            for msg in r.problems:
                print(f"  - {msg}")
    return 0 if all(r.ok for r in reports) else 1
