"""``train-geometry fit``: train the geometry module on thickgen shards."""

from __future__ import annotations

import argparse
import logging
import os

log = logging.getLogger(__name__)

HELP = "train the geometry module (timm backbone -> thickness grid) on thickgen shards"

EXAMPLES = """\\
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
  train-geometry fit --data /data/shapenet --data /data/solids --data /data/scans:0.3 \\
      --out runs/mix --backbone resnet18 --input-size 128
  # train again from scratch into the same folder (removes its last.pt, best.pt, logs)
  train-geometry fit --data /data/shards --out runs/x41 --overwrite
  # stop at the first damaged sample instead of skipping up to 100 (or 1 %)
  train-geometry fit --data /data/shards --out runs/x41 --max-bad-samples 0 --max-bad-fraction 0
  # settings from a file (flat TrainConfig fields, YAML or JSON); flags override it
  train-geometry fit --config x41.yaml --data /data/shards --out runs/x41b --lr 3e-4
  # a run's own config.yaml is a config file: the same run again, or continue it
  train-geometry fit --config runs/x41/config.yaml --out runs/x41-again
  train-geometry fit --config runs/x41/config.yaml --resume
  # gentler augmentation: +-45 degrees, no mirroring, zoom 0.9..1
  train-geometry fit --data /data/shards --out runs/soft --aug-rotation 90 --aug-mirror 0 \\
      --aug-scale 0.9 1.0
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    from shards.cli import add_dataclass_arguments
    from train_geometry.train import TrainConfig

    p.add_argument("--config", metavar="FILE",
                   help="JSON/YAML file of TrainConfig fields in their flat form, or the "
                        "config.yaml beside a run (its 'train' section); flags override it")
    p.add_argument("--data", action="append", metavar="PATH[:WEIGHT]",
                   help="shard folder with _info.json; repeat to train on a mix. WEIGHT is "
                        "the share of samples drawn from it (the unweighted folders share the "
                        "rest by size; when every folder has one they are relative weights). "
                        "Replaces the file's data_dir")
    # every other flag comes from the TrainConfig fields (defaults and help live there)
    add_dataclass_arguments(p, TrainConfig,
                            titles={"model": "model", "loader": "data loading",
                                    "aug": "augmentation (--no-augment turns it off)"})


def config_from_args(args):
    """Defaults < ``--config`` file < explicit flags."""
    from shards.cli import dataclass_kwargs, merge_flat
    from train_geometry.train import TrainConfig, file_dict

    d = file_dict(args.config) if args.config else {}
    flags = dataclass_kwargs(args, TrainConfig)
    if args.data:
        flags["data_dir"] = args.data[0] if len(args.data) == 1 else tuple(args.data)
    d = merge_flat(d, flags)
    for key, flag in (("data_dir", "--data"), ("out_dir", "--out")):
        if d.get(key) is None:
            raise ValueError(f"{flag} is required (or '{key}' in --config)")
    return TrainConfig.from_dict(d)


def run(args) -> int:
    from shards.atomic import DiskFullError
    from train_geometry.train import fit

    try:
        config = config_from_args(args)
        result = fit(config)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    except DiskFullError as exc:   # temporary files are gone; last.pt is the last good one
        log.error("%s", exc)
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
