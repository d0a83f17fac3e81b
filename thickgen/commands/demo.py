"""``thickgen demo``: a small dataset from the built-in solids, verified, with a preview."""

from __future__ import annotations

import os

HELP = "generate a small dataset from the built-in solids into OUT/shards plus a preview PNG"

EXAMPLES = """\
  thickgen demo --out demo
  thickgen demo --out demo --num-samples 2000 --workers 4
"""


def add_arguments(p):
    p.add_argument("--out", default="demo", help="output folder (default: demo)")
    p.add_argument("--num-samples", type=int, default=480, help="train samples (default 480)")
    p.add_argument("--val-samples", type=int, default=96, help="val samples (default 96)")
    p.add_argument("--models", type=int, default=120, help="built-in solids to draw (default 120)")
    p.add_argument("--rgb-size", type=int, default=128)
    p.add_argument("--thickness-size", type=int, default=76)
    p.add_argument("--grid", type=int, default=19)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")


def demo_configs(args):
    """The train and val GenerateConfigs of the demo dataset."""
    from thickgen.plan import GenerateConfig

    common = dict(source="solids", source_options={"n": int(args.models)},
                  out=os.path.join(args.out, "shards"), seed=args.seed, rgb_size=args.rgb_size,
                  thickness_size=args.thickness_size, grid=args.grid, samples_per_shard=96)
    return [GenerateConfig.from_dict(dict(common, split="train", num_samples=args.num_samples)),
            GenerateConfig.from_dict(dict(common, split="val", num_samples=args.val_samples))]


def run(args) -> int:
    from shards.verify import verify_dataset
    from thickgen.commands.preview import contact_sheet
    from thickgen.generate import generate

    shards_dir = os.path.join(args.out, "shards")
    for cfg in demo_configs(args):
        summary = generate(cfg, workers=args.workers, progress=not args.no_progress)
        print(f"{cfg.split}: {summary.line()}")
    reports = verify_dataset(shards_dir)
    for r in reports:
        print(f"verify {r.split}: {r.samples} samples, {'OK' if r.ok else r.problems}")
    png = contact_sheet(shards_dir, os.path.join(args.out, "preview.png"), "train", num=6)
    print(f"preview: {png}")
    print(f"shards:  {os.path.abspath(shards_dir)}")
    return 0 if all(r.ok for r in reports) else 1
