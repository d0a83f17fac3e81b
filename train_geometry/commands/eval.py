"""``train-geometry eval``: grid metrics of a checkpoint and of two baselines."""

from __future__ import annotations

import argparse
import json
import logging
import os

from train_geometry.tta import REDUCTIONS

log = logging.getLogger(__name__)

HELP = ("evaluate a geometry checkpoint on shard splits (MAE, IoU, per category, volume "
        "metric, baselines)")

EXAMPLES = """\\
  train-geometry eval --checkpoint demo/run/best.pt --data demo/shards --out demo/eval.json
  train-geometry eval --checkpoint runs/x41/best.pt --data /data/shards --split test \\
      --out runs/x41/test.json --worst runs/x41/test_worst.png --batch-size 128
  # two folders, only their mugs and bowls (one worst-case sheet per category)
  train-geometry eval --checkpoint runs/mix/best.pt --data /data/scans --data /data/ycb \\
      --split test --categories mug,bowl --out runs/mix/containers.json
  # the paper's test time: the median over the 8 flips/rotations of each image
  train-geometry eval --checkpoint best.pt --data /data/shards --split test --tta
  # a split with a damaged shard is refused; score what can be read and count the rest
  train-geometry eval --checkpoint best.pt --data /data/shards --skip-bad
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="checkpoint from train-geometry fit")
    p.add_argument("--data", required=True, action="append", metavar="PATH",
                   help="shard folder with _info.json; repeat to evaluate several (every "
                        "sample of each is read once)")
    p.add_argument("--categories", default=None,
                   help="comma-separated categories (json 'category') to keep; default all")
    p.add_argument("--split", default="val")
    p.add_argument("--out", default=None, help="JSON output (default: print only)")
    p.add_argument("--worst", default=None,
                   help="PNG of the worst cases, plus one per category beside it as "
                        "*_{category}.png (default: beside --out as *_worst.png)")
    p.add_argument("--worst-k", type=int, default=8)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--device", default="auto")
    p.add_argument("--fg-mean", type=float, default=None,
                   help="silhouette baseline thickness (default: the checkpoint's train_fg_mean)")
    p.add_argument("--max-samples", type=int, default=None)
    p.add_argument("--tta", nargs="?", const=REDUCTIONS[0], choices=REDUCTIONS,
                   default=None,
                   help="score the paper's test-time augmentation: the median (or mean) of "
                        "the predictions on the 8 flips/rotations of each image, as "
                        "train-geometry predict does (8x the compute; default off)")
    p.add_argument("--skip-bad", action="store_true",
                   help="score the readable samples of a damaged split (and report how many of "
                        "the manifest's samples were skipped) instead of refusing it")


def _fmt(v, spec=".4f") -> str:
    return "-" if v is None or v != v else format(v, spec)


def _print_report(res) -> None:
    cols = ("mae", "fg_mae", "iou", "sum_rel_err", "max_err")
    print(f"{'':12s}" + "".join(f"{c:>12s}" for c in cols))
    for name, m in (("model", res["model"]), ("zeros", res["baselines"]["zeros"]),
                    ("silhouette", res["baselines"]["silhouette"])):
        print(f"{name:12s}" + "".join(f"{_fmt(m[c]):>12s}" for c in cols))
    masks = res["masks"]
    print(f"empty predicted masks: {_fmt(masks['model']['empty_pred_share'], '.1%')} of "
          f"{masks['nonempty_true']} views with a true mask (silhouette "
          f"{_fmt(masks['silhouette']['empty_pred_share'], '.1%')})")
    vol = res.get("volume")
    if vol:
        e = vol["error"]
        print(f"volume, calibrated mean |ln V_hat/V| on {vol['views']} views: model "
              f"{_fmt(e['model'])}, true mask {_fmt(e['true'])}, L*W*H {_fmt(e['lwh'])}, "
              f"silhouette {_fmt(e['silhouette'])}; gap closed {_fmt(vol['gap_closed'], '.1%')}")
    print(f"{'group':24s}{'views':>7s}{'mae':>9s}{'fg_mae':>9s}{'sil_mae':>9s}{'empty':>8s}"
          f"{'vol_err':>9s}{'gap':>8s}")
    groups = [(f"  {c}", g) for c, g in res["categories"].items()]
    groups += [("hollow", res["hollow"]), ("thin", res["thin"])]
    for name, g in groups:
        if g is None:
            continue
        v = g["volume"] or {}
        print(f"{name[:24]:24s}{g['num_samples']:7d}{_fmt(g['model']['mae']):>9s}"
              f"{_fmt(g['model']['fg_mae']):>9s}{_fmt(g['baselines']['silhouette']['mae']):>9s}"
              f"{_fmt(g['masks']['model']['empty_pred_share'], '.1%'):>8s}"
              f"{_fmt((v.get('error') or {}).get('model')):>9s}"
              f"{_fmt(v.get('gap_closed'), '.0%'):>8s}")


def run(args) -> int:
    from shards.atomic import DiskFullError
    from train_geometry.evaluate import evaluate
    from train_geometry.mixing import parse_source

    for spec in args.data:
        if parse_source(spec).weight is not None:
            log.error("--data %s: eval reads every sample of every folder once; weights "
                      "apply to fit only", spec)
            return 2
    categories = None
    if args.categories is not None:
        categories = [c.strip() for c in args.categories.split(",") if c.strip()]
    worst = args.worst
    if worst is None and args.out:
        worst = os.path.splitext(args.out)[0] + "_worst.png"
    if args.worst_k == 0:
        worst = None
    try:
        res = evaluate(args.checkpoint, args.data, args.split, batch_size=args.batch_size,
                       num_workers=args.workers, device=args.device, fg_mean=args.fg_mean,
                       out_json=args.out, worst_png=worst, worst_k=args.worst_k,
                       max_samples=args.max_samples, categories=categories,
                       skip_bad=args.skip_bad, tta=args.tta)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    except DiskFullError as exc:
        log.error("%s", exc)
        return 1
    print(f"{res['num_samples']} samples of {', '.join(args.data)} ({args.split})"
          + (f"; model with TTA ({args.tta} of 8 flips/rotations)" if args.tta else ""))
    if res.get("skipped_samples"):
        print(f"skipped {res['skipped_samples']} damaged samples of the "
              f"{res['manifest_samples']} the manifest lists ({len(res['skipped'])} problems; "
              "see the warnings above)")
    _print_report(res)
    if args.out:
        print(f"metrics: {args.out}")
    if worst:
        print(f"worst cases: {worst}")
    if not args.out:
        print(json.dumps(res, indent=2, sort_keys=True))
    return 0
