"""``train-geometry fit``: train the geometry module on thickgen shards."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os

HELP = "train the geometry module (timm backbone -> thickness grid) on thickgen shards"

EXAMPLES = """\
  # CPU smoke run with a small backbone
  train-geometry fit --data demo/shards --out demo/run --backbone resnet18 --input-size 128 \\
      --epochs 2 --batch-size 16 --workers 2
  # the paper's setup on one GPU: xception41 at 299 px, ImageNet weights from a local file
  train-geometry fit --data /data/shards --out runs/x41 --pretrained-file x41.pth --epochs 30
  # 8 GPUs (one node), EMA weights, compiled
  torchrun --nproc-per-node 8 -m train_geometry.cli fit --data /data/shards --out runs/x41 \\
      --pretrained --batch-size 64 --ema 0.999 --compile
  # continue an interrupted run
  train-geometry fit --data /data/shards --out runs/x41 --resume
  # a mix: 30 % of the samples from the scans, the rest from the other two folders in
  # proportion to their sizes (see docs/train.md, "Training on a mix")
  train-geometry fit --data /data/shapenet --data /data/solids --data /data/scans:0.3 \
      --out runs/mix --backbone resnet18 --input-size 128
  # train again from scratch into the same folder (removes its last.pt, best.pt, logs)
  train-geometry fit --data /data/shards --out runs/x41 --overwrite
  # stop at the first damaged sample instead of skipping up to 100 (or 1 %)
  train-geometry fit --data /data/shards --out runs/x41 --max-bad-samples 0 --max-bad-fraction 0
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    from train_geometry.train import TrainConfig

    d = {f.name: f.default for f in dataclasses.fields(TrainConfig)
         if f.default is not dataclasses.MISSING}
    p.add_argument("--data", required=True, action="append", metavar="PATH[:WEIGHT]",
                   help="shard folder with _info.json; repeat to train on a mix. WEIGHT is "
                        "the share of samples drawn from it (the unweighted folders share the "
                        "rest by size; when every folder has one they are relative weights)")
    p.add_argument("--out", required=True, help="output folder (checkpoints, logs, config.yaml)")
    p.add_argument("--train-split", default=d["train_split"])
    p.add_argument("--val-split", default=d["val_split"], help="'' for no validation")
    g = p.add_argument_group("model")
    g.add_argument("--backbone", default=d["backbone"], help="any timm model name")
    g.add_argument("--grid", type=int, default=None,
                   help="output grid side (default: the shards' grid from _info.json, else 19)")
    g.add_argument("--input-size", type=int, default=None,
                   help="input side in px (default: the backbone's, 299 for xception)")
    g.add_argument("--feature-index", type=int, default=None,
                   help="backbone feature level (default: nearest the grid)")
    g.add_argument("--head-channels", type=int, default=d["head_channels"])
    g.add_argument("--pretrained", action="store_true", help="timm pretrained weights (hub/cache)")
    g.add_argument("--pretrained-file", default=None,
                   help="local timm-format classification checkpoint for the backbone")
    g = p.add_argument_group("optimisation")
    g.add_argument("--epochs", type=int, default=d["epochs"])
    g.add_argument("--steps-per-epoch", type=int, default=None,
                   help="N >= 1 (default: train samples // (world size * batch size))")
    g.add_argument("--batch-size", type=int, default=d["batch_size"], help="per process")
    g.add_argument("--optimizer", choices=("adamw", "adadelta"), default=d["optimizer"])
    g.add_argument("--lr", type=float, default=d["lr"])
    g.add_argument("--weight-decay", type=float, default=d["weight_decay"])
    g.add_argument("--warmup-steps", type=int, default=d["warmup_steps"])
    g.add_argument("--min-lr-ratio", type=float, default=d["min_lr_ratio"])
    g.add_argument("--grad-clip", type=float, default=d["grad_clip"], help="0 = off")
    g.add_argument("--ema", type=float, default=d["ema_decay"], help="EMA decay, 0 = off")
    g.add_argument("--loss", choices=("l1", "mse", "smooth_l1"), default=d["loss"])
    g.add_argument("--fg-weight", type=float, default=d["fg_weight"],
                   help="weight of the extra foreground-cell loss term")
    g = p.add_argument_group("data")
    g.add_argument("--no-augment", action="store_true", help="train without augmentation")
    g.add_argument("--shuffle-buffer", type=int, default=d["shuffle_buffer"])
    g.add_argument("--no-resampled", action="store_true",
                   help="cycle rank-owned shards instead of drawing shards with replacement")
    g.add_argument("--workers", type=int, default=d["num_workers"], help="loader processes")
    g.add_argument("--max-bad-samples", type=int, default=d["max_bad_samples"],
                   help="damaged samples (unreadable shards or samples) skipped and logged "
                        "before training stops, or --max-bad-fraction of the samples read if "
                        "that is more (default %(default)s)")
    g.add_argument("--max-bad-fraction", type=float, default=d["max_bad_fraction"],
                   help="see --max-bad-samples (default %(default)s)")
    g = p.add_argument_group("runtime")
    g.add_argument("--device", default=d["device"])
    g.add_argument("--amp", choices=("auto", "bf16", "off"), default=d["amp"])
    g.add_argument("--no-channels-last", action="store_true")
    g.add_argument("--compile", action="store_true", help="torch.compile the model")
    g.add_argument("--seed", type=int, default=d["seed"])
    g.add_argument("--val-every", type=int, default=None, help="steps (default: every epoch)")
    g.add_argument("--save-every", type=int, default=None, help="steps (default: every epoch)")
    g.add_argument("--log-every", type=int, default=d["log_every"])
    g.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    g.add_argument("--overwrite", action="store_true",
                   help="replace the run in OUT (without it, and without --resume, fit refuses "
                        "an OUT that holds last.pt, best.pt, metrics.csv or config.yaml)")
    g.add_argument("--stop-after", type=int, default=None,
                   help="end this invocation after N steps (resume later with --resume)")
    g.add_argument("--no-progress", action="store_true")
    g.add_argument("--no-tensorboard", action="store_true")
    g.add_argument("--threads", type=int, default=None, help="torch CPU threads per process")


def config_from_args(args):
    from train_geometry.train import TrainConfig

    return TrainConfig(
        data_dir=args.data[0] if len(args.data) == 1 else tuple(args.data), out_dir=args.out,
        train_split=args.train_split,
        val_split=args.val_split or None, backbone=args.backbone, grid=args.grid,
        input_size=args.input_size, feature_index=args.feature_index,
        head_channels=args.head_channels, pretrained=args.pretrained,
        pretrained_file=args.pretrained_file, epochs=args.epochs,
        steps_per_epoch=args.steps_per_epoch, batch_size=args.batch_size,
        optimizer=args.optimizer, lr=args.lr, weight_decay=args.weight_decay,
        warmup_steps=args.warmup_steps, min_lr_ratio=args.min_lr_ratio,
        grad_clip=args.grad_clip, ema_decay=args.ema, loss=args.loss, fg_weight=args.fg_weight,
        augment=not args.no_augment, shuffle_buffer=args.shuffle_buffer,
        resampled=not args.no_resampled, num_workers=args.workers, device=args.device,
        amp=args.amp, channels_last=not args.no_channels_last, compile=args.compile,
        seed=args.seed, val_every=args.val_every, save_every=args.save_every,
        log_every=args.log_every, resume=args.resume, stop_after=args.stop_after, progress=not args.no_progress,
        tensorboard=not args.no_tensorboard, threads=args.threads, overwrite=args.overwrite,
        max_bad_samples=args.max_bad_samples, max_bad_fraction=args.max_bad_fraction)


def run(args) -> int:
    from shards.atomic import DiskFullError
    from train_geometry.train import fit

    try:
        config = config_from_args(args)
        result = fit(config)
    except ValueError as exc:
        logging.getLogger("train_geometry").error("%s", exc)
        return 2
    except DiskFullError as exc:   # temporary files are gone; last.pt is the last good one
        logging.getLogger("train_geometry").error("%s", exc)
        return 1
    if int(os.environ.get("RANK", "0")) == 0:
        if result.bad_samples:
            print(f"skipped {result.bad_samples} damaged samples (see the warnings above)")
        print(f"trained {result.step} steps ({result.epoch} epochs, world size "
              f"{result.world_size}); best validation {result.best_val}")
        print(f"steps per rank: {result.steps_per_rank}")
        print(f"best checkpoint: {result.best_checkpoint}")
        print(f"last checkpoint: {result.last_checkpoint}")
        print(f"config + metrics: {os.path.join(result.out_dir, 'config.yaml')}, "
              f"{os.path.join(result.out_dir, 'metrics.csv')}")
    return 0
