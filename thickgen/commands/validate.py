"""``thickgen validate``: check the thickness renderer against the built-in solids."""

from __future__ import annotations

import argparse
import json
import sys

HELP = "check Embree thickness against the closed form of the built-in solids"

EXAMPLES = """\
  thickgen validate                              # all kinds, ortho + perspective, 96 px
  thickgen validate --size 64 --camera ortho --kinds sphere,torus,cup
  thickgen validate --out validate.png           # also write error heatmaps
  thickgen validate --trace-option step=1e-5     # check a changed tracer option
  thickgen validate --resolution data --tolerance 3e-3   # the coarse dataset meshes
  thickgen validate --json                       # one JSON object per row
exit status: 0 when every row passes, 1 when any is beyond tolerance, 2 on bad arguments
"""


def _kinds(text: str):
    from thickgen.solids import KINDS

    kinds = tuple(k.strip() for k in text.replace(" ", ",").split(",") if k.strip())
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise argparse.ArgumentTypeError(
            f"unknown solid kind(s) {', '.join(bad) or '(none)'}; choose from {','.join(KINDS)}")
    return kinds


def _resolution(text: str):
    from thickgen.solids import RESOLUTIONS

    if text in RESOLUTIONS:
        return text
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 8:
        raise argparse.ArgumentTypeError(
            f"resolution must be one of {sorted(RESOLUTIONS)} or an integer >= 8, got {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from thickgen.solids import KINDS, MIN_COS

    parser.add_argument("--size", type=int, default=96, metavar="N",
                        help="image width and height in pixels (default 96)")
    parser.add_argument("--camera", choices=("ortho", "persp", "both"), default="both",
                        help="camera projection(s) to check (default both)")
    parser.add_argument("--kinds", type=_kinds, default=KINDS, metavar="K1,K2",
                        help=f"solid kinds, comma-separated (default all: {','.join(KINDS)})")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--poses", type=int, default=2,
                        help="random poses per kind, one view per camera each (default 2)")
    parser.add_argument("--resolution", type=_resolution, default="fine",
                        help="tessellation: 'fine' (default), 'data' or vertices per ring")
    parser.add_argument("--tolerance", type=float, default=1e-4,
                        help="max |error| / size on interior pixels (default 1e-4)")
    parser.add_argument("--volume-tolerance", type=float, default=1e-3,
                        help="max gap between the traced and closed-form volume identity "
                             "(orthographic, default 1e-3)")
    parser.add_argument("--margin", type=float, default=0.01,
                        help="interior margin from silhouettes and edges, relative to size "
                             "(default 0.01)")
    parser.add_argument("--min-cos", type=float, default=MIN_COS,
                        help=f"smallest |cos| of incidence on interior rays (default {MIN_COS})")
    parser.add_argument("--trace-option", action="append", default=[], metavar="NAME=VALUE",
                        help="render.TraceOptions field to set (repeatable), e.g. step=1e-5")
    parser.add_argument("--out", metavar="PNG", help="write error heatmaps to this PNG")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object per row instead of the table")


def run(args: argparse.Namespace) -> int:
    from thickgen import validate as v

    try:
        options = v.parse_trace_options(args.trace_option)
        cameras = v.CAMERAS if args.camera == "both" else (args.camera,)
        rows = v.validate(kinds=args.kinds, size=args.size, cameras=cameras, seed=args.seed,
                          poses=args.poses, resolution=args.resolution,
                          tolerance=args.tolerance, volume_tolerance=args.volume_tolerance,
                          margin=args.margin, min_cos=args.min_cos, trace_options=options)
    except ValueError as exc:
        print(f"thickgen validate: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        for row in rows:
            print(json.dumps(row.to_dict()))
    else:
        print(v.format_table(rows))
    if args.out:
        v.write_heatmaps(args.out, rows)
        print(f"wrote {args.out}", file=sys.stderr if args.json else sys.stdout)
    return 0 if all(r.passed for r in rows) else 1
