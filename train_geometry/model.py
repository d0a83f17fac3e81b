"""The geometry module: a timm ``features_only`` backbone and a small head that
predicts a non-negative thickness grid (image-width units) from an RGB image.

Public API (kept stable; ``train_geometry.predict`` relies on it)::

    model = create_geometry_model("xception41", grid=19)          # -> GeometryModel
    y = model(x)            # x: (B, 3, S, S) float, normalised with model.config.mean/std
                            # y: (B, grid, grid) float, >= 0
    y, peak = model(x, with_peak=True)  # peak: (B,) the head's peak (dense: the grid's max)
    create_geometry_model("resnet18", head="peak_shape")  # grid = peak M * shape in [0, 1]
    create_geometry_model("resnet18", head="dense_peak")  # grid = M * dense / max(dense)
    save_checkpoint(path, model, extra={...})
    model, config, extra = load_checkpoint(path, map_location="cpu")

Checkpoint format (``torch.save`` of a plain dict, loadable with ``weights_only=True``)::

    {
      "format": "thickgen.geometry/1",
      "model_config": dict(GeometryConfig),   # everything needed to rebuild the module
      "state_dict": model.state_dict(),       # EMA weights when EMA was used
      "extra": {...},                         # trainer data (see train.py), plain python types
                                              # and tensors; e.g. "train_fg_mean",
                                              # "optimizer", "step", "epoch", "metrics"
    }
"""

from __future__ import annotations

import dataclasses
import io
import logging
import math
import os
from dataclasses import dataclass
from typing import Any, Dict, Optional, Tuple, Union

import torch
import torch.nn as nn
import torch.nn.functional as F

from shards.atomic import write_bytes
from shards.cli import opt

__all__ = [
    "ModelOptions",
    "resolve_device",
    "GeometryConfig",
    "GeometryModel",
    "GeometryHead",
    "PeakShapeHead",
    "DensePeakHead",
    "HEADS",
    "create_geometry_model",
    "save_checkpoint",
    "load_checkpoint",
    "read_checkpoint",
    "CHECKPOINT_FORMAT",
]

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "thickgen.geometry/1"
_ACTIVATIONS = ("softplus", "relu")
#: head kinds: ``dense`` (one non-negative value per cell), ``peak_shape`` (a per-image peak
#: times a per-cell shape in [0, 1]; :class:`PeakShapeHead`) or ``peak_norm`` (the same with the
#: shape divided by its maximum: the grid's maximum is the peak) or ``dense_peak`` (the dense
#: head's grid rescaled so that its maximum is a per-image peak; :class:`DensePeakHead`)
HEADS = ("dense", "peak_shape", "peak_norm", "dense_peak")


@dataclass(frozen=True)
class ModelOptions:
    """The model a training run asks for: the arguments of :func:`create_geometry_model` that a
    user chooses (the resolved, rebuildable result is :class:`GeometryConfig`). ``None`` means
    "let :func:`create_geometry_model` decide"; ``grid=None`` means the shards' grid."""

    backbone: str = opt("xception41", "any timm model name")
    grid: Optional[int] = opt(None, "output grid side (unset: the shards' grid from "
                                    "_info.json, else 19)")
    input_size: Optional[int] = opt(None, "input side in px (unset: the backbone's, 299 for "
                                          "xception)")
    feature_index: Optional[int] = opt(None, "backbone feature level (unset: nearest the grid)")
    head_channels: int = opt(256, "width of the head's hidden layers")
    pretrained: bool = opt(False, "timm pretrained weights (hub/cache)")
    pretrained_file: Optional[str] = opt(None, "local timm-format classification checkpoint "
                                               "for the backbone")


def resolve_device(device: Union[str, torch.device] = "auto",
                   local_rank: Optional[int] = None) -> torch.device:
    """The torch device for ``"auto"`` (CUDA when available, else CPU), ``"cpu"``, ``"cuda"``
    or ``"cuda:N"``. With ``local_rank`` (distributed runs) a bare CUDA device becomes
    ``cuda:local_rank``. The one place the project turns a device name into a device."""
    if isinstance(device, torch.device):
        dev = device
    elif device == "auto":
        dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        try:
            dev = torch.device(device)
        except RuntimeError as exc:
            raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got "
                             f"{device!r}") from exc
    if dev.type == "cuda" and dev.index is None and local_rank is not None:
        dev = torch.device("cuda", int(local_rank))
    return dev


@dataclass(frozen=True)
class GeometryConfig:
    """Everything needed to rebuild a :class:`GeometryModel` (saved in checkpoints).

    Attributes
    ----------
    backbone : timm model name.
    grid : output grid size (``grid x grid`` cells).
    input_size : square input side in pixels.
    feature_index : index into the backbone's feature levels (``feature_info``) used by the head.
    feature_channels, feature_reduction : channels and stride of that level.
    head_channels : width of the head's hidden conv layers.
    activation : ``"softplus"`` or ``"relu"``: makes the output non-negative.
    softplus_beta : sharpness of the softplus, ``log(1 + exp(beta x)) / beta``. Thickness is
        ~0.01-0.5 image widths, so beta = 10 lets background cells reach ~0 after small weight
        changes (beta = 1 needs the last bias to travel ~5 units, thousands of Adam steps).
    mean, std : per-channel normalisation of ``[0, 1]`` RGB input (timm's data config).
    interpolation : timm's resize interpolation name (informational).
    head : ``"dense"`` (:class:`GeometryHead`), ``"peak_shape"`` or ``"peak_norm"``
        (:class:`PeakShapeHead`) or ``"dense_peak"`` (:class:`DensePeakHead`); checkpoints
        saved before the field existed load as ``"dense"``.
    """

    backbone: str = "xception41"
    grid: int = 19
    input_size: int = 299
    feature_index: int = 3
    feature_channels: int = 1024
    feature_reduction: int = 16
    head_channels: int = 256
    activation: str = "softplus"
    softplus_beta: float = 10.0
    mean: Tuple[float, float, float] = (0.5, 0.5, 0.5)
    std: Tuple[float, float, float] = (0.5, 0.5, 0.5)
    interpolation: str = "bicubic"
    head: str = "dense"

    def to_dict(self) -> Dict[str, Any]:
        d = dataclasses.asdict(self)
        d["mean"] = list(self.mean)
        d["std"] = list(self.std)
        return d

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "GeometryConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown GeometryConfig fields: {sorted(unknown)}")
        d = dict(d)
        for k in ("mean", "std"):
            if k in d:
                d[k] = tuple(float(v) for v in d[k])
        return cls(**d)

    @property
    def feature_size(self) -> int:
        """Nominal side of the backbone feature map at ``input_size``."""
        return int(math.ceil(self.input_size / self.feature_reduction))


class GeometryHead(nn.Module):
    """1x1 reduce -> 3x3 conv -> 1x1 to one channel -> non-negative -> area resize to the grid.

    The activation is applied before pooling, so every grid cell is an average of
    non-negative values.
    """

    def __init__(self, in_channels: int, grid: int, hidden: int = 256, activation: str = "softplus",
                 beta: float = 10.0):
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {_ACTIVATIONS}, got {activation!r}")
        self.grid = int(grid)
        self.activation = activation
        self.beta = float(beta)
        self.body = nn.Sequential(
            nn.Conv2d(in_channels, hidden, 1, bias=False),
            nn.BatchNorm2d(hidden),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=1, bias=False),
            nn.BatchNorm2d(hidden),
            nn.ReLU(inplace=True),
        )
        self.out = nn.Conv2d(hidden, 1, 1)
        nn.init.normal_(self.out.weight, std=1e-3)
        # start near 0.07 image widths everywhere (softplus: log(2) / beta)
        nn.init.constant_(self.out.bias, 0.0 if activation == "softplus" else 0.07)

    def _to_grid(self, y: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) non-negative map -> (B, grid, grid): area pooling, or bilinear
        upsampling (clamped at 0) when the map is smaller than the grid."""
        h, w = y.shape[-2:]
        if (h, w) != (self.grid, self.grid):
            if h >= self.grid and w >= self.grid:
                y = F.adaptive_avg_pool2d(y, self.grid)
            else:  # feature map smaller than the grid: smooth upsampling (stays >= 0)
                y = F.interpolate(y, size=(self.grid, self.grid), mode="bilinear",
                                  align_corners=False).clamp_min(0)
        return y[:, 0]

    def _act(self, y: torch.Tensor) -> torch.Tensor:
        """The head's non-negative activation (softplus with ``beta`` or ReLU), in float32."""
        y = y.float()
        return F.softplus(y, beta=self.beta) if self.activation == "softplus" else F.relu(y)

    def _dense(self, h: torch.Tensor) -> torch.Tensor:
        """(B, grid, grid) dense grid of the (B, hidden, H, W) body features ``h``."""
        return self._to_grid(self._act(self.out(h)))

    def _peak(self, h: torch.Tensor) -> torch.Tensor:
        """(B,) peak ``M`` >= 0 of the (B, hidden, H, W) body features ``h``, for the heads
        that predict one (:class:`PeakShapeHead`, :class:`DensePeakHead`: their ``peak``
        layer, :func:`_peak_layer`): the linear layer on their spatial mean through the
        head's activation."""
        return self._act(self.peak(h.float().mean(dim=(2, 3)))[:, 0])

    def forward_parts(self, feat: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """``(grid, peak)``: the (B, grid, grid) thickness and its (B,) peak, here the grid's
        maximum (:class:`PeakShapeHead` predicts the peak itself)."""
        g = self._dense(self.body(feat))
        return g, g.amax(dim=(1, 2))

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.forward_parts(feat)[0]


def _peak_layer(hidden: int, activation: str, beta: float, m0: float) -> nn.Linear:
    """The linear layer of a head's per-image peak (:meth:`GeometryHead._peak`): ``hidden``
    pooled body features -> 1, near-zero weights and the bias that makes the peak start at
    ``m0`` image widths through the head's activation (softplus with ``beta``: its inverse,
    ``log(expm1(beta m0)) / beta``; ReLU: ``m0``)."""
    peak = nn.Linear(hidden, 1)
    nn.init.normal_(peak.weight, std=1e-3)
    nn.init.constant_(peak.bias, math.log(math.expm1(beta * m0)) / beta
                      if activation == "softplus" else m0)
    return peak


class PeakShapeHead(GeometryHead):
    """The peak and the shape apart: ``grid = M * shape``.

    The body of :class:`GeometryHead` feeds two outputs: the per-image peak ``M`` (B,) >= 0,
    a linear layer on the spatially averaged body features through the head's activation
    (softplus with ``beta`` / ReLU; :meth:`GeometryHead._peak`), and the per-cell ``shape``
    (B, grid, grid) in [0, 1],
    ``sigmoid(beta * z)`` of the 1x1 output ``z`` pooled to the grid (``beta`` as for the
    softplus: with a plain sigmoid an output cell moves ``M / 4`` per unit of ``z``, 14 x
    slower than the dense head's softplus, and the masks learn far slower). The grid's
    maximum is ``M * max(shape)``:
    ``M`` where the shape reaches 1. At initialisation ``M`` = 0.14 and the shape 0.5
    everywhere, so the grid starts near 0.07 image widths as the dense head does.

    With ``normalise`` (``head="peak_norm"``) the shape is divided by its maximum over the
    grid, so it always reaches 1 and the grid's maximum is exactly ``M`` (initial ``M`` 0.07).
    """

    def __init__(self, in_channels: int, grid: int, hidden: int = 256,
                 activation: str = "softplus", beta: float = 10.0, normalise: bool = False):
        super().__init__(in_channels, grid, hidden, activation, beta)
        self.normalise = bool(normalise)
        nn.init.constant_(self.out.bias, 0.0)   # sigmoid(0) = 0.5: the shape starts at 0.5
        # initial peak in image widths: the grid starts at 0.07 everywhere (shape 0.5 or 1)
        self.peak = _peak_layer(hidden, activation, beta, 0.07 if self.normalise else 0.14)

    def forward_parts(self, feat: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """``(grid, peak)``: (B, grid, grid) ``peak * shape`` and the (B,) peak ``M``."""
        h = self.body(feat)
        m = self._peak(h)
        shape = self._to_grid(torch.sigmoid(self.beta * self.out(h).float()))
        if self.normalise:
            shape = shape / shape.amax(dim=(1, 2), keepdim=True).clamp_min(1e-6)
        return m[:, None, None] * shape, m


class DensePeakHead(GeometryHead):
    """The dense head's grid with its scale from a predicted peak: ``grid = M * D / max(D)``.

    ``D`` (B, grid, grid) is :class:`GeometryHead`'s own grid (its support and profile, same
    layers and initialisation) and ``M`` (B,) the peak of :class:`PeakShapeHead` (the same
    linear layer on the pooled body features, through the activation, :func:`_peak_layer`).
    The grid's maximum is exactly ``M``;
    the gradient reaches both ``D`` (its profile; its overall scale cancels) and ``M``. At
    initialisation ``D`` is near-constant and ``M`` = 0.07, so the grid starts near 0.07 image
    widths everywhere as the dense head does. ``head="dense_peak"``.
    """

    def __init__(self, in_channels: int, grid: int, hidden: int = 256,
                 activation: str = "softplus", beta: float = 10.0):
        super().__init__(in_channels, grid, hidden, activation, beta)
        self.peak = _peak_layer(hidden, activation, beta, 0.07)

    def forward_parts(self, feat: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """``(grid, peak)``: (B, grid, grid) ``M * D / max(D)`` and the (B,) peak ``M``."""
        h = self.body(feat)
        m = self._peak(h)
        d = self._dense(h)
        return d * (m / d.amax(dim=(1, 2)).clamp_min(1e-6))[:, None, None], m


class GeometryModel(nn.Module):
    """timm backbone truncated at one feature level plus :class:`GeometryHead`.

    ``forward(x)``: ``x`` (B, 3, S, S) float normalised with ``config.mean``/``config.std``;
    returns (B, grid, grid) float32 thickness in image-width units.
    """

    def __init__(self, config: GeometryConfig, backbone: nn.Module):
        super().__init__()
        self.config = config
        self.backbone = backbone
        # timm's feature wrappers say how their maps are laid out (NCHW unless told otherwise)
        self._nhwc = str(getattr(getattr(backbone, "output_fmt", "NCHW"), "value",
                                 getattr(backbone, "output_fmt", "NCHW"))).upper() == "NHWC"
        if config.head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {config.head!r}")
        args = (config.feature_channels, config.grid, config.head_channels,
                config.activation, config.softplus_beta)
        if config.head == "dense":
            self.head = GeometryHead(*args)
        elif config.head == "dense_peak":
            self.head = DensePeakHead(*args)
        else:
            self.head = PeakShapeHead(*args, normalise=config.head == "peak_norm")

    def forward(self, x: torch.Tensor, with_peak: bool = False):
        """(B, grid, grid) thickness of ``x`` (B, 3, S, S); with ``with_peak`` the pair
        ``(grid, peak)``, ``peak`` (B,) the head's peak (:meth:`GeometryHead.forward_parts`)."""
        feats = self.backbone(x)
        f = feats[-1]
        if self._nhwc:  # e.g. swin, mambaout, sequencer: timm returns (B, H, W, C) maps
            f = f.permute(0, 3, 1, 2)
        return self.head.forward_parts(f) if with_peak else self.head(f)

    @property
    def data_config(self) -> Dict[str, Any]:
        """timm-style data config: ``input_size`` (3, S, S), ``mean``, ``std``, ``interpolation``."""
        c = self.config
        return {"input_size": (3, c.input_size, c.input_size), "mean": c.mean, "std": c.std,
                "interpolation": c.interpolation, "crop_pct": 1.0}


def _timm():
    try:
        import timm
    except ImportError as exc:  # pragma: no cover - environment problem
        raise ImportError("train_geometry needs timm: pip install 'thickgen[train]'") from exc
    return timm


def _nearest_level(reductions, input_size: int, grid: int) -> int:
    """Index of the feature level whose map side is nearest ``grid`` (ties: the deeper level)."""
    best, best_d = 0, None
    for i, r in enumerate(reductions):
        d = abs(math.ceil(input_size / r) - grid)
        if best_d is None or d <= best_d:
            best, best_d = i, d
    return best


def create_geometry_model(
    backbone: str = ModelOptions.backbone,
    grid: int = 19,
    pretrained: bool = ModelOptions.pretrained,
    pretrained_file: Optional[str] = None,
    input_size: Optional[int] = None,
    feature_index: Optional[int] = None,
    head_channels: int = ModelOptions.head_channels,
    activation: str = "softplus",
    config: Optional[GeometryConfig] = None,
    head: str = "dense",
    **kw,
) -> GeometryModel:
    """Build the geometry module.

    Parameters
    ----------
    backbone : any timm model name that supports ``features_only=True``.
    grid : output grid side (19 in image2mass).
    pretrained : load timm's pretrained weights through its normal mechanism (hub or cache).
    pretrained_file : path to a local timm-format state dict of the *classification* model
        (what ``timm.create_model(backbone).state_dict()`` saves; ``{"state_dict": ...}`` and
        ``{"model": ...}`` wrappers and ``.safetensors`` also work). Implies pretrained weights.
    input_size : square input side; default the backbone's pretrained input size (299 for xception).
    feature_index : feature level for the head; default the level whose map is nearest ``grid``
        at ``input_size`` (xception41 at 299: level 3, stride 16, 1024 x 19 x 19).
    head_channels, activation : head options (see :class:`GeometryHead`).
    head : ``"dense"`` (:class:`GeometryHead`), ``"peak_shape"`` or ``"peak_norm"``
        (:class:`PeakShapeHead`) or ``"dense_peak"`` (:class:`DensePeakHead`).
    config : rebuild exactly from a saved :class:`GeometryConfig` (other options ignored).
    **kw : passed to ``timm.create_model`` (e.g. ``drop_path_rate``).

    Returns
    -------
    GeometryModel
    """
    timm = _timm()
    if config is not None:
        return _build(config, pretrained=pretrained, pretrained_file=pretrained_file, **kw)
    if int(grid) != grid or grid < 1:
        raise ValueError(f"grid must be a positive integer, got {grid!r}")
    if pretrained_file is not None and not os.path.isfile(pretrained_file):
        raise ValueError(f"pretrained file {pretrained_file!r} does not exist")
    if activation not in _ACTIVATIONS:
        raise ValueError(f"activation must be one of {_ACTIVATIONS}, got {activation!r}")
    if head not in HEADS:
        raise ValueError(f"head must be one of {HEADS}, got {head!r}")
    if not timm.is_model(backbone):
        raise ValueError(f"unknown timm backbone {backbone!r}")
    # a randomly initialised features model tells us the levels and the data config
    try:
        probe = timm.create_model(backbone, pretrained=False, features_only=True, **kw)
    except (RuntimeError, AssertionError, NotImplementedError, TypeError, KeyError,
            AttributeError) as exc:
        raise ValueError(f"timm backbone {backbone!r} cannot be built with features_only=True "
                         f"({type(exc).__name__}: {exc}); pick a backbone with feature "
                         "extraction support (most CNNs and ViTs in timm have it)") from exc
    reductions = probe.feature_info.reduction()
    channels = probe.feature_info.channels()
    data_cfg = timm.data.resolve_data_config({}, model=probe)
    del probe
    size = int(input_size or data_cfg["input_size"][-1])
    if size < 8:
        raise ValueError(f"input_size must be >= 8, got {size}")
    if feature_index is None:
        feature_index = _nearest_level(reductions, size, int(grid))
    if not 0 <= feature_index < len(reductions):
        raise ValueError(f"feature_index {feature_index} out of range for {backbone} "
                         f"({len(reductions)} levels)")
    config = GeometryConfig(
        backbone=backbone, grid=int(grid), input_size=size, feature_index=int(feature_index),
        feature_channels=int(channels[feature_index]),
        feature_reduction=int(reductions[feature_index]), head_channels=int(head_channels),
        activation=activation, mean=tuple(float(v) for v in data_cfg["mean"]),
        std=tuple(float(v) for v in data_cfg["std"]),
        interpolation=str(data_cfg.get("interpolation", "bilinear")), head=head,
    )
    return _build(config, pretrained=pretrained, pretrained_file=pretrained_file, **kw)


def _build(config: GeometryConfig, pretrained=False, pretrained_file=None, **kw) -> GeometryModel:
    timm = _timm()
    if pretrained_file is not None:
        if not os.path.isfile(pretrained_file):
            raise ValueError(f"pretrained file {pretrained_file!r} does not exist")
        kw["pretrained_cfg_overlay"] = dict(file=os.fspath(pretrained_file))
        pretrained = True
    try:
        backbone = timm.create_model(config.backbone, pretrained=pretrained, features_only=True,
                                     out_indices=(config.feature_index,), **kw)
    except (RuntimeError, KeyError) as exc:
        if pretrained_file is not None:
            raise ValueError(f"cannot load pretrained file {pretrained_file!r} into "
                             f"{config.backbone}: {exc}") from exc
        raise
    except OSError as exc:  # hub unreachable and nothing cached
        if pretrained and pretrained_file is None:
            raise ValueError(f"timm cannot fetch pretrained weights for {config.backbone} "
                             f"(offline and not cached?): {exc}. Fill timm's cache or pass "
                             "pretrained_file / --pretrained-file") from exc
        raise
    if pretrained_file is not None:
        _check_pretrained_keys(pretrained_file, config.backbone, backbone, kw)
    got = backbone.feature_info.channels()[-1]
    if got != config.feature_channels:
        raise ValueError(f"{config.backbone} level {config.feature_index} has {got} channels, "
                         f"config says {config.feature_channels}")
    return GeometryModel(config, backbone)


def _flat_key(key: str) -> str:
    """A state-dict key with its separators unified: timm's feature wrappers rename flattened
    modules (``blocks.0.conv`` becomes ``blocks_0.conv`` in xception's features model)."""
    return key.replace(".", "_")


def _check_pretrained_keys(path: str, name: str, backbone: nn.Module, kw: Dict[str, Any]):
    """Refuse a pretrained file that leaves part of the kept (truncated) backbone randomly
    initialised, or that holds tensors ``name`` does not have (another architecture whose
    first layers merely share shapes, e.g. resnet34 weights in a resnet18).

    timm loads ``features_only`` models non-strictly and only logs what it skipped, so the
    keys are compared here: the file as timm reads it, the full classification model's keys
    (built on the meta device) and the truncated features model's keys.
    """
    timm = _timm()
    full = _classification_keys(name, kw)
    if full is None:   # cannot be built on meta: nothing to compare against
        return
    src = set(timm.models.load_state_dict(path))
    kept = {_flat_key(k) for k in backbone.state_dict()}
    missing = sorted(k for k in full - src if _flat_key(k) in kept)
    if missing:
        raise ValueError(f"pretrained weights {path!r} do not fit {name}: {len(missing)} "
                         f"backbone tensors missing (e.g. {missing[:3]})")
    # a checkpoint of the same architecture has only tensors of the full classification model
    # (the features model may lack its head); others mean another architecture
    foreign = sorted(src - full)
    if foreign:
        raise ValueError(f"pretrained file {path!r} does not fit {name}: it has "
                         f"{len(foreign)} tensors that {name} does not (e.g. {foreign[:3]}); "
                         "is it a checkpoint of another architecture?")


def _classification_keys(name: str, kw: Dict[str, Any]):
    """State-dict keys of the full (classification) timm model, built on the meta device."""
    timm = _timm()
    kw = {k: v for k, v in kw.items() if k != "pretrained_cfg_overlay"}
    try:
        with torch.device("meta"):
            return set(timm.create_model(name, pretrained=False, **kw).state_dict())
    except Exception:  # noqa: BLE001 - a model that cannot be built on meta: skip the check
        return None


def _plain(obj):
    """Convert dataclasses / tuples / numpy scalars to plain python for ``weights_only`` loads."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _plain(dataclasses.asdict(obj))
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, torch.Tensor) and getattr(obj, "ndim", 1) == 0:
        return obj.item()
    return obj


def save_checkpoint(path, model: GeometryModel, extra: Optional[Dict[str, Any]] = None,
                    state_dict: Optional[Dict[str, torch.Tensor]] = None) -> str:
    """Write a checkpoint atomically (:func:`shards.atomic.atomic_write`: temp file + rename;
    a full disk raises :class:`shards.atomic.DiskFullError` and leaves no temporary file).

    Parameters
    ----------
    path : destination file.
    model : the model (unwrapped: not DDP / compiled); its config is saved.
    extra : anything else (plain python, tensors, state dicts), stored under ``"extra"``.
    state_dict : weights to save instead of ``model.state_dict()`` (e.g. EMA weights).
    """
    path = os.fspath(path)
    sd = state_dict if state_dict is not None else model.state_dict()
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model_config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in sd.items()},
        "extra": _plain(extra or {}),
    }
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    buf = io.BytesIO()           # serialise in memory: torch's zip writer turns a full disk
    torch.save(payload, buf)     # into "unexpected pos"; a plain write says ENOSPC
    write_bytes(path, buf.getbuffer())
    return path


def read_checkpoint(path, map_location="cpu") -> Dict[str, Any]:
    """The raw checkpoint dict (``format``, ``model_config``, ``state_dict``, ``extra``).

    Raises ``ValueError`` with one line naming the file and the reason when it is missing,
    truncated, corrupt or not a geometry checkpoint.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"checkpoint {path!r} does not exist")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises RuntimeError/EOFError/UnpicklingError/zip errors
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"checkpoint {path!r} cannot be read (truncated or corrupt?): "
                         f"{type(exc).__name__}: {reason}") from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint {path!r} is not a {CHECKPOINT_FORMAT} checkpoint")
    missing = [k for k in ("model_config", "state_dict") if not isinstance(payload.get(k), dict)]
    if missing:
        raise ValueError(f"checkpoint {path!r} has no {' or '.join(missing)}")
    return payload


def load_checkpoint(path, map_location="cpu") -> Tuple[GeometryModel, GeometryConfig, Dict[str, Any]]:
    """Load a checkpoint written by :func:`save_checkpoint`.

    Returns
    -------
    model : GeometryModel in eval mode, on ``map_location``.
    config : its GeometryConfig.
    extra : the ``"extra"`` dict (e.g. ``extra["train_fg_mean"]``; see train.py).
    """
    payload = read_checkpoint(path, map_location)
    config = GeometryConfig.from_dict(payload["model_config"])
    model = create_geometry_model(config=config)
    model.load_state_dict(payload["state_dict"])
    if isinstance(map_location, (str, torch.device)):
        model.to(map_location)
    model.eval()
    return model, config, payload.get("extra", {})
