"""Train the geometry module on thickgen shards: ``fit(TrainConfig(...)) -> FitResult``.

Loss (on the G x G grid, thickness in image-width units)::

    loss = L(pred, target) + fg_weight * L(pred, target | target cell > 1/32)

``L`` is the mean absolute error by default (``loss="l1"``: robust, in the units the metrics
report; ``"mse"`` and ``"smooth_l1"`` are available). Background cells are most of the grid, so
the optional foreground term (mean over foreground cells only) keeps thin parts of the object
from being traded for a clean background.

Optimisation: AdamW (default) with linear warmup and cosine decay to ``min_lr_ratio * lr``, or
Adadelta (the paper's choice, ``optimizer="adadelta"``, ``lr=1``), gradient clipping, optional
EMA of the weights (validated, saved as the model weights), bf16 autocast on CUDA,
channels_last, optional ``torch.compile``.

Distributed: run under ``torchrun`` (``WORLD_SIZE`` > 1) and each process trains one rank
(NCCL on CUDA, gloo on CPU). Every rank runs exactly ``steps_per_epoch`` steps per epoch from
an infinite, per-rank-seeded stream (see :mod:`train_geometry.data`); validation is split by
rank and reduced with one ``all_reduce``.

Data: ``data_dir`` is one shard folder or a sequence of ``PATH[:WEIGHT]`` sources mixed by
:mod:`train_geometry.mixing` (per-draw probabilities, epoch length); validation reads every
sample of every source's ``val_split`` once.

Outputs in ``out_dir``: ``config.yaml`` (resolved configuration; ``resolved.sources`` lists each
source's path, weight, probability, samples and passes per epoch), ``metrics.csv``,
``tb/`` (TensorBoard, when installed), ``last.pt`` (model + optimizer + scheduler + step +
data position, for ``resume``), ``best.pt`` (best validation ``val_metric``). Checkpoints
follow :func:`train_geometry.model.save_checkpoint`; their ``extra`` holds ``train_fg_mean``
(mean foreground grid thickness of the training samples seen, for the silhouette baseline),
``framing`` (how the training views frame their objects, :func:`data.measure_framing`; read by
``train_geometry.predict``),
``train_config``, ``step``, ``epoch``, ``step_in_epoch``, ``metrics`` and, in ``last.pt``,
``optimizer``, ``scheduler``, ``raw_state_dict`` (non-EMA weights when EMA is on).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import logging
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Tuple, Union

import torch
import torch.distributed as dist
import torch.nn.functional as F

from shards.atomic import DiskFullError, append_bytes, atomic_write, is_disk_full, write_bytes

from . import mixing
from .data import FOREGROUND, AugmentConfig, LoaderConfig, make_eval_loader
from .data import normalize_images, split_info
from .evaluate import GridMetrics
from .model import GeometryModel, create_geometry_model, read_checkpoint, save_checkpoint
from .skips import BadSampleBudget

__all__ = ["TrainConfig", "FitResult", "fit", "grid_loss", "lr_lambda"]

_logger = logging.getLogger(__name__)

# options that may change between a run and its --resume without a warning
_RUNTIME_FIELDS = ("resume", "stop_after", "progress", "tensorboard", "threads", "log_every",
                   "num_workers", "device", "out_dir", "data_dir", "overwrite",
                   "max_bad_samples", "max_bad_fraction")

# the files of a run in out_dir (a new run refuses to replace them without overwrite)
RUN_FILES = ("last.pt", "best.pt", "metrics.csv", "config.yaml")

_CSV_FIELDS = ("step", "epoch", "split", "loss", "lr", "images_per_s", "mae", "fg_mae", "iou",
               "sum_rel_err", "max_err", "time_s")


@dataclass(frozen=True)
class TrainConfig:
    """Everything :func:`fit` needs (saved as ``config.yaml`` beside the outputs)."""

    data_dir: Union[str, Tuple[str, ...]]     # a folder, or PATH[:WEIGHT] sources (mixing)
    out_dir: str
    train_split: str = "train"
    val_split: Optional[str] = "val"
    # model
    backbone: str = "xception41"
    grid: Optional[int] = None                # default: the shards' grid (manifest), else 19
    input_size: Optional[int] = None          # default: the backbone's pretrained input size
    feature_index: Optional[int] = None       # default: level nearest the grid
    head_channels: int = 256
    pretrained: bool = False
    pretrained_file: Optional[str] = None
    # schedule
    epochs: int = 10
    steps_per_epoch: Optional[int] = None     # default: train samples // (world * batch)
    batch_size: int = 32                      # per rank
    optimizer: str = "adamw"                  # "adamw" | "adadelta"
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 500
    min_lr_ratio: float = 0.01
    grad_clip: float = 1.0                    # 0 = off
    ema_decay: float = 0.0                    # 0 = off, e.g. 0.999
    # loss
    loss: str = "l1"                          # "l1" | "mse" | "smooth_l1"
    fg_weight: float = 0.5
    # data
    augment: bool = True
    aug: AugmentConfig = field(default_factory=AugmentConfig)
    shuffle_buffer: int = 1000
    resampled: bool = True
    num_workers: int = 4
    val_batch_size: Optional[int] = None
    # runtime
    device: str = "auto"                      # "auto" | "cpu" | "cuda" | "cuda:N"
    amp: str = "auto"                         # "auto" (bf16 on CUDA) | "bf16" | "off"
    channels_last: bool = True
    compile: bool = False
    seed: int = 0
    val_every: Optional[int] = None           # steps; default once per epoch
    save_every: Optional[int] = None          # steps; default once per epoch (and at the end)
    log_every: int = 50
    val_metric: str = "mae"
    resume: bool = False                      # continue from out_dir/last.pt when it exists
    stop_after: Optional[int] = None          # end this invocation after N steps (time-limited
                                              # jobs); last.pt is saved, --resume continues
    progress: bool = True
    tensorboard: bool = True
    threads: Optional[int] = None             # torch CPU threads per process
    overwrite: bool = False                   # replace a run already in out_dir (else refuse)
    # damaged data: skip, count, stop past max(max_bad_samples, max_bad_fraction * read)
    max_bad_samples: int = 100
    max_bad_fraction: float = 0.01

    def __post_init__(self):
        if isinstance(self.data_dir, (list, tuple)):
            object.__setattr__(self, "data_dir", tuple(os.fspath(d) for d in self.data_dir))
        mixing.parse_sources(self.data_dir)  # clear errors on bad PATH:WEIGHT specs
        if self.optimizer not in ("adamw", "adadelta"):
            raise ValueError(f"optimizer must be 'adamw' or 'adadelta', got {self.optimizer!r}")
        if self.loss not in ("l1", "mse", "smooth_l1"):
            raise ValueError(f"loss must be 'l1', 'mse' or 'smooth_l1', got {self.loss!r}")
        if self.amp not in ("auto", "bf16", "off"):
            raise ValueError(f"amp must be 'auto', 'bf16' or 'off', got {self.amp!r}")
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError("epochs and batch_size must be >= 1")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.val_metric not in ("mae", "fg_mae", "sum_rel_err", "max_err", "loss"):
            raise ValueError(f"val_metric {self.val_metric!r} not supported")
        for name in ("steps_per_epoch", "val_every", "save_every", "stop_after", "log_every",
                     "val_batch_size"):
            v = getattr(self, name)
            if v is not None and int(v) < 1:   # 0 must not quietly mean "default" / "off"
                raise ValueError(f"{name} must be >= 1 (leave it unset for the default), "
                                 f"got {v}")
        if self.resume and self.overwrite:
            raise ValueError("resume and overwrite exclude each other: resume continues the "
                             "run in out_dir, overwrite replaces it")
        if int(self.max_bad_samples) < 0 or not 0 <= float(self.max_bad_fraction) <= 1:
            raise ValueError(f"max_bad_samples must be >= 0 and max_bad_fraction in [0, 1], "
                             f"got {self.max_bad_samples} and {self.max_bad_fraction}")

    def to_dict(self) -> Dict[str, Any]:
        d = dataclasses.asdict(self)
        d["aug"]["scale"] = list(self.aug.scale)
        if isinstance(self.data_dir, tuple):
            d["data_dir"] = list(self.data_dir)
        return d

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "TrainConfig":
        d = dict(d)
        if isinstance(d.get("aug"), dict):
            a = dict(d["aug"])
            if "scale" in a:
                a["scale"] = tuple(a["scale"])
            d["aug"] = AugmentConfig(**a)
        return cls(**d)


@dataclass
class FitResult:
    """What :func:`fit` did (rank 0's view; ``steps_per_rank`` gathered from every rank)."""

    out_dir: str
    last_checkpoint: str
    best_checkpoint: Optional[str]
    step: int
    epoch: int
    steps_per_epoch: int
    world_size: int
    steps_per_rank: List[int]
    train_fg_mean: float
    best_val: Optional[float]
    history: List[Dict[str, Any]]
    resumed_from_step: int = 0
    bad_samples: int = 0          # damaged samples skipped (lost), over the whole run


# ------------------------------------------------------------------------------------ helpers

def grid_loss(pred: torch.Tensor, target: torch.Tensor, kind: str = "l1",
              fg_weight: float = 0.0) -> torch.Tensor:
    """Loss on (B, G, G) grids (see the module docstring)."""
    if kind == "l1":
        e = (pred - target).abs()
    elif kind == "mse":
        e = (pred - target) ** 2
    else:
        e = F.smooth_l1_loss(pred, target, reduction="none", beta=0.05)
    loss = e.mean()
    if fg_weight > 0:
        fg = target > FOREGROUND
        loss = loss + fg_weight * (e * fg).sum() / fg.sum().clamp_min(1)
    return loss


def lr_lambda(step: int, warmup: int, total: int, min_ratio: float) -> float:
    """Linear warmup to 1 over ``warmup`` steps, then cosine decay to ``min_ratio`` at ``total``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    span = max(1, total - warmup)
    p = min(1.0, (step - warmup) / span)
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * p))


class _EMA:
    """Exponential moving average of a model's parameters and float buffers."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: torch.nn.Module):
        for k, v in model.state_dict().items():
            s = self.shadow[k]
            if v.dtype.is_floating_point:
                s.lerp_(v.detach(), 1 - self.decay)
            else:
                s.copy_(v)


def _dist_setup(config: TrainConfig) -> Tuple[int, int, torch.device, bool]:
    """(rank, world, device, we_initialised)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if config.device == "auto":
        use_cuda = torch.cuda.is_available()
    else:
        use_cuda = config.device.startswith("cuda")
    init = False
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
        init = True
    rank = dist.get_rank() if dist.is_initialized() else 0
    world = dist.get_world_size() if dist.is_initialized() else 1
    if use_cuda:
        if config.device.startswith("cuda:"):
            dev = torch.device(config.device)
        else:
            dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(dev)
    else:
        dev = torch.device("cpu")
    return rank, world, dev, init


def _all_reduce(t: torch.Tensor, world: int, device) -> torch.Tensor:
    if world == 1:
        return t
    x = t.to(device)
    dist.all_reduce(x)
    return x.cpu()


class _Logs:
    """metrics.csv + TensorBoard (rank 0 only)."""

    def __init__(self, out_dir: str, enabled: bool, tensorboard: bool, append: bool):
        self.enabled = enabled
        self.tb = None
        if not enabled:
            return
        self.path = os.path.join(out_dir, "metrics.csv")
        if not (append and os.path.exists(self.path)):
            write_bytes(self.path, self._csv(None), fsync=False)
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self.tb = SummaryWriter(os.path.join(out_dir, "tb"))
            except ImportError as exc:  # tensorboard is optional
                _logger.warning("TensorBoard logging off (%s)", exc)

    @staticmethod
    def _csv(row: Optional[Dict[str, Any]]) -> bytes:
        """The header (``row=None``) or one row, as CSV bytes."""
        buf = io.StringIO(newline="")
        w = csv.DictWriter(buf, fieldnames=_CSV_FIELDS, extrasaction="ignore")
        w.writeheader() if row is None else w.writerow(row)
        return buf.getvalue().encode("utf-8")

    def log(self, row: Dict[str, Any]):
        if not self.enabled:
            return
        append_bytes(self.path, self._csv(row))   # all or nothing, even on a full disk
        if self.tb is not None:
            for k, v in row.items():
                if k not in ("step", "epoch", "split") and isinstance(v, (int, float)):
                    self.tb.add_scalar(f"{row['split']}/{k}", v, row["step"])

    def close(self):
        if self.tb is not None:
            self.tb.close()


def _save_yaml(path: str, data: Dict[str, Any]):
    import yaml

    with atomic_write(path, "w") as f:
        yaml.safe_dump(data, f, sort_keys=False)


def _claim_out_dir(config: TrainConfig, out_dir: str, is_main: bool, world: int) -> None:
    """Refuse to replace a run in ``out_dir`` unless resuming or ``overwrite`` (which removes
    the old run's files first, so no stale ``best.pt`` survives)."""
    existing = [f for f in RUN_FILES if os.path.exists(os.path.join(out_dir, f))]
    if existing and not (config.resume or config.overwrite):
        raise ValueError(f"{out_dir} already holds a run ({', '.join(existing)}): resume it "
                         "(--resume), replace it (--overwrite) or choose another --out")
    if config.resume and existing and "last.pt" not in existing and is_main:
        _logger.warning("%s: --resume but no last.pt: starting a new run (replacing %s)",
                        out_dir, ", ".join(existing))
    if world > 1:
        dist.barrier()                  # every rank has looked before rank 0 changes anything
    if config.overwrite and existing and is_main:
        _logger.warning("%s: --overwrite: removing the previous run (%s)", out_dir,
                        ", ".join(existing))
        for f in existing:
            os.remove(os.path.join(out_dir, f))
        shutil.rmtree(os.path.join(out_dir, "tb"), ignore_errors=True)


_LAST_KEYS = ("optimizer", "scheduler", "step", "epoch", "step_in_epoch", "steps_per_epoch",
              "fg_sum", "fg_count")


def _read_last(path: str) -> Dict[str, Any]:
    """``last.pt`` for resuming; ``ValueError`` naming the file and the reason when it is
    truncated, corrupt or lacks the trainer's state."""
    ck = read_checkpoint(path)
    ex = ck.get("extra")
    missing = [k for k in _LAST_KEYS if not isinstance(ex, dict) or k not in ex]
    if missing:
        raise ValueError(f"checkpoint {path!r} cannot be resumed: no {', '.join(missing)} "
                         "(not a last.pt written by train-geometry fit?)")
    return ck


# ------------------------------------------------------------------------------------ fit

def validate(model: GeometryModel, config: TrainConfig, lcfg: LoaderConfig, rank: int,
             world: int, device, amp_dtype,
             budget: Optional[BadSampleBudget] = None) -> Dict[str, float]:
    """Validation metrics of ``model`` on ``config.val_split`` (all ranks take part); damaged
    validation samples are skipped and counted in ``budget`` (when given)."""
    model.eval()
    m = GridMetrics()
    loss_sum = torch.zeros(2, dtype=torch.float64)
    vcfg = dataclasses.replace(lcfg, batch_size=config.val_batch_size or lcfg.batch_size,
                               augment=False)
    with torch.no_grad():
        for batch in make_eval_loader(mixing.source_paths(config.data_dir), config.val_split,
                                      vcfg, rank=rank, world=world, with_silhouette=False):
            if budget is not None:
                budget.add(batch["skipped"], len(batch["key"]), "validation")
            if not batch["key"]:
                continue
            x = normalize_images(batch["image"], model.config.mean, model.config.std, device,
                                 config.channels_last)
            with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
                pred = model(x).float()
            t = batch["target"].to(device)
            loss_sum += torch.tensor([grid_loss(pred, t, config.loss, config.fg_weight).item()
                                      * len(t), len(t)], dtype=torch.float64)
            m.update(pred, t)
    m.state = _all_reduce(m.state, world, device)
    loss_sum = _all_reduce(loss_sum, world, device)
    out = m.result()
    out["loss"] = float(loss_sum[0] / max(loss_sum[1], 1))
    model.train()
    return out


def fit(config: TrainConfig) -> FitResult:
    """Train (or resume) the geometry module; see the module docstring for the outputs."""
    rank, world, device, we_init = _dist_setup(config)
    try:
        return _fit(config, rank, world, device)
    except OSError as exc:   # a full disk anywhere (checkpoints, logs, TensorBoard): one line
        if is_disk_full(exc) and not isinstance(exc, DiskFullError):
            raise DiskFullError(exc.filename or os.path.abspath(config.out_dir)) from exc
        raise
    finally:
        if we_init:
            dist.destroy_process_group()


def _fit(config: TrainConfig, rank: int, world: int, device: torch.device) -> FitResult:
    if config.threads:
        torch.set_num_threads(int(config.threads))
    torch.manual_seed(config.seed)  # same initial weights on every rank
    out_dir = os.path.abspath(config.out_dir)
    os.makedirs(out_dir, exist_ok=True)
    is_main = rank == 0
    last_path, best_path = os.path.join(out_dir, "last.pt"), os.path.join(out_dir, "best.pt")
    _claim_out_dir(config, out_dir, is_main, world)

    mix = mixing.resolve_mix(config.data_dir, config.train_split)
    if config.val_split:
        try:
            for path in mix.paths:
                split_info(path, config.val_split)  # fail early on a missing split
        except ValueError as exc:
            raise ValueError(f"{exc} (validation split; val_split=None / --val-split '' "
                             "trains without validation)") from exc
    steps_per_epoch = (config.steps_per_epoch
                       or max(1, mix.num_samples // (world * config.batch_size)))
    total_steps = steps_per_epoch * config.epochs
    sources = mix.describe(steps_per_epoch * world * config.batch_size)

    resuming = config.resume and os.path.exists(last_path)
    model = create_geometry_model(  # no pretrained download when the weights come from last.pt
        config.backbone, grid=config.grid or mix.grid or 19,
        pretrained=config.pretrained and not resuming,
        pretrained_file=None if resuming else config.pretrained_file,
        input_size=config.input_size, feature_index=config.feature_index,
        head_channels=config.head_channels)
    mcfg = model.config
    model.to(device)
    if config.channels_last:
        model.to(memory_format=torch.channels_last)
    amp_dtype = None
    if config.amp == "bf16" or (config.amp == "auto" and device.type == "cuda"
                                and torch.cuda.is_bf16_supported()):
        amp_dtype = torch.bfloat16

    if config.optimizer == "adamw":
        decay = [p for n, p in model.named_parameters() if p.ndim > 1]
        no_decay = [p for n, p in model.named_parameters() if p.ndim <= 1]
        opt = torch.optim.AdamW([{"params": decay, "weight_decay": config.weight_decay},
                                 {"params": no_decay, "weight_decay": 0.0}], lr=config.lr)
    else:
        opt = torch.optim.Adadelta(model.parameters(), lr=config.lr,
                                   weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_lambda(s, config.warmup_steps, total_steps, config.min_lr_ratio))
    ema = _EMA(model, config.ema_decay) if config.ema_decay > 0 else None

    step = epoch = step_in_epoch = 0
    best_val: Optional[float] = None
    fg = torch.zeros(2, dtype=torch.float64)  # this rank's foreground sum / count since start
    history: List[Dict[str, Any]] = []
    resumed_from = 0
    budget = BadSampleBudget(config.max_bad_samples, config.max_bad_fraction)
    if resuming:
        ck = _read_last(last_path)
        ex = ck["extra"]
        if ck.get("model_config") != mcfg.to_dict():
            raise ValueError(f"{last_path}: saved model {ck.get('model_config')} differs from "
                             f"this run's {mcfg.to_dict()}")
        if ex.get("steps_per_epoch") != steps_per_epoch:
            raise ValueError(f"{last_path}: saved with {ex.get('steps_per_epoch')} steps per "
                             f"epoch, this run has {steps_per_epoch} (same data, batch, world?)")
        saved_tc = ex.get("train_config") or {}
        if saved_tc.get("optimizer", config.optimizer) != config.optimizer:
            raise ValueError(f"{last_path}: saved with optimizer {saved_tc.get('optimizer')!r}, "
                             f"this run asks for {config.optimizer!r}: resume with the same "
                             "optimizer or train into a new --out")
        changed = sorted(k for k in saved_tc if k not in _RUNTIME_FIELDS
                         and saved_tc[k] != config.to_dict().get(k, saved_tc[k]))
        saved_p = [round(s["probability"], 9) for s in ex.get("data_sources") or []]
        if saved_p and saved_p != [round(s["probability"], 9) for s in sources] and is_main:
            _logger.warning("%s: resuming with another data mix: probabilities %s -> %s",
                            last_path, saved_p, [s["probability"] for s in sources])
        if changed and is_main:
            _logger.warning("%s: resuming with changed options %s (the schedule, lr and weight "
                            "decay follow this run's values)", last_path,
                            ", ".join(f"{k}: {saved_tc[k]!r} -> {config.to_dict().get(k)!r}"
                                      for k in changed))
        model.load_state_dict(ex.get("raw_state_dict") or ck["state_dict"])
        opt.load_state_dict(ex["optimizer"])
        sched.load_state_dict(ex["scheduler"])
        # the saved optimizer/scheduler state carries the old run's lr and weight decay: keep
        # the moments and the step, but follow this run's options (lr, warmup, epochs, ...)
        wds = ([config.weight_decay, 0.0] if config.optimizer == "adamw"
               else [config.weight_decay])
        sched.base_lrs = [float(config.lr)] * len(opt.param_groups)
        factor = lr_lambda(sched.last_epoch, config.warmup_steps, total_steps,
                           config.min_lr_ratio)
        for g, wd in zip(opt.param_groups, wds):
            g["initial_lr"] = float(config.lr)
            g["lr"] = float(config.lr) * factor
            g["weight_decay"] = wd
        sched._last_lr = [g["lr"] for g in opt.param_groups]
        if ema is not None:
            ema.shadow = {k: v.to(device) for k, v in ck["state_dict"].items()}
        step, epoch, step_in_epoch = int(ex["step"]), int(ex["epoch"]), int(ex["step_in_epoch"])
        best_val = ex.get("best_val")
        if is_main:
            fg = torch.tensor([ex["fg_sum"], ex["fg_count"]], dtype=torch.float64)
        history = list(ex.get("history", []))
        budget = BadSampleBudget(config.max_bad_samples, config.max_bad_fraction,
                                 int(ex.get("bad_samples", 0)), int(ex.get("samples_read", 0)))
        resumed_from = step
        _logger.info("resumed from %s at step %d (epoch %d, step %d in epoch)", last_path,
                     step, epoch, step_in_epoch)

    train_model = model
    if world > 1:
        train_model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)
    if config.compile:
        train_model = torch.compile(train_model)

    lcfg = LoaderConfig(input_size=mcfg.input_size, grid=mcfg.grid, batch_size=config.batch_size,
                        num_workers=config.num_workers, shuffle_buffer=config.shuffle_buffer,
                        resampled=config.resampled, augment=config.augment, aug=config.aug,
                        seed=config.seed, pin_memory=device.type == "cuda")
    framing = mixing.measure_framing(mix, config.train_split)  # cheap, same on all ranks
    if is_main:
        resolved = {"train": config.to_dict(), "model": mcfg.to_dict(), "framing": framing,
                    "resolved": {"world_size": world, "device": str(device),
                                 "amp": str(amp_dtype) if amp_dtype else "off",
                                 "steps_per_epoch": steps_per_epoch, "total_steps": total_steps,
                                 "train_samples": mix.num_samples,
                                 "global_batch": config.batch_size * world,
                                 "sources": sources}}
        _save_yaml(os.path.join(out_dir, "config.yaml"), resolved)
    logs = _Logs(out_dir, is_main, config.tensorboard, append=resumed_from > 0)

    def checkpoint_extra(for_resume: bool, metrics=None) -> Dict[str, Any]:
        tot = _all_reduce(fg.clone(), world, device)
        ex = {"train_config": config.to_dict(), "step": step, "epoch": epoch,
              "step_in_epoch": step_in_epoch, "steps_per_epoch": steps_per_epoch,
              "world_size": world, "fg_sum": float(tot[0]), "fg_count": float(tot[1]),
              "train_fg_mean": float(tot[0] / tot[1]) if tot[1] > 0 else float("nan"),
              "best_val": best_val, "metrics": metrics or {}, "history": history,
              "framing": framing, "data_sources": sources,
              "bad_samples": budget.count, "samples_read": budget.seen,
              "data_position": {"epoch": epoch, "step_in_epoch": step_in_epoch,
                                "stream_seed": [config.seed, step]}}
        if for_resume:
            ex["optimizer"] = opt.state_dict()
            ex["scheduler"] = sched.state_dict()
            if ema is not None:
                ex["raw_state_dict"] = model.state_dict()
        return ex

    def save(path, for_resume=True, metrics=None):
        ex = checkpoint_extra(for_resume, metrics)  # collective: every rank calls it
        if is_main:
            save_checkpoint(path, model, ex, state_dict=ema.shadow if ema else None)

    def eval_model():
        if ema is None:
            return model
        m = create_geometry_model(config=mcfg).to(device)
        if config.channels_last:
            m.to(memory_format=torch.channels_last)
        m.load_state_dict(ema.shadow)
        return m

    pbar = None
    if is_main and config.progress:
        from tqdm.auto import tqdm
        pbar = tqdm(total=total_steps, initial=step, unit="step", dynamic_ncols=True)
    stream = iter(mixing.make_train_loader(mix, config.train_split, lcfg, rank=rank,
                                           world=world, start_step=step))
    steps_done = 0
    model.train()
    t_log, n_log = time.perf_counter(), 0
    loss_log = torch.zeros((), device=device)  # summed on the device: no sync every step
    t0 = time.perf_counter()
    try:
        while epoch < config.epochs:
            while step_in_epoch < steps_per_epoch:
                batch = next(stream)
                budget.add(batch["skipped"], len(batch["key"]))
                if not batch["key"]:
                    continue
                x = normalize_images(batch["image"], mcfg.mean, mcfg.std, device,
                                     config.channels_last)
                t = batch["target"].to(device, non_blocking=True)
                with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
                    pred = train_model(x)
                loss = grid_loss(pred.float(), t, config.loss, config.fg_weight)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if config.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
                opt.step()
                sched.step()
                if ema is not None:
                    ema.update(model)
                fg += torch.stack([batch["fg_sum"].double().sum(), batch["fg_count"].double().sum()])
                step += 1
                step_in_epoch += 1
                steps_done += 1
                n_log += len(t)
                loss_log += loss.detach()
                if pbar is not None:
                    pbar.update(1)
                if step % config.log_every == 0 or step_in_epoch == steps_per_epoch:
                    dt = time.perf_counter() - t_log
                    ips = n_log * world / max(dt, 1e-9)
                    k = max(1, n_log // len(t))
                    row = {"step": step, "epoch": epoch, "split": "train",
                           "loss": float(loss_log) / k, "lr": sched.get_last_lr()[0],
                           "images_per_s": ips, "time_s": time.perf_counter() - t0}
                    logs.log(row)
                    history.append(row)
                    if pbar is not None:
                        pbar.set_postfix(loss=f"{row['loss']:.4f}", img_s=f"{ips:.1f}")
                    t_log, n_log = time.perf_counter(), 0
                    loss_log.zero_()
                end_of_epoch = step_in_epoch == steps_per_epoch
                if config.val_split and ((config.val_every and step % config.val_every == 0)
                                         or (not config.val_every and end_of_epoch)):
                    vm = validate(eval_model(), config, lcfg, rank, world, device, amp_dtype,
                                  budget)
                    row = {"step": step, "epoch": epoch, "split": "val",
                           "time_s": time.perf_counter() - t0, **vm}
                    logs.log(row)
                    history.append(row)
                    v = vm[config.val_metric]
                    if best_val is None or v < best_val:
                        best_val = v
                        save(best_path, for_resume=False, metrics=vm)
                if end_of_epoch:
                    epoch, step_in_epoch = epoch + 1, 0
                if (config.save_every and step % config.save_every == 0) or end_of_epoch:
                    save(last_path)
                if config.stop_after and steps_done >= config.stop_after:
                    if not end_of_epoch:
                        save(last_path)
                    break
                if end_of_epoch:
                    break
            if config.stop_after and steps_done >= config.stop_after:
                break
        steps_per_rank = [steps_done]
        if world > 1:
            gathered: List[Any] = [None] * world
            dist.all_gather_object(gathered, steps_done)
            steps_per_rank = [int(g) for g in gathered]
        extra = checkpoint_extra(False)
    finally:
        if pbar is not None:
            pbar.close()
        logs.close()
        del stream
    if not config.val_split and is_main:  # no validation: the last weights are the best we know
        with open(last_path, "rb") as src, atomic_write(best_path) as dst:
            shutil.copyfileobj(src, dst)
    return FitResult(out_dir=out_dir, last_checkpoint=last_path,
                     best_checkpoint=best_path if os.path.exists(best_path) else None,
                     step=step, epoch=epoch, steps_per_epoch=steps_per_epoch, world_size=world,
                     steps_per_rank=steps_per_rank, train_fg_mean=extra["train_fg_mean"],
                     best_val=best_val, history=history, resumed_from_step=resumed_from,
                     bad_samples=budget.count)
