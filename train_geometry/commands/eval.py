"""``train-geometry eval``: grid metrics of a checkpoint and of two baselines."""

from __future__ import annotations

import argparse
import json
import logging
import os

HELP = "evaluate a geometry checkpoint on a shard split (MAE, IoU, volume error, baselines)"

EXAMPLES = """\
  train-geometry eval --checkpoint demo/run/best.pt --data demo/shards --out demo/eval.json
  train-geometry eval --checkpoint runs/x41/best.pt --data /data/shards --split test \\
      --out runs/x41/test.json --worst runs/x41/test_worst.png --batch-size 128
  # a split with a damaged shard is refused; score what can be read and count the rest
  train-geometry eval --checkpoint best.pt --data /data/shards --skip-bad
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="checkpoint from train-geometry fit")
    p.add_argument("--data", required=True, help="shard folder with _info.json")
    p.add_argument("--split", default="val")
    p.add_argument("--out", default=None, help="JSON output (default: print only)")
    p.add_argument("--worst", default=None,
                   help="PNG of the worst cases (default: beside --out as *_worst.png)")
    p.add_argument("--worst-k", type=int, default=8)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--device", default="auto")
    p.add_argument("--fg-mean", type=float, default=None,
                   help="silhouette baseline thickness (default: the checkpoint's train_fg_mean)")
    p.add_argument("--max-samples", type=int, default=None)
    p.add_argument("--skip-bad", action="store_true",
                   help="score the readable samples of a damaged split (and report how many of "
                        "the manifest's samples were skipped) instead of refusing it")


def run(args) -> int:
    from shards.atomic import DiskFullError
    from train_geometry.evaluate import evaluate

    worst = args.worst
    if worst is None and args.out:
        worst = os.path.splitext(args.out)[0] + "_worst.png"
    if args.worst_k == 0:
        worst = None
    try:
        res = evaluate(args.checkpoint, args.data, args.split, batch_size=args.batch_size,
                       num_workers=args.workers, device=args.device, fg_mean=args.fg_mean,
                       out_json=args.out, worst_png=worst, worst_k=args.worst_k,
                       max_samples=args.max_samples, skip_bad=args.skip_bad)
    except ValueError as exc:
        logging.getLogger("train_geometry").error("%s", exc)
        return 2
    except DiskFullError as exc:
        logging.getLogger("train_geometry").error("%s", exc)
        return 1
    rows = [("model", res["model"]), ("zeros", res["baselines"]["zeros"]),
            ("silhouette", res["baselines"]["silhouette"])]
    cols = ("mae", "fg_mae", "iou", "sum_rel_err", "max_err")
    print(f"{res['num_samples']} samples of {args.data} ({args.split})")
    if res.get("skipped_samples"):
        print(f"skipped {res['skipped_samples']} damaged samples of the "
              f"{res['manifest_samples']} the manifest lists ({len(res['skipped'])} problems; "
              "see the warnings above)")
    print(f"{'':12s}" + "".join(f"{c:>12s}" for c in cols))
    for name, m in rows:
        print(f"{name:12s}" + "".join(f"{m[c]:12.4f}" for c in cols))
    if args.out:
        print(f"metrics: {args.out}")
    if worst:
        print(f"worst cases: {worst}")
    if not args.out:
        print(json.dumps(res, indent=2, sort_keys=True))
    return 0
