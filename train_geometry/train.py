"""Train the geometry module on thickgen shards: ``fit(TrainConfig(...)) -> FitResult``.

Loss (on the G x G grid, thickness in image-width units)::

    loss = L(pred, target) + fg_weight * L(pred, target | target cell > 1/32)
           + sum_weight * mean over images |ln o1(pred) - ln o1(target)|
           + peak_weight * mean over images |ln peak(pred) - ln max(target)|

``L`` is the mean absolute error by default (``loss="l1"``: robust, in the units the metrics
report; ``"mse"`` and ``"smooth_l1"`` are available). Background cells are most of the grid, so
the optional foreground term (mean over foreground cells only) keeps thin parts of the object
from being traded for a clean background. The optional volume term (``sum_weight``, off by
default; :func:`volume_log_error`) scores each image's mask as a whole, by what the image2mass
volume feature reads from it: ``o1`` (``sum_kind="o1"``, the occupied share of the mask's box,
:func:`train_geometry.features.geometric_features`) or the plain grid sum (``sum_kind="sum"``).
The optional peak term (``peak_weight``, off by default; :func:`peak_log_error`) compares the
peak the head predicts (``head="peak_shape"``, :class:`train_geometry.model.PeakShapeHead`;
the grid's maximum with the dense head) with the true grid's maximum.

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
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import torch
import torch.distributed as dist
import torch.nn.functional as F

from shards.atomic import DiskFullError, append_bytes, atomic_write, is_disk_full, write_bytes
from shards.cli import fingerprint, flat_names, flatten, load_config_file, opt, unflatten

from . import mixing
from .data import FOREGROUND, LoaderConfig, LoaderOptions, eval_loader
from .data import normalize_images, split_info
from .evaluate import GridMetrics
from .features import fit_rect
from .model import HEADS, GeometryConfig, GeometryModel, ModelOptions, create_geometry_model
from .model import read_checkpoint, resolve_device, save_checkpoint
from .skips import BadSampleBudget

__all__ = ["TrainConfig", "FitResult", "fit", "grid_loss", "log_l1", "volume_log_error",
           "peak_log_error", "lr_lambda", "RUN_FILES"]

log = logging.getLogger(__name__)

# the files of a run in out_dir (a new run refuses to replace them without overwrite)
RUN_FILES = ("last.pt", "best.pt", "metrics.csv", "config.yaml")

_CSV_FIELDS = ("step", "epoch", "split", "loss", "lr", "images_per_s", "mae", "fg_mae", "iou",
               "sum_rel_err", "max_err", "time_s")

OPTIMIZERS = ("adamw", "adadelta")
LOSSES = ("l1", "mse", "smooth_l1", "log_l1")
#: what the volume term (``sum_weight``) compares per image: ln o1 or ln of the grid's sum
SUM_KINDS = ("o1", "o1_fg", "sum")
#: scale of the ``log_l1`` loss (image widths): below it errors count as in L1, above it relatively
LOG_L1_SCALE = FOREGROUND
AMP_MODES = ("auto", "bf16", "off")
VAL_METRICS = ("mae", "fg_mae", "sum_rel_err", "max_err", "loss")


@dataclass(frozen=True)
class TrainConfig:
    """Everything :func:`fit` needs, one nested config per concern: :class:`ModelOptions`
    (``model``) and :class:`LoaderOptions` (``loader``, with :class:`AugmentConfig` as
    ``loader.aug``); the rest is the schedule and the runtime.

    On disk (``config.yaml``'s ``train``, checkpoints' ``extra["train_config"]``) it is one
    flat mapping, :meth:`to_dict` (``model`` and ``loader`` spliced in, ``aug`` a mapping):
    the same keys in the same order as before the configs were nested, so old runs resume.
    Fields marked ``runtime`` may change between a run and its ``--resume`` without a warning;
    :meth:`fingerprint` is the rest. Build one from the flat form with :meth:`from_dict`, from
    a file (a flat mapping, or the ``config.yaml`` beside a run) with :meth:`read`.
    """

    data_dir: Union[str, Tuple[str, ...]] = opt(
        help="a folder, or PATH[:WEIGHT] sources (mixing)", runtime=True, cli=False)
    out_dir: str = opt(help="output folder (checkpoints, logs, config.yaml)", flag="--out",
                       runtime=True)
    train_split: str = opt("train", "training split")
    val_split: Optional[str] = opt("val", "validation split")
    model: ModelOptions = opt(default_factory=ModelOptions, flat=True)
    # schedule
    epochs: int = opt(10, "epochs")
    steps_per_epoch: Optional[int] = opt(None, "N >= 1 (unset: train samples // (world size "
                                               "* batch size))")
    batch_size: int = opt(32, "samples per step and process")
    optimizer: str = opt("adamw", "adamw, or adadelta (the paper's, with lr 1)",
                         choices=OPTIMIZERS)
    lr: float = opt(1e-3, "peak learning rate")
    weight_decay: float = opt(0.01, "weight decay")
    warmup_steps: int = opt(500, "linear warmup steps")
    min_lr_ratio: float = opt(0.01, "cosine decay ends at lr * this")
    grad_clip: float = opt(1.0, "gradient norm clip, 0 = off")
    ema_decay: float = opt(0.0, "EMA decay of the weights, 0 = off, e.g. 0.999", flag="--ema")
    # loss
    loss: str = opt("l1", "grid loss", choices=LOSSES)
    fg_weight: float = opt(0.5, "weight of the extra foreground-cell loss term")
    # data
    loader: LoaderOptions = opt(default_factory=LoaderOptions, flat=True)
    val_batch_size: Optional[int] = opt(None, "validation batch (unset: --batch-size)")
    # runtime
    device: str = opt("auto", "auto, cpu, cuda or cuda:N", runtime=True)
    amp: str = opt("auto", "auto: bf16 on CUDA", choices=AMP_MODES)
    channels_last: bool = opt(True, "NHWC memory format")
    compile: bool = opt(False, "torch.compile the model")
    seed: int = opt(0, "seed of the weights and the sample stream")
    val_every: Optional[int] = opt(None, "validate every N steps (unset: every epoch)")
    save_every: Optional[int] = opt(None, "save last.pt every N steps (unset: every epoch)")
    log_every: int = opt(50, "log the training loss every N steps", runtime=True)
    val_metric: str = opt("mae", "validation metric that picks best.pt", choices=VAL_METRICS)
    resume: bool = opt(False, "continue from OUT/last.pt when it exists", runtime=True)
    stop_after: Optional[int] = opt(None, "end this invocation after N steps (time-limited "
                                          "jobs); last.pt is saved, --resume continues",
                                    runtime=True)
    progress: bool = opt(True, "progress bar", runtime=True)
    tensorboard: bool = opt(True, "TensorBoard logs in OUT/tb", runtime=True)
    threads: Optional[int] = opt(None, "torch CPU threads per process", runtime=True)
    overwrite: bool = opt(False, "replace the run in OUT (without it, and without --resume, "
                                 "fit refuses an OUT that holds last.pt, best.pt, metrics.csv "
                                 "or config.yaml)", runtime=True)
    # damaged data: skip, count, stop past max(max_bad_samples, max_bad_fraction * read)
    max_bad_samples: int = opt(100, "damaged samples (unreadable shards or samples) skipped "
                                    "and logged before training stops, or --max-bad-fraction "
                                    "of the samples read if that is more", runtime=True)
    max_bad_fraction: float = opt(0.01, "see --max-bad-samples", runtime=True)
    # loss, added after the fields above (last, so that older runs' keys keep their order)
    sum_weight: float = opt(0.0, "weight of the volume term: mean over the images with a "
                                 "non-empty true mask of |ln X(pred) - ln X(target)|, X "
                                 "chosen by --sum-kind; 0 = off")
    sum_kind: str = opt("o1", "what the volume term compares: o1 (mask sum over foreground "
                              "cells / (minAreaRect area * max), the occupancy of "
                              "o1*L*W*H), o1_fg (the same read on the true mask's "
                              "foreground cells: no gradient outside them) or sum (the sum "
                              "of all cells)", choices=SUM_KINDS)
    # the model's head and its peak term, added after sum_kind (a model option, kept here so
    # that the flat keys of older runs keep their order)
    head: str = opt("dense", "dense (one value per cell), peak_shape (a per-image peak "
                             "times a per-cell shape in [0, 1]), peak_norm (the same, the "
                             "shape divided by its maximum) or dense_peak (the dense "
                             "grid rescaled so its maximum is a per-image peak)",
                    choices=HEADS)
    peak_weight: float = opt(0.0, "weight of the peak term: mean over the images with a "
                                  "non-empty true mask of |ln peak - ln max(target)|, peak "
                                  "the head's (peak_shape, peak_norm, dense_peak) or the "
                                  "grid's maximum (dense); 0 = off")

    def __post_init__(self):
        if isinstance(self.data_dir, (list, tuple)):
            object.__setattr__(self, "data_dir", tuple(os.fspath(d) for d in self.data_dir))
        mixing.parse_sources(self.data_dir)  # clear errors on bad PATH:WEIGHT specs
        for f in dataclasses.fields(self):   # the choices the fields declare (opt(choices=))
            allowed = f.metadata.get("choices")
            if allowed and getattr(self, f.name) not in allowed:
                raise ValueError(f"{f.name} must be one of {', '.join(map(repr, allowed))}, "
                                 f"got {getattr(self, f.name)!r}")
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError("epochs and batch_size must be >= 1")
        for name in ("sum_weight", "peak_weight"):
            w = getattr(self, name)
            if not (math.isfinite(w) and w >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {w}")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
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
        """The flat on-disk form (see the class docstring)."""
        return flatten(self)

    def fingerprint(self) -> Dict[str, Any]:
        """:meth:`to_dict` without the ``runtime`` fields: what ``--resume`` compares."""
        return fingerprint(self)

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "TrainConfig":
        """Inverse of :meth:`to_dict` (missing keys take the defaults; unknown keys are a
        ``ValueError``)."""
        return unflatten(cls, d)

    @classmethod
    def read(cls, path: str) -> "TrainConfig":
        """A configuration file (JSON/YAML): a flat :meth:`to_dict` mapping, or the
        ``config.yaml`` written beside a run (its ``train`` section)."""
        return cls.from_dict(file_dict(path))


def file_dict(path: str) -> Dict[str, Any]:
    """The flat TrainConfig mapping in a JSON/YAML file (``config.yaml`` of a run: its
    ``train`` section); ``ValueError`` naming the file."""
    d = load_config_file(path)
    if isinstance(d.get("train"), dict) and "resolved" in d:   # config.yaml beside a run
        d = d["train"]
    unknown = sorted(set(d) - set(flat_names(TrainConfig)))
    if unknown:
        raise ValueError(f"{path}: unknown TrainConfig fields: {', '.join(unknown)}")
    return d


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
              fg_weight: float = 0.0, sum_weight: float = 0.0,
              sum_kind: str = "o1", peak: Optional[torch.Tensor] = None,
              peak_weight: float = 0.0) -> torch.Tensor:
    """Loss on (B, G, G) grids (see the module docstring); ``sum_weight`` adds
    ``sum_weight * mean(volume_log_error(pred, target, sum_kind))`` over the images where that
    error is defined (none: the term is 0); ``peak_weight`` adds ``peak_weight *
    mean(peak_log_error(peak, target))`` likewise (``peak`` (B,): the head's peak, default
    the grid's maximum)."""
    if kind == "l1":
        e = (pred - target).abs()
    elif kind == "log_l1":
        e = log_l1(pred, target)
    elif kind == "mse":
        e = (pred - target) ** 2
    else:
        e = F.smooth_l1_loss(pred, target, reduction="none", beta=0.05)
    loss = e.mean()
    if fg_weight > 0:
        fg = target > FOREGROUND
        loss = loss + fg_weight * _masked_mean(e, fg)
    if sum_weight > 0:
        loss = loss + sum_weight * _masked_mean(*volume_log_error(pred, target, sum_kind))
    if peak_weight > 0:
        loss = loss + peak_weight * _masked_mean(*peak_log_error(
            pred.amax(dim=(1, 2)) if peak is None else peak, target))
    return loss


def _masked_mean(e: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``e`` over the True entries of the bool ``mask`` (same shape); 0 where none."""
    return (e * mask).sum() / mask.sum().clamp_min(1)


def _config_loss(pred: torch.Tensor, target: torch.Tensor, peak: torch.Tensor,
                 config: "TrainConfig") -> torch.Tensor:
    """:func:`grid_loss` of (B, G, G) ``pred`` against ``target`` with the (B,) head's
    ``peak`` and ``config``'s loss options (the training step's and validation's loss)."""
    return grid_loss(pred, target, config.loss, config.fg_weight, config.sum_weight,
                     config.sum_kind, peak, config.peak_weight)


def _forward(model: torch.nn.Module, model_config: GeometryConfig, batch: Dict[str, Any],
             config: "TrainConfig", device: torch.device, amp_dtype
             ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(pred, target, loss)`` of a batch (the training step's and validation's forward):
    the batch's images normalised with ``model_config``'s mean/std, ``model`` (the module to
    call: the DDP / compiled wrapper while training) under autocast with ``amp_dtype``,
    ``pred`` (B, G, G) float32, ``target`` (B, G, G) on ``device``, :func:`_config_loss`."""
    x = normalize_images(batch["image"], model_config.mean, model_config.std, device,
                         config.channels_last)
    t = batch["target"].to(device, non_blocking=True)
    with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
        pred, peak = model(x, with_peak=True)
    pred = pred.float()
    return pred, t, _config_loss(pred, t, peak.float(), config)


def peak_log_error(peak: torch.Tensor, target: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Per-image ``|ln peak - ln max(target)|`` of a (B,) predicted peak against (B, G, G)
    target grids, the peak term of :func:`grid_loss`.

    Returns
    -------
    err : (B,) float, 0 where the target has no foreground cell (``> 1/32``); ok : (B,) bool.
    """
    m = target.amax(dim=(1, 2))
    ok = m > FOREGROUND
    tiny = torch.finfo(peak.dtype).tiny
    err = (torch.log(peak.float().clamp_min(tiny)) - torch.log(m.float().clamp_min(tiny))).abs()
    return torch.where(ok, err, torch.zeros_like(err)), ok


def _rect_areas(grids: torch.Tensor) -> torch.Tensor:
    """Area ``A`` of the minimum-area rectangle around each grid's foreground cells
    (:func:`train_geometry.features.fit_rect`, cells^2), 0 where there is none.

    ``grids`` (N, G, G) -> (N,) float64 on ``grids``' device. ``A`` is OpenCV's
    ``minAreaRect`` (rotating calipers on the hull of the cell corners): it runs on the CPU,
    so the grids cross to the host in one copy (one device sync) and the areas come back in
    one. A device version would not give ``fit_rect``'s numbers to the bit, and ``A`` depends
    only on which cells cross the threshold.
    """
    host = grids.detach().float().cpu().numpy()
    area = [(r.area if r is not None else 0.0) for r in map(fit_rect, host)]
    return torch.tensor(area, dtype=torch.float64).to(grids.device)


def _log_o1(grid: torch.Tensor, area: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """``ln o1`` of each (G, G) grid of ``grid`` (B, G, G) and whether it is defined (B,) bool.

    ``o1 = S / (A * M)`` as in :func:`train_geometry.features.geometric_features`: ``S`` the
    sum of the foreground cells (``> 1/32``), ``M`` the maximum, both in cells (x G), ``A``
    (``area`` (B,), :func:`_rect_areas`) the area of the minimum-area rectangle around the
    foreground cells. ``A`` depends on which cells cross the threshold, not smoothly on their
    values: it enters as a constant, so the gradient flows through ``S`` (up on every
    foreground cell) and ``M`` (down on the maximum cell). Undefined (False, value 0) where no
    cell is foreground.
    """
    g = grid.shape[-1]
    fg = grid > FOREGROUND
    ok = fg.flatten(1).any(dim=1)
    s = (grid * fg).sum(dim=(1, 2)) * g
    m = grid.amax(dim=(1, 2)) * g
    a = area.to(grid.dtype)
    tiny = torch.finfo(grid.dtype).tiny
    lo = torch.log(s.clamp_min(tiny)) - torch.log(a.clamp_min(tiny)) - torch.log(m.clamp_min(tiny))
    return torch.where(ok, lo, torch.zeros_like(lo)), ok


def volume_log_error(pred: torch.Tensor, target: torch.Tensor,
                     kind: str = "o1") -> Tuple[torch.Tensor, torch.Tensor]:
    """Per-image ``|ln X(pred) - ln X(target)|`` of (B, G, G) grids, the volume term of
    :func:`grid_loss`.

    ``kind="o1"``: ``X`` is the occupancy ``o1`` that the volume estimate ``o1 * L * W * H``
    reads from the mask (see :func:`_log_o1`; the metric's own definition), defined where both
    the prediction and the target have a foreground cell. ``kind="o1_fg"``: ``o1`` of the prediction read on the
    *target's* foreground cells (``S`` and ``M`` over those cells, the target's rectangle,
    which cancels): ``|ln(S_p / S_t) - ln(M_p / M_t)|``, defined where the target has a
    foreground cell; no gradient reaches the cells outside the true mask, so the term cannot
    raise o1 by growing the mask (which :func:`_log_o1`'s constant rectangle does not see). ``kind="sum"``: ``X`` is the sum of
    all cells (``eps`` = 1e-6 image widths added), defined where the target has a foreground
    cell; its gradient is ``±1 / (sum + eps)`` on every cell.

    Returns
    -------
    err : (B,) float, 0 where undefined; ok : (B,) bool, where it is defined.
    """
    t_ok = (target > FOREGROUND).flatten(1).any(dim=1)
    if kind == "o1":
        b = len(pred)   # both rectangles in one host round trip per call
        area = _rect_areas(torch.cat([pred.detach().float(), target.detach().float()]))
        lp, p_ok = _log_o1(pred, area[:b])
        with torch.no_grad():
            lt, _ = _log_o1(target, area[b:])
        ok = t_ok & p_ok
    elif kind == "o1_fg":
        # o1 of pred with the target's foreground as its own: the rectangle is the target's
        # and cancels, ln o1_fg(pred) - ln o1(target) = ln(S_p / S_t) - ln(M_p / M_t)
        fg = target > FOREGROUND
        tiny = torch.finfo(pred.dtype).tiny
        lo = []
        for g in (pred, target):
            s = (g * fg).sum(dim=(1, 2))
            m = torch.where(fg, g, torch.zeros_like(g)).amax(dim=(1, 2))
            lo.append(torch.log(s.clamp_min(tiny)) - torch.log(m.clamp_min(tiny)))
        lp, lt = lo
        ok = t_ok
    elif kind == "sum":
        eps = 1e-6
        lp = torch.log(pred.sum(dim=(1, 2)) + eps)
        lt = torch.log(target.sum(dim=(1, 2)) + eps)
        ok = t_ok
    else:
        raise ValueError(f"sum_kind must be one of {', '.join(map(repr, SUM_KINDS))}, "
                         f"got {kind!r}")
    err = (lp - lt).abs()
    return torch.where(ok, err, torch.zeros_like(err)), ok


def log_l1(pred: torch.Tensor, target: torch.Tensor, scale: float = LOG_L1_SCALE) -> torch.Tensor:
    """Per-cell ``scale * |log(1 + pred/scale) - log(1 + target/scale)|`` (same shape as the
    inputs, both ``>= 0``).

    About ``|pred - target|`` for cells thinner than ``scale`` (the background and thin walls)
    and about ``scale * |log(pred / target)|`` for thick ones: an error of 0.1 costs as much on
    a cell of 1/32 as an error of 50 % on a cell of 0.5. Its per-cell minimiser is the median,
    as for L1 (the transform is monotone), but the gradient falls as ``scale / (scale + pred)``
    where L1's stays 1: thick cells are scored by their relative error, so the thin background,
    walls and boards weigh more against the thick middle of a solid.
    """
    s = float(scale)
    return s * (torch.log1p(pred / s) - torch.log1p(target.clamp_min(0) / s)).abs()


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
    dev = resolve_device(config.device, local_rank=int(os.environ.get("LOCAL_RANK", "0")))
    init = False
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
        init = True
    rank = dist.get_rank() if dist.is_initialized() else 0
    world = dist.get_world_size() if dist.is_initialized() else 1
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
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
                log.warning("TensorBoard logging off (%s)", exc)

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
        log.warning("%s: --resume but no last.pt: starting a new run (replacing %s)",
                        out_dir, ", ".join(existing))
    if world > 1:
        dist.barrier()                  # every rank has looked before rank 0 changes anything
    if config.overwrite and existing and is_main:
        log.warning("%s: --overwrite: removing the previous run (%s)", out_dir,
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
             budget: Optional[BadSampleBudget] = None,
             val_infos: Optional[Sequence[Any]] = None) -> Dict[str, float]:
    """Validation metrics of ``model`` on ``config.val_split`` (all ranks take part); damaged
    validation samples are skipped and counted in ``budget`` (when given). ``val_infos``: the
    validation splits as resolved once for the run (``_Plan.val_infos``; default: resolved
    from ``config.data_dir`` now)."""
    model.eval()
    m = GridMetrics()
    loss_sum = torch.zeros(2, dtype=torch.float64)
    vcfg = dataclasses.replace(lcfg, batch_size=config.val_batch_size or lcfg.batch_size,
                               augment=False)
    if val_infos is None:
        val_infos = [split_info(p, config.val_split)
                     for p in mixing.source_paths(config.data_dir)]
    with torch.no_grad():
        for batch in eval_loader(val_infos, vcfg, rank=rank, world=world,
                                 with_silhouette=False):
            if budget is not None:
                budget.add(batch["skipped"], len(batch["key"]), "validation")
            if not batch["key"]:
                continue
            pred, t, loss = _forward(model, model.config, batch, config, device, amp_dtype)
            loss_sum += torch.tensor([loss.item() * len(t), len(t)], dtype=torch.float64)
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
    _claim_out_dir(config, out_dir, rank == 0, world)
    trainer = _Trainer(config, _plan_run(config, world), out_dir, rank, world, device)
    return trainer.run()


@dataclass(frozen=True)
class _Plan:
    """The data a run reads and the schedule that follows from it."""

    mix: Any                       # mixing.Mix of the training sources
    steps_per_epoch: int
    total_steps: int
    sources: List[Dict[str, Any]]  # mixing's description of each source (config.yaml, ckpts)
    val_infos: Tuple[Any, ...] = ()  # data.SplitInfo of the validation split of each source


def _plan_run(config: TrainConfig, world: int) -> _Plan:
    """Resolve the training mix, check the validation split, derive the schedule."""
    mix = mixing.resolve_mix(config.data_dir, config.train_split)
    val_infos: Tuple[Any, ...] = ()
    if config.val_split:
        try:   # resolved once for the run; a missing split fails here, before training
            val_infos = tuple(split_info(path, config.val_split) for path in mix.paths)
        except ValueError as exc:
            raise ValueError(f"{exc} (validation split; val_split=None / --val-split '' "
                             "trains without validation)") from exc
    steps_per_epoch = (config.steps_per_epoch
                       or max(1, mix.num_samples // (world * config.batch_size)))
    return _Plan(mix, steps_per_epoch, steps_per_epoch * config.epochs,
                 mix.describe(steps_per_epoch * world * config.batch_size), val_infos)


def _make_optimizer(config: TrainConfig, model: torch.nn.Module, total_steps: int):
    """(optimizer, scheduler): AdamW without decay on biases/norms, or Adadelta; warmup +
    cosine (:func:`lr_lambda`)."""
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
    return opt, sched


def _follow_options(config: TrainConfig, opt, sched, total_steps: int) -> None:
    """After loading a saved optimizer/scheduler state (which carries the old run's lr and
    weight decay): keep the moments and the step, follow this run's options."""
    wds = ([config.weight_decay, 0.0] if config.optimizer == "adamw"
           else [config.weight_decay])
    sched.base_lrs = [float(config.lr)] * len(opt.param_groups)
    factor = lr_lambda(sched.last_epoch, config.warmup_steps, total_steps, config.min_lr_ratio)
    for g, wd in zip(opt.param_groups, wds):
        g["initial_lr"] = float(config.lr)
        g["lr"] = float(config.lr) * factor
        g["weight_decay"] = wd
    sched._last_lr = [g["lr"] for g in opt.param_groups]


def _check_resumable(config: TrainConfig, ck: Dict[str, Any], path: str, model_config,
                     plan: _Plan, warn: bool) -> None:
    """Refuse a ``last.pt`` of another model, schedule or optimizer; warn (rank 0) about
    changed options and another data mix."""
    ex = ck["extra"]
    saved_model = ck.get("model_config")
    try:   # a config saved before a field existed (e.g. head) reads with its default
        saved_model = GeometryConfig.from_dict(saved_model).to_dict()
    except (ValueError, TypeError):
        pass
    if saved_model != model_config.to_dict():
        raise ValueError(f"{path}: saved model {ck.get('model_config')} differs from "
                         f"this run's {model_config.to_dict()}")
    if ex.get("steps_per_epoch") != plan.steps_per_epoch:
        raise ValueError(f"{path}: saved with {ex.get('steps_per_epoch')} steps per "
                         f"epoch, this run has {plan.steps_per_epoch} (same data, batch, world?)")
    saved_tc = ex.get("train_config") or {}
    if saved_tc.get("optimizer", config.optimizer) != config.optimizer:
        raise ValueError(f"{path}: saved with optimizer {saved_tc.get('optimizer')!r}, "
                         f"this run asks for {config.optimizer!r}: resume with the same "
                         "optimizer or train into a new --out")
    fp = config.fingerprint()
    saved_fp = _saved_fingerprint(saved_tc, config)
    changed = sorted(k for k in saved_fp if k in fp and saved_fp[k] != fp[k])
    saved_p = [round(s["probability"], 9) for s in ex.get("data_sources") or []]
    if saved_p and saved_p != [round(s["probability"], 9) for s in plan.sources] and warn:
        log.warning("%s: resuming with another data mix: probabilities %s -> %s",
                    path, saved_p, [s["probability"] for s in plan.sources])
    if changed and warn:
        log.warning("%s: resuming with changed options %s (the schedule, lr and weight "
                    "decay follow this run's values)", path,
                    ", ".join(f"{k}: {saved_tc[k]!r} -> {fp[k]!r}" for k in changed))


def _saved_fingerprint(saved_tc: Dict[str, Any], config: TrainConfig) -> Dict[str, Any]:
    """The fingerprint of a saved run's flat config, options added since it was saved at their
    defaults (a run saved before ``aug.whiten`` existed trained without it: not a change); the
    saved mapping itself when it does not load (e.g. written by a newer version)."""
    try:
        return TrainConfig.from_dict(dict(saved_tc, data_dir=config.data_dir,
                                          out_dir=config.out_dir, resume=False,
                                          overwrite=False)).fingerprint()
    except (ValueError, TypeError):
        return saved_tc


class _Trainer:
    """One rank's training run: model, optimizer, state, logs; :meth:`run` is the step loop."""

    def __init__(self, config: TrainConfig, plan: _Plan, out_dir: str, rank: int, world: int,
                 device: torch.device):
        self.config, self.plan, self.rank, self.world, self.device = (config, plan, rank,
                                                                      world, device)
        self.is_main = rank == 0
        self.last_path = os.path.join(out_dir, "last.pt")
        self.best_path = os.path.join(out_dir, "best.pt")
        self.out_dir = out_dir
        resuming = config.resume and os.path.exists(self.last_path)
        self.model = self._build_model(resuming)
        self.amp_dtype = None
        if config.amp == "bf16" or (config.amp == "auto" and device.type == "cuda"
                                    and torch.cuda.is_bf16_supported()):
            self.amp_dtype = torch.bfloat16
        self.opt, self.sched = _make_optimizer(config, self.model, plan.total_steps)
        self.ema = _EMA(self.model, config.ema_decay) if config.ema_decay > 0 else None
        self.step = self.epoch = self.step_in_epoch = 0
        self.best_val: Optional[float] = None
        self.fg = torch.zeros(2, dtype=torch.float64)  # this rank's foreground sum / count
        self.history: List[Dict[str, Any]] = []
        self.resumed_from = 0
        self.budget = BadSampleBudget(config.max_bad_samples, config.max_bad_fraction)
        if resuming:
            self._resume()
        self.train_model = self._wrap(self.model)
        mcfg = self.model.config
        self.lcfg = LoaderConfig.from_options(
            config.loader, input_size=mcfg.input_size, grid=mcfg.grid,
            batch_size=config.batch_size, seed=config.seed, pin_memory=device.type == "cuda")
        self.framing = mixing.measure_framing(plan.mix, config.train_split)  # same on all ranks
        if self.is_main:
            self._write_config()
        self.logs = _Logs(out_dir, self.is_main, config.tensorboard,
                          append=self.resumed_from > 0)

    # ------------------------------------------------------------------------------ set-up
    def _build_model(self, resuming: bool) -> GeometryModel:
        """The model on the device (no pretrained download when last.pt has the weights)."""
        c, m = self.config, self.config.model
        model = create_geometry_model(
            m.backbone, grid=m.grid or self.plan.mix.grid or 19,
            pretrained=m.pretrained and not resuming,
            pretrained_file=None if resuming else m.pretrained_file,
            input_size=m.input_size, feature_index=m.feature_index,
            head_channels=m.head_channels, head=c.head)
        return self._place(model)

    def _place(self, model: GeometryModel) -> GeometryModel:
        """``model`` moved to the device, in NHWC memory when ``channels_last``."""
        model.to(self.device)
        if self.config.channels_last:
            model.to(memory_format=torch.channels_last)
        return model

    def _wrap(self, model: torch.nn.Module) -> torch.nn.Module:
        """The module the step loop calls: DDP across ranks, compiled when asked."""
        if self.world > 1:
            model = torch.nn.parallel.DistributedDataParallel(
                model, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        if self.config.compile:
            model = torch.compile(model)
        return model

    def _resume(self) -> None:
        """Load weights, optimizer, scheduler, position and counters from last.pt."""
        config, path = self.config, self.last_path
        ck = _read_last(path)
        ex = ck["extra"]
        _check_resumable(config, ck, path, self.model.config, self.plan, self.is_main)
        self.model.load_state_dict(ex.get("raw_state_dict") or ck["state_dict"])
        self.opt.load_state_dict(ex["optimizer"])
        self.sched.load_state_dict(ex["scheduler"])
        _follow_options(config, self.opt, self.sched, self.plan.total_steps)
        if self.ema is not None:
            self.ema.shadow = {k: v.to(self.device) for k, v in ck["state_dict"].items()}
        self.step, self.epoch = int(ex["step"]), int(ex["epoch"])
        self.step_in_epoch = int(ex["step_in_epoch"])
        self.best_val = ex.get("best_val")
        if self.is_main:
            self.fg = torch.tensor([ex["fg_sum"], ex["fg_count"]], dtype=torch.float64)
        self.history = list(ex.get("history", []))
        self.budget = BadSampleBudget(config.max_bad_samples, config.max_bad_fraction,
                                      int(ex.get("bad_samples", 0)),
                                      int(ex.get("samples_read", 0)))
        self.resumed_from = self.step
        log.info("resumed from %s at step %d (epoch %d, step %d in epoch)", path,
                 self.step, self.epoch, self.step_in_epoch)

    def _write_config(self) -> None:
        """config.yaml: the flat train config, the model, framing and what was resolved."""
        c, plan = self.config, self.plan
        amp = str(self.amp_dtype) if self.amp_dtype else "off"
        resolved = {"train": c.to_dict(), "model": self.model.config.to_dict(),
                    "framing": self.framing,
                    "resolved": {"world_size": self.world, "device": str(self.device),
                                 "amp": amp, "steps_per_epoch": plan.steps_per_epoch,
                                 "total_steps": plan.total_steps,
                                 "train_samples": plan.mix.num_samples,
                                 "global_batch": c.batch_size * self.world,
                                 "sources": plan.sources}}
        _save_yaml(os.path.join(self.out_dir, "config.yaml"), resolved)

    # ---------------------------------------------------------------------------- checkpoints
    def checkpoint_extra(self, for_resume: bool, metrics=None) -> Dict[str, Any]:
        """The checkpoint's ``extra`` (collective: every rank calls it)."""
        c = self.config
        tot = _all_reduce(self.fg.clone(), self.world, self.device)
        ex = {"train_config": c.to_dict(), "step": self.step, "epoch": self.epoch,
              "step_in_epoch": self.step_in_epoch, "steps_per_epoch": self.plan.steps_per_epoch,
              "world_size": self.world, "fg_sum": float(tot[0]), "fg_count": float(tot[1]),
              "train_fg_mean": float(tot[0] / tot[1]) if tot[1] > 0 else float("nan"),
              "best_val": self.best_val, "metrics": metrics or {}, "history": self.history,
              "framing": self.framing, "data_sources": self.plan.sources,
              "bad_samples": self.budget.count, "samples_read": self.budget.seen,
              "data_position": {"epoch": self.epoch, "step_in_epoch": self.step_in_epoch,
                                "stream_seed": [c.seed, self.step]}}
        if for_resume:
            ex["optimizer"] = self.opt.state_dict()
            ex["scheduler"] = self.sched.state_dict()
            if self.ema is not None:
                ex["raw_state_dict"] = self.model.state_dict()
        return ex

    def save(self, path: str, for_resume: bool = True, metrics=None) -> None:
        ex = self.checkpoint_extra(for_resume, metrics)  # collective: every rank calls it
        if self.is_main:
            save_checkpoint(path, self.model, ex,
                            state_dict=self.ema.shadow if self.ema else None)

    def eval_model(self) -> GeometryModel:
        """The weights to validate: the EMA weights when EMA is on."""
        if self.ema is None:
            return self.model
        m = self._place(create_geometry_model(config=self.model.config))
        m.load_state_dict(self.ema.shadow)
        return m

    # ------------------------------------------------------------------------------ steps
    def train_step(self, batch: Dict[str, Any]) -> torch.Tensor:
        """One optimizer step on ``batch``; returns the (detached) loss."""
        c = self.config
        _, _, loss = _forward(self.train_model, self.model.config, batch, c, self.device,
                              self.amp_dtype)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if c.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), c.grad_clip)
        self.opt.step()
        self.sched.step()
        if self.ema is not None:
            self.ema.update(self.model)
        self.fg += torch.stack([batch["fg_sum"].double().sum(),
                                batch["fg_count"].double().sum()])
        self.step += 1
        self.step_in_epoch += 1
        return loss.detach()

    def _log_row(self, row: Dict[str, Any]) -> None:
        self.logs.log(row)
        self.history.append(row)

    def validate_and_keep_best(self, t0: float) -> None:
        """Validate, log, and save best.pt when ``val_metric`` improved."""
        c = self.config
        vm = validate(self.eval_model(), c, self.lcfg, self.rank, self.world, self.device,
                      self.amp_dtype, self.budget, self.plan.val_infos)
        self._log_row({"step": self.step, "epoch": self.epoch, "split": "val",
                       "time_s": time.perf_counter() - t0, **vm})
        v = vm[c.val_metric]
        if self.best_val is None or v < self.best_val:
            self.best_val = v
            self.save(self.best_path, for_resume=False, metrics=vm)

    def _end_of_step(self, steps_done: int, t0: float) -> bool:
        """Validation, epoch bookkeeping and checkpoints after a step; True ends the run."""
        c = self.config
        end_of_epoch = self.step_in_epoch == self.plan.steps_per_epoch
        if c.val_split and ((c.val_every and self.step % c.val_every == 0)
                            or (not c.val_every and end_of_epoch)):
            self.validate_and_keep_best(t0)
        if end_of_epoch:
            self.epoch, self.step_in_epoch = self.epoch + 1, 0
        if (c.save_every and self.step % c.save_every == 0) or end_of_epoch:
            self.save(self.last_path)
        if c.stop_after and steps_done >= c.stop_after:
            if not end_of_epoch:
                self.save(self.last_path)
            return True
        return False

    def _loop(self, stream, pbar) -> int:
        """The step loop until the last epoch or ``stop_after``; returns the steps done."""
        c, world = self.config, self.world
        steps_done = 0
        self.model.train()
        t_log, n_log = time.perf_counter(), 0
        loss_log = torch.zeros((), device=self.device)  # summed on the device: no sync a step
        t0 = time.perf_counter()
        while self.epoch < c.epochs:
            batch = next(stream)
            self.budget.add(batch["skipped"], len(batch["key"]))
            if not batch["key"]:
                continue
            loss_log += self.train_step(batch)
            steps_done += 1
            n_log += len(batch["target"])
            if pbar is not None:
                pbar.update(1)
            if (self.step % c.log_every == 0
                    or self.step_in_epoch == self.plan.steps_per_epoch):
                dt = time.perf_counter() - t_log
                ips = n_log * world / max(dt, 1e-9)
                k = max(1, n_log // len(batch["target"]))
                row = {"step": self.step, "epoch": self.epoch, "split": "train",
                       "loss": float(loss_log) / k, "lr": self.sched.get_last_lr()[0],
                       "images_per_s": ips, "time_s": time.perf_counter() - t0}
                self._log_row(row)
                if pbar is not None:
                    pbar.set_postfix(loss=f"{row['loss']:.4f}", img_s=f"{ips:.1f}")
                t_log, n_log = time.perf_counter(), 0
                loss_log.zero_()
            if self._end_of_step(steps_done, t0):
                break
        return steps_done

    def run(self) -> FitResult:
        """Train to the end (or ``stop_after``) and describe the result."""
        c = self.config
        pbar = None
        if self.is_main and c.progress:
            from shards.progress import progress_bar

            # a bar on a terminal, a line every 10 s in a log (SLURM output)
            pbar = progress_bar(self.plan.total_steps, desc="fit", unit="step",
                                initial=self.step)
        stream = iter(mixing.make_train_loader(self.plan.mix, c.train_split, self.lcfg,
                                               rank=self.rank, world=self.world,
                                               start_step=self.step))
        try:
            steps_done = self._loop(stream, pbar)
            steps_per_rank = [steps_done]
            if self.world > 1:
                gathered: List[Any] = [None] * self.world
                dist.all_gather_object(gathered, steps_done)
                steps_per_rank = [int(g) for g in gathered]
            extra = self.checkpoint_extra(False)
        finally:
            if pbar is not None:
                pbar.close()
            self.logs.close()
            del stream
        if not c.val_split and self.is_main:  # no validation: the last weights are the best
            with open(self.last_path, "rb") as src, atomic_write(self.best_path) as dst:
                shutil.copyfileobj(src, dst)
        best = self.best_path if os.path.exists(self.best_path) else None
        return FitResult(out_dir=self.out_dir, last_checkpoint=self.last_path,
                         best_checkpoint=best, step=self.step, epoch=self.epoch,
                         steps_per_epoch=self.plan.steps_per_epoch, world_size=self.world,
                         steps_per_rank=steps_per_rank, train_fg_mean=extra["train_fg_mean"],
                         best_val=self.best_val, history=self.history,
                         resumed_from_step=self.resumed_from, bad_samples=self.budget.count)
