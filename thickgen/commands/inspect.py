"""``thickgen inspect SOURCE MODEL_ID``: quality statistics of one model."""

from __future__ import annotations

import argparse
import json
import sys

from .sources import add_source_arguments, open_from_args

HELP = "print the quality statistics of one model (faces, watertight, bodies, volume...)"

EXAMPLES = """\
  thickgen inspect solids cup_0007
  thickgen inspect shapenet:/data/ShapeNetCore.v2 1a2b3c4d5e6f7a8b9c0d --json
  thickgen inspect meshes:~/scans mugs_mug01 --axes z_up
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_source_arguments(parser)
    parser.add_argument("model_id", metavar="MODEL_ID", help="model id (see `thickgen sources`)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args) -> int:
    from ..failures import MeshLoadError

    try:
        source = open_from_args(args)
        record = source.get(args.model_id)
    except (ValueError, KeyError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"thickgen inspect: {msg}", file=sys.stderr)
        return 2
    try:
        loaded = source.load(record)
    except MeshLoadError as exc:
        out = {"id": record.id, "category": record.category, "path": record.path,
               "loadable": False, "stage": exc.stage, "error": exc.reason}
        print(json.dumps(out, sort_keys=True) if args.json else
              f"{record.id}: cannot load [{exc.stage}]: {exc.reason}")
        return 1
    out = {"id": record.id, "category": record.category, "source": record.source,
           "path": record.path, "split": record.split, "loadable": True, **loaded.stats}
    if args.json:
        print(json.dumps(out, sort_keys=True, default=str))
        return 0
    width = max(len(k) for k in out)
    for k, v in out.items():
        if isinstance(v, float):
            v = f"{v:.6g}"
        print(f"{k:<{width}}  {v}")
    return 0
