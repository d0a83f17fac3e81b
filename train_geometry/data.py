"""Data for the geometry module: joint image/thickness augmentation and shard loaders.

Samples come from ``shards/`` (see ``shards/schema.py``): ``rgb.png`` (H, W, 3) uint8 on white,
``thick.npy`` (T, T) float16 thickness in image-width units (T a multiple of the grid), ``json``.

One affine transform, drawn per sample in *normalised* coordinates (units of the image width,
about the image centre), is applied to the image (uint8, ``cv2.warpAffine``, white fill; the
resize to the model input is folded into the same warp) and to the full-resolution thickness
(float32, zero fill). The grid target is then the exact area average of the transformed
thickness; thickness values are multiplied by the zoom factor, because a zoom by ``s`` makes
one image width span ``1/s`` of the world it spanned before. Colour shifts touch the image only.

Loaders yield dicts of batched tensors::

    image    (B, S, S, 3) uint8     RGB, see :func:`normalize_images` for the model input
    target   (B, G, G) float32      thickness grid (image-width units)
    fg_sum, fg_count (B,) float32   foreground (> 1/32) sum and count of the *unaugmented* grid
    silhouette (B, G, G) float32    share of non-white pixels per cell (eval loaders only)
    key      list[str]
    meta     list[dict]             the samples' JSON metadata ({} when absent; ``with_meta``)
    thick_max (B,) float32          full-resolution maximum thickness (``with_meta``)
    skipped  list[dict]             damaged samples this loader worker skipped since its last
                                    batch: ``shard``, ``key`` (or None), ``reason``, ``lost``
                                    (samples lost); see below

Damaged data never kills a loader worker: a shard that cannot be read to its end, a shard with
fewer samples than the manifest lists, or a sample that does not decode is skipped and
recorded (``shards.reader.SkipLog``, webdataset's ``handler=`` convention); the records travel
to the main process inside the next batch (``skipped``), so counts from every worker arrive
where the policy is applied (``train_geometry.train`` stops past ``max_bad_samples``;
``train_geometry.evaluate`` refuses unless ``skip_bad``). At the end of an evaluation stream,
records with no batch left to carry them come in a batch with no samples (``key == []``).
Other exceptions (bugs, environment faults) are raised as before.

Training streams are infinite (the trainer counts steps, so every DDP rank runs the same number
of steps and nothing hangs at epoch ends): shards are drawn with replacement (``resampled``)
or cycled (each rank/worker owning ``files[i::world*workers]``), from a generator seeded by
``(seed, start_step, rank, worker)``. Evaluation streams read every sample of a split once,
shards split by rank and worker.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import logging
import math
import os
import random
import zlib
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import cv2
import numpy as np
import torch
import webdataset as wds
from torch.utils.data import IterableDataset, get_worker_info

from shards import manifest as _manifest
from shards import reader as _reader
from shards import schema as _schema
from shards.grid import area_average
from shards.cli import opt

from .backgrounds import composite, over_white, random_background
from .features import FOREGROUND_THRESHOLD


__all__ = [
    "FOREGROUND",
    "AugmentConfig",
    "LoaderOptions",
    "LoaderConfig",
    "SplitInfo",
    "split_info",
    "sample_affine",
    "affine_to_pixels",
    "warp_pair",
    "color_jitter",
    "silhouette_grid",
    "sample_meta",
    "SampleTransform",
    "collate",
    "make_train_loader",
    "train_loader",
    "make_eval_loader",
    "eval_loader",
    "normalize_images",
    "measure_framing",
]

log = logging.getLogger(__name__)
cv2.setNumThreads(1)  # one core per loader worker

#: thickness above which a grid cell is foreground (image-width units), as in image2mass:
#: :data:`train_geometry.features.FOREGROUND_THRESHOLD`, the one definition
FOREGROUND = FOREGROUND_THRESHOLD

RGB_FIELDS = tuple(_schema.RGB_FIELDS)
THICK_KEY = _schema.THICK_FIELD
MASK_KEY = _schema.MASK_FIELD


# --------------------------------------------------------------------------- configuration

@dataclass(frozen=True)
class AugmentConfig:
    """The paper's augmentations (defaults) plus colour shifts.

    rotation : maximum rotation in degrees (uniform in ``[-r/2, r/2]``; 360 = any angle).
    translate : maximum shift as a fraction of the image width, per axis.
    scale : zoom range ``(lo, hi)``; 1 = unchanged, < 1 shrinks the object.
    mirror : probability of a horizontal flip.
    brightness, contrast, saturation : maximum relative change (uniform in ``1 +- x``).
    color_cast : maximum per-channel gain change (white balance shift).
    color_prob : probability that colour shifts are applied at all.
    whiten : probability that the image is faded toward white, ``255 - k (255 - x)`` with ``k``
        uniform in :data:`WHITEN_RANGE`: the white background stays white and the object turns
        pale, as a white object on the white background looks (docs/train.md, item 4 ablations).
    background : probability that the rendered background is replaced by a random one
        (:func:`train_geometry.backgrounds.random_background`) through the stored coverage
        ``mask.png``, before the colour shifts; the target is unchanged.
    """

    rotation: float = opt(360.0, "maximum rotation in degrees (uniform in [-r/2, r/2])")
    translate: float = opt(0.12, "maximum shift per axis, in image widths")
    scale: Tuple[float, float] = opt((0.8, 1.07), "zoom range LO HI (< 1 shrinks the object)")
    mirror: float = opt(0.5, "probability of a horizontal flip")
    brightness: float = opt(0.2, "maximum relative brightness change")
    contrast: float = opt(0.2, "maximum relative contrast change")
    saturation: float = opt(0.3, "maximum relative saturation change")
    color_cast: float = opt(0.05, "maximum per-channel gain change (white balance)")
    color_prob: float = opt(0.8, "probability that colour shifts are applied at all")
    whiten: float = opt(0.0, "probability of fading the image toward white (pale objects on "
                             "the white background)")
    background: float = opt(0.0, "probability of putting the object over a random background "
                                 "(flat colour, gradient or smooth noise; needs mask.png)")

    def __post_init__(self):
        lo, hi = self.scale
        if not 0 < lo <= hi:
            raise ValueError(f"scale range must satisfy 0 < lo <= hi, got {self.scale}")
        if not all(0 <= p <= 1 for p in (self.mirror, self.color_prob, self.whiten,
                                         self.background)):
            raise ValueError("mirror, color_prob, whiten and background are probabilities in "
                             "[0, 1]")


@dataclass(frozen=True)
class LoaderOptions:
    """What a training run chooses about reading and augmenting samples (nested in
    ``TrainConfig``); :class:`LoaderConfig` adds what the caller derives for each loader.

    augment : apply :class:`AugmentConfig` (training) or not (validation).
    shuffle_buffer : samples held by the shuffle buffer (per worker; 0 = off).
    resampled : draw shards with replacement (True) or cycle rank/worker-owned shards (False).
    num_workers : loader processes (0: read in the training process).
    """

    augment: bool = opt(True, "augment the training samples (--no-augment: off)")
    aug: AugmentConfig = opt(default_factory=AugmentConfig)
    shuffle_buffer: int = opt(1000, "samples in the shuffle buffer (per worker; 0 = off)")
    resampled: bool = opt(True, "draw shards with replacement (--no-resampled: cycle the "
                                "rank-owned shards)")
    num_workers: int = opt(4, "loader processes", flag="--workers", runtime=True)


@dataclass(frozen=True)
class LoaderConfig(LoaderOptions):
    """Loader options (explicit arguments; nothing read from a CLI namespace):
    :class:`LoaderOptions` plus

    input_size : model input side S; grid : target side G; batch_size : samples per batch.
    seed : stream seed. white_tol : a pixel is background when all channels are
    >= 255 - white_tol. pin_memory, prefetch_factor : torch DataLoader options.
    """

    input_size: int = 299
    grid: int = 19
    batch_size: int = 32
    seed: int = 0
    white_tol: int = 8
    pin_memory: bool = False
    prefetch_factor: int = 4

    @classmethod
    def from_options(cls, options: LoaderOptions, **kw) -> "LoaderConfig":
        """``options`` plus the fields in ``kw`` (``input_size``, ``grid``, ...)."""
        base = {f.name: getattr(options, f.name) for f in dataclasses.fields(LoaderOptions)}
        return cls(**{**base, **kw})


# --------------------------------------------------------------------------- manifest

@dataclass(frozen=True)
class SplitInfo:
    """Shards of one split: absolute ``files``, ``lengths`` (samples per shard), ``num_samples``."""

    name: str
    files: Tuple[str, ...]
    lengths: Tuple[int, ...]
    num_samples: int
    grid: Optional[int] = None      # the generator's target grid (manifest), when recorded


def split_info(data_dir: str, split: str) -> SplitInfo:
    """Shard list of ``split`` from the manifest (``shards.manifest``, timm's ``_info.json``),
    with the generator's grid when the manifest records it."""
    data_dir = os.fspath(data_dir)
    s = _manifest.split_info(data_dir, split)
    files = tuple(_manifest.split_urls(data_dir, split))
    if not files:
        raise ValueError(f"{data_dir}: split {split!r} has no shards")
    missing = [f for f in files if not os.path.isfile(f)]
    if missing:
        raise ValueError(f"{data_dir}: split {split!r}: missing shard files {missing[:3]}")
    lengths = tuple(int(n) for n in s.get("shard_lengths", [0] * len(files)))
    grid = (s.get("thickgen") or {}).get("grid") if isinstance(s, dict) else None
    return SplitInfo(split, files, lengths, int(s.get("num_samples", sum(lengths))),
                     int(grid) if grid else None)


# --------------------------------------------------------------------------- geometry

def sample_affine(rng: np.random.Generator, cfg: AugmentConfig) -> Tuple[np.ndarray, float]:
    """Draw one augmentation as a 2x3 affine in normalised coordinates.

    Normalised coordinates measure both axes in image widths from the image centre
    (``u = (x - W/2) / W``, ``v = (y - H/2) / W``). ``p' = s R M p + t``.

    Returns
    -------
    A : (2, 3) float64 normalised affine (source -> destination).
    s : float, the zoom factor (thickness values scale by it).
    """
    theta = math.radians(rng.uniform(-cfg.rotation / 2, cfg.rotation / 2))
    s = float(rng.uniform(*cfg.scale))
    t = rng.uniform(-cfg.translate, cfg.translate, size=2)
    flip = -1.0 if rng.random() < cfg.mirror else 1.0
    c, si = math.cos(theta), math.sin(theta)
    lin = s * np.array([[c, -si], [si, c]]) @ np.diag([flip, 1.0])
    return np.concatenate([lin, t[:, None]], axis=1), s


def affine_to_pixels(A: np.ndarray, src_wh: Tuple[int, int], dst_wh: Tuple[int, int]) -> np.ndarray:
    """Express a normalised affine ``A`` as an OpenCV pixel matrix (pixel centres at integers).

    Parameters
    ----------
    A : (2, 3) normalised affine; src_wh, dst_wh : (width, height) of source and destination.

    Returns
    -------
    (2, 3) float64 forward matrix for ``cv2.warpAffine``.
    """
    (ws, hs), (wd, hd) = src_wh, dst_wh
    # source pixel -> normalised: u = (x + 0.5 - ws/2) / ws
    S = np.array([[1 / ws, 0, (0.5 - ws / 2) / ws], [0, 1 / ws, (0.5 - hs / 2) / ws], [0, 0, 1]])
    # normalised -> destination pixel: x = u * wd + wd/2 - 0.5
    D = np.array([[wd, 0, wd / 2 - 0.5], [0, wd, hd / 2 - 0.5], [0, 0, 1]])
    A3 = np.vstack([A, [0, 0, 1]])
    return (D @ A3 @ S)[:2]


def warp_pair(rgb: np.ndarray, thick: np.ndarray, A: Optional[np.ndarray], zoom: float,
              out_size: int) -> Tuple[np.ndarray, np.ndarray]:
    """Apply one normalised affine to an image and its full-resolution thickness.

    Parameters
    ----------
    rgb : (H, W, 3) uint8 (or (H, W, 4): a fourth channel, e.g. the coverage, is 0 outside
    the source); thick : (T, T') float; A : (2, 3) normalised affine or None (identity).
    zoom : the affine's scale factor; out_size : output image side.

    Returns
    -------
    image : (out_size, out_size, 3) uint8, white outside the source.
    thick : (T, T') float32, zero outside, values multiplied by ``zoom``.
    """
    h, w = rgb.shape[:2]
    if A is None:
        if (h, w) == (out_size, out_size):
            img = rgb
        else:
            interp = cv2.INTER_AREA if max(h, w) > out_size else cv2.INTER_LINEAR
            img = cv2.resize(rgb, (out_size, out_size), interpolation=interp)
        return np.ascontiguousarray(img), np.asarray(thick, dtype=np.float32)
    if max(h, w) > 1.25 * out_size:  # anti-alias large sources before the warp
        f = out_size / max(h, w)
        rgb = cv2.resize(rgb, (max(1, round(w * f)), max(1, round(h * f))),
                         interpolation=cv2.INTER_AREA)
        h, w = rgb.shape[:2]
    M = affine_to_pixels(A, (w, h), (out_size, out_size))
    img = cv2.warpAffine(rgb, M, (out_size, out_size), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=(255, 255, 255, 0))
    th, tw = thick.shape
    Mt = affine_to_pixels(A, (tw, th), (tw, th))
    t = cv2.warpAffine(np.asarray(thick, dtype=np.float32), Mt, (tw, th), flags=cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    t *= np.float32(zoom)
    return img, t


#: range of the share of contrast to white that ``AugmentConfig.whiten`` keeps
WHITEN_RANGE = (0.1, 0.5)


def whiten(rgb: np.ndarray, k: float) -> np.ndarray:
    """(H, W, 3) uint8 faded toward white: ``255 - k (255 - x)`` (white stays white)."""
    v = np.arange(256, dtype=np.float32)
    lut = np.clip(255.0 - k * (255.0 - v) + 0.5, 0, 255).astype(np.uint8)
    return cv2.LUT(rgb, lut)


def color_jitter(rgb: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Brightness, contrast, per-channel gain (one LUT pass) and saturation on (H, W, 3) uint8,
    then, with probability ``cfg.whiten``, :func:`whiten` (no draw when ``cfg.whiten`` is 0)."""
    if cfg.whiten > 0 and rng.random() < cfg.whiten:
        return whiten(_jitter(rgb, rng, cfg), rng.uniform(*WHITEN_RANGE))
    return _jitter(rgb, rng, cfg)


def _jitter(rgb: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    if rng.random() >= cfg.color_prob:
        return rgb
    b = rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
    c = rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)
    gains = b * rng.uniform(1 - cfg.color_cast, 1 + cfg.color_cast, size=3)
    v = np.arange(256, dtype=np.float32) / 255.0
    lut = ((v[:, None] - 0.5) * c + 0.5) * gains[None, :].astype(np.float32)
    lut = np.clip(lut * 255.0 + 0.5, 0, 255).astype(np.uint8).reshape(1, 256, 3)
    out = cv2.LUT(rgb, lut)
    s = rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)
    if abs(s - 1) > 1e-3:
        gray = cv2.cvtColor(cv2.cvtColor(out, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
        out = cv2.addWeighted(out, s, gray, 1 - s, 0)
    return out


def silhouette_grid(rgb: np.ndarray, grid: int, white_tol: int = 8) -> np.ndarray:
    """Share of non-white pixels of (H, W, 3) uint8 ``rgb`` in each of (grid, grid) cells."""
    fg = (rgb.min(axis=2) < 255 - white_tol).astype(np.float32)
    return area_average(fg, grid)


# --------------------------------------------------------------------------- decoding

def _decode_rgb(v, where: str) -> np.ndarray:
    if isinstance(v, np.ndarray):
        a = v
    else:
        a = cv2.imdecode(np.frombuffer(v, np.uint8), cv2.IMREAD_UNCHANGED)
        if a is None:
            raise ValueError(f"{where}: rgb image is not a decodable image")
        if a.ndim == 3 and a.shape[2] == 4:
            a = cv2.cvtColor(a, cv2.COLOR_BGRA2RGB)
        elif a.ndim == 3:
            a = cv2.cvtColor(a, cv2.COLOR_BGR2RGB)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{where}: rgb image must be (H, W, 3), got {a.shape}")
    if a.dtype != np.uint8:
        if a.dtype == np.uint16:
            a = (a >> 8).astype(np.uint8)
        elif np.issubdtype(a.dtype, np.floating):  # PIL/"rgb" style decodes in [0, 1]
            a = np.clip(a * 255 + 0.5, 0, 255).astype(np.uint8)
        else:
            raise ValueError(f"{where}: rgb image has unsupported dtype {a.dtype}")
    return a


def _decode_mask(v, where: str, shape) -> np.ndarray:
    a = v if isinstance(v, np.ndarray) else cv2.imdecode(np.frombuffer(v, np.uint8),
                                                          cv2.IMREAD_GRAYSCALE)
    if a is None:
        raise ValueError(f"{where}: {MASK_KEY} is not a decodable image")
    if a.dtype != np.uint8 or a.shape != tuple(shape[:2]):
        raise ValueError(f"{where}: {MASK_KEY} must be uint8 {tuple(shape[:2])} like the rgb "
                         f"image, got {a.dtype} {a.shape}")
    return a


def _decode_npy(v, key: str, where: str) -> np.ndarray:
    if isinstance(v, np.ndarray):
        a = v
    elif isinstance(v, torch.Tensor):
        a = v.numpy()
    else:
        try:
            a = np.load(io.BytesIO(v), allow_pickle=False)
        except Exception as exc:
            raise ValueError(f"{where}: {key} is not a valid .npy: {exc}") from exc
    if a.ndim != 2:
        raise ValueError(f"{where}: {key} must be 2-D, got shape {a.shape}")
    return a


def sample_meta(sample: Dict[str, Any]) -> Dict[str, Any]:
    """The JSON metadata of a raw sample (``json`` bytes) as a dict; ``{}`` when it has none."""
    v = sample.get(_schema.JSON_FIELD)
    if v is None:
        return {}
    if isinstance(v, dict):
        return v
    try:
        m = json.loads(v.decode("utf-8") if isinstance(v, (bytes, bytearray)) else v)
    except ValueError as exc:
        raise ValueError(f"{sample.get('__url__', '?')}:{sample.get('__key__', '?')}: json "
                         f"metadata is not valid JSON ({exc})") from exc
    if not isinstance(m, dict):
        raise ValueError(f"{sample.get('__url__', '?')}:{sample.get('__key__', '?')}: json "
                         "metadata is not an object")
    return m


# --------------------------------------------------------------------------- sample transform

class SampleTransform:
    """Decode + (augment) + target one shard sample.

    Parameters
    ----------
    input_size, grid : model input side and target grid side.
    augment : None (validation) or an :class:`AugmentConfig`.
    with_silhouette : also return the silhouette grid of the unaugmented image.
    with_meta : also return ``meta`` (the parsed JSON) and ``thick_max`` (the unaugmented
        full-resolution maximum thickness).
    """

    def __init__(self, input_size: int, grid: int, augment: Optional[AugmentConfig] = None,
                 with_silhouette: bool = False, white_tol: int = 8, with_meta: bool = False):
        self.input_size = int(input_size)
        self.grid = int(grid)
        self.augment = augment
        self.with_silhouette = with_silhouette
        self.white_tol = int(white_tol)
        self.with_meta = with_meta

    def __call__(self, sample: Dict[str, Any], rng: Optional[np.random.Generator] = None) -> Dict[str, Any]:
        key = sample.get("__key__", "?")
        where = f"{sample.get('__url__', '?')}:{key}"
        rgb_key = next((k for k in RGB_FIELDS if k in sample), None)
        if rgb_key is None or THICK_KEY not in sample:
            raise ValueError(f"{where}: sample needs {' or '.join(RGB_FIELDS)} and {THICK_KEY} "
                             f"(has {sorted(sample)})")
        rgb = _decode_rgb(sample[rgb_key], where)
        thick = _decode_npy(sample[THICK_KEY], THICK_KEY, where).astype(np.float32)
        if not np.all(np.isfinite(thick)):
            raise ValueError(f"{where}: {THICK_KEY} contains NaN or inf")
        base = area_average(thick, self.grid)
        fg = base > FOREGROUND
        out = {"__key__": key, "fg_sum": np.float32(base[fg].sum()),
               "fg_count": np.float32(fg.sum())}
        if self.with_silhouette:
            out["silhouette"] = silhouette_grid(rgb, self.grid, self.white_tol)
        if self.with_meta:
            out["meta"] = sample_meta(sample)
            out["thick_max"] = np.float32(thick.max()) if thick.size else np.float32(0)
        if self.augment is not None:
            if rng is None:
                raise ValueError("augmenting needs an explicit np.random.Generator")
            A, zoom = sample_affine(rng, self.augment)
            if self.augment.background > 0 and rng.random() < self.augment.background:
                img, t = self._warp_over_background(sample, where, rgb, thick, A, zoom, rng)
            else:
                img, t = warp_pair(rgb, thick, A, zoom, self.input_size)
            img = color_jitter(img, rng, self.augment)
            target = area_average(t, self.grid)
        else:
            img, _ = warp_pair(rgb, thick, None, 1.0, self.input_size)
            target = base
        out["image"] = img
        out["target"] = target
        return out

    def _warp_over_background(self, sample, where, rgb, thick, A, zoom, rng):
        """:func:`warp_pair` of the object over a random background (module
        :mod:`train_geometry.backgrounds`): the coverage is warped with the image."""
        if MASK_KEY not in sample:
            raise ValueError(f"{where}: --aug-background needs {MASK_KEY} "
                             f"(has {sorted(sample)})")
        mask = _decode_mask(sample[MASK_KEY], where, rgb.shape)
        scene = sample_meta(sample).get("scene") or {}
        white = over_white(rgb, mask, scene.get("background", (1.0, 1.0, 1.0)))
        img4, t = warp_pair(np.dstack([white, mask]), thick, A, zoom, self.input_size)
        bg = random_background(rng, self.input_size)
        return composite(np.ascontiguousarray(img4[:, :, :3]),
                         np.ascontiguousarray(img4[:, :, 3]), bg), t


def collate(samples: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    """Stack transformed samples into tensors (images stay uint8 HWC; see module docstring)."""
    batch = {"key": [s["__key__"] for s in samples],
             "image": torch.from_numpy(np.stack([s["image"] for s in samples])),
             "target": torch.from_numpy(np.stack([s["target"] for s in samples])),
             "fg_sum": torch.tensor([s["fg_sum"] for s in samples]),
             "fg_count": torch.tensor([s["fg_count"] for s in samples])}
    if "silhouette" in samples[0]:
        batch["silhouette"] = torch.from_numpy(np.stack([s["silhouette"] for s in samples]))
    if "meta" in samples[0]:
        batch["meta"] = [s["meta"] for s in samples]
        batch["thick_max"] = torch.tensor([s["thick_max"] for s in samples])
    return batch


def normalize_images(images: torch.Tensor, mean: Sequence[float], std: Sequence[float],
                     device=None, channels_last: bool = True) -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, H, W) float32 ``(x / 255 - mean) / std`` on ``device``
    (channels_last memory: the HWC batch is permuted, not copied)."""
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must be (B, H, W, 3), got {tuple(images.shape)}")
    x = images.to(device, non_blocking=True).permute(0, 3, 1, 2).float()
    m = torch.tensor(mean, device=x.device, dtype=x.dtype).view(1, 3, 1, 1) * 255.0
    s = torch.tensor(std, device=x.device, dtype=x.dtype).view(1, 3, 1, 1) * 255.0
    x = (x - m) / s
    return x.contiguous(memory_format=torch.channels_last) if channels_last else x.contiguous()


# --------------------------------------------------------------------------- streams

def _worker() -> Tuple[int, int]:
    wi = get_worker_info()
    return (wi.id, wi.num_workers) if wi is not None else (0, 1)


def _seed_of(*parts) -> List[int]:
    return [int(p) & 0xFFFFFFFF for p in parts]


class _ShardStream(IterableDataset):
    """Yields ``dict(url=...)`` for the shards one rank/worker reads (see module docstring)."""

    def __init__(self, files: Sequence[str], *, infinite: bool, resampled: bool, seed: int,
                 start: int, rank: int, world: int, shuffle: bool):
        self.files = list(files)
        self.infinite, self.resampled, self.shuffle = infinite, resampled, shuffle
        self.seed, self.start, self.rank, self.world = seed, start, rank, world

    def __iter__(self):
        wid, nw = _worker()
        rng = np.random.default_rng(_seed_of(self.seed, self.start, self.rank, wid, 7))
        if self.infinite and self.resampled:
            while True:
                yield {"url": self.files[int(rng.integers(len(self.files)))]}
        slot, nslots = self.rank * nw + wid, self.world * nw
        mine = self.files[slot::nslots]
        if self.infinite and not mine:
            raise ValueError(f"{len(self.files)} shards cannot feed {nslots} rank x worker "
                             "slots without resampling: use resampled=True or more shards")
        while True:
            order = rng.permutation(len(mine)) if self.shuffle else range(len(mine))
            for i in order:
                yield {"url": mine[i]}
            if not self.infinite:
                return


def _read_stage(infos: Union[SplitInfo, Sequence[SplitInfo]], handler):
    """``dict(url=...)`` stream -> raw samples (``shards.reader.read_shards``: a damaged shard,
    or one shorter than the manifest says, goes to ``handler``). ``infos``: the split(s)
    whose shards the stream names."""
    infos = [infos] if isinstance(infos, SplitInfo) else infos
    lengths = {f: n for info in infos for f, n in zip(info.files, info.lengths)
               if n > 0}  # 0: not recorded
    return functools.partial(_reader.read_shards, lengths=lengths, handler=handler)


def _bad_sample(sample: Dict[str, Any], exc: ValueError, handler) -> bool:
    """Hand a sample that does not decode to ``handler`` as a :class:`shards.reader.ShardError`
    naming shard and key (``lost=1``); True: skip it, False: end the stream; no handler:
    raise ``exc``."""
    if handler is None:
        raise exc
    url, key = sample.get("__url__", "?"), sample.get("__key__")
    reason = str(exc)
    if reason.startswith(f"{url}:{key}: "):   # the decoders' own prefix
        reason = reason[len(f"{url}:{key}: "):]
    return bool(handler(_reader.ShardError(url, reason, key=key, lost=1)))


def _keep_categories(categories: Sequence[str], handler=None):
    """Stage keeping the raw samples whose ``json["category"]`` is one of ``categories``; a
    sample whose JSON does not parse goes to ``handler`` (see :func:`_bad_sample`)."""
    wanted = frozenset(str(c) for c in categories)

    def stage(src):
        for sample in src:
            try:
                category = sample_meta(sample).get("category")
            except ValueError as exc:
                if not _bad_sample(sample, exc, handler):
                    return
                continue
            if str(category) in wanted:
                yield sample
    return stage


def _make_transform_stage(transform: SampleTransform, seed: int, start: int, rank: int,
                          handler=None):
    """Stage applying ``transform``; a sample that does not decode (``ValueError``) goes to
    ``handler`` (see :func:`_bad_sample`)."""
    def stage(src):
        wid, _ = _worker()
        rng = np.random.default_rng(_seed_of(seed, start, rank, wid, 11))
        for sample in src:
            try:
                out = transform(sample, rng)
            except ValueError as exc:
                if not _bad_sample(sample, exc, handler):
                    return
                continue
            yield out
    return stage


def _make_batch_stage(batch_size: int, partial: bool, skips: "_reader.SkipLog"):
    """Batches with ``skipped`` = the records ``skips`` gathered since the previous batch."""
    def stage(src):
        buf = []
        for sample in src:
            buf.append(sample)
            if len(buf) == batch_size:
                batch = collate(buf)
                batch["skipped"] = skips.drain()
                yield batch
                buf = []
        if buf and partial:
            batch = collate(buf)
            batch["skipped"] = skips.drain()
            yield batch
        if skips.records:
            yield {"key": [], "skipped": skips.drain()}
    return stage


def _make_shuffle_stage(bufsize: int, seed: int, start: int, rank: int):
    def stage(src):
        wid, _ = _worker()
        rng = random.Random(zlib.crc32(repr((seed, start, rank, wid)).encode()))
        yield from wds.shuffle(bufsize, initial=min(bufsize, 100), rng=rng)(src)
    return stage


def _loader(pipeline, cfg: LoaderConfig):
    kw = dict(batch_size=None, num_workers=cfg.num_workers, pin_memory=cfg.pin_memory)
    if cfg.num_workers > 0:
        kw["prefetch_factor"] = cfg.prefetch_factor
    return torch.utils.data.DataLoader(pipeline, **kw)


def make_train_loader(data_dir: str, split: str, cfg: LoaderConfig, *, rank: int = 0,
                      world: int = 1, start_step: int = 0):
    """Infinite training loader over ``split`` of one folder (batches as in the module
    docstring): :func:`train_loader` of that folder alone.

    Parameters
    ----------
    data_dir : shard folder with ``_info.json``; split : e.g. ``"train"``.
    cfg : loader options; rank, world : DDP position; start_step : the optimizer step the stream
        starts at (seeds the stream, so a resumed run continues deterministically).
    """
    return train_loader([data_dir], [split_info(data_dir, split)], None, cfg, rank=rank,
                        world=world, start_step=start_step)


def _source_seed(seed: int, index: int) -> int:
    return zlib.crc32(f"mix-source:{int(seed)}:{int(index)}".encode())


class _MixStream(IterableDataset):
    """Raw samples, each from source ``i`` with probability ``p_i`` (one rank/worker's view)."""

    def __init__(self, streams: Sequence[IterableDataset], probabilities: Sequence[float], *,
                 seed: int, start: int, rank: int, infos: Sequence[SplitInfo], skips: Any):
        self.streams = list(streams)
        self.infos, self.skips = list(infos), skips
        self.p = np.asarray(probabilities, dtype=np.float64)
        self.seed, self.start, self.rank = seed, start, rank

    def __iter__(self):
        wid, _ = _worker()
        rng = np.random.default_rng(_seed_of(self.seed, self.start, self.rank, wid, 13))
        read = _read_stage(self.infos, self.skips)  # damaged shards go to the skip log
        its = [iter(read(iter(s))) for s in self.streams]
        while True:
            for i in rng.choice(len(its), size=256, p=self.p):
                yield next(its[i])


def train_loader(folders: Sequence[str], infos: Sequence[SplitInfo],
                 probabilities: Optional[Sequence[float]], cfg: LoaderConfig, *, rank: int = 0,
                 world: int = 1, start_step: int = 0):
    """The training loader (the one implementation behind :func:`make_train_loader` and
    :func:`train_geometry.mixing.make_train_loader`): an infinite stream over the training
    split of one or more folders.

    Parameters
    ----------
    folders : (k,) shard folders (named in errors); infos : (k,) their :class:`SplitInfo`.
    probabilities : (k,) per-draw probability of each folder (``None`` with one folder).
        One folder reads its shard stream seeded by ``cfg.seed``; several draw the folder of
        each sample with ``np.random.default_rng((seed, start_step, rank, worker))``, each
        folder's shard stream seeded from ``(seed, folder index)``.
    cfg, rank, world, start_step : as in :func:`make_train_loader`.
    """
    if len(folders) != len(infos) or not infos:
        raise ValueError("train_loader: folders and infos must be non-empty and match")
    slots = world * max(1, cfg.num_workers)
    for folder, info in zip(folders, infos):
        if not cfg.resampled and len(info.files) < slots:
            raise ValueError(f"{folder}: split {info.name!r} has {len(info.files)} shards, "
                             f"fewer than the {world} ranks x {max(1, cfg.num_workers)} loader "
                             "workers that would each own some: use resampled shards or fewer "
                             "workers")
    skips = _reader.SkipLog()
    if len(infos) == 1:
        stages: List[Any] = [
            _ShardStream(infos[0].files, infinite=True, resampled=cfg.resampled, seed=cfg.seed,
                         start=start_step, rank=rank, world=world, shuffle=True),
            _read_stage(infos[0], skips)]
    else:
        streams = [_ShardStream(info.files, infinite=True, resampled=cfg.resampled,
                                seed=_source_seed(cfg.seed, i), start=start_step, rank=rank,
                                world=world, shuffle=True)
                   for i, info in enumerate(infos)]
        stages = [_MixStream(streams, probabilities, seed=cfg.seed, start=start_step, rank=rank,
                             infos=infos, skips=skips)]
    if cfg.shuffle_buffer > 0:
        stages.append(_make_shuffle_stage(cfg.shuffle_buffer, cfg.seed, start_step, rank))
    tf = SampleTransform(cfg.input_size, cfg.grid, cfg.aug if cfg.augment else None,
                         white_tol=cfg.white_tol)
    stages += [_make_transform_stage(tf, cfg.seed, start_step, rank, handler=skips),
               _make_batch_stage(cfg.batch_size, False, skips)]
    return _loader(wds.DataPipeline(*stages), cfg)


def make_eval_loader(data_dir: Union[str, Sequence[str]], split: str, cfg: LoaderConfig, *,
                     rank: int = 0, world: int = 1, with_silhouette: bool = True,
                     categories: Optional[Sequence[str]] = None, with_meta: bool = False):
    """One pass over every sample of ``split`` (no augmentation, no shuffling); under DDP each
    rank reads ``files[rank::world]`` (split further by worker). Partial last batches kept.

    ``data_dir`` is one shard folder or a sequence of them (their splits read one after the
    other, in the order given); ``categories`` keeps only the samples whose
    ``json["category"]`` is listed; ``with_meta`` adds ``meta`` and ``thick_max`` to the
    batches (see :class:`SampleTransform`)."""
    dirs = [data_dir] if isinstance(data_dir, (str, os.PathLike)) else list(data_dir)
    if not dirs:
        raise ValueError("make_eval_loader: no shard folder given")
    return eval_loader([split_info(d, split) for d in dirs], cfg, rank=rank, world=world,
                       with_silhouette=with_silhouette, categories=categories,
                       with_meta=with_meta)


def eval_loader(infos: Sequence[SplitInfo], cfg: LoaderConfig, *, rank: int = 0,
                world: int = 1, with_silhouette: bool = True,
                categories: Optional[Sequence[str]] = None, with_meta: bool = False):
    """:func:`make_eval_loader` over splits already resolved (:func:`split_info`), so a
    caller that validates again and again (the trainer) reads the manifests once."""
    if not infos:
        raise ValueError("eval_loader: no split given")
    all_files = tuple(f for info in infos for f in info.files)
    tf = SampleTransform(cfg.input_size, cfg.grid, None, with_silhouette=with_silhouette,
                         white_tol=cfg.white_tol, with_meta=with_meta)
    files = all_files[rank::world]
    if not files:
        return []
    nw = min(cfg.num_workers, len(files))
    skips = _reader.SkipLog()
    stages = [_ShardStream(files, infinite=False, resampled=False, seed=cfg.seed, start=0,
                           rank=0, world=1, shuffle=False),
              _read_stage(infos, skips)]
    if categories is not None:
        stages.append(_keep_categories(categories, handler=skips))
    stages += [_make_transform_stage(tf, cfg.seed, 0, 0, handler=skips),
               _make_batch_stage(cfg.batch_size, True, skips)]
    return _loader(wds.DataPipeline(*stages), dataclasses.replace(cfg, num_workers=nw))


def measure_framing(data_dir: str, split: str = "train", max_samples: int = 256,
                    threshold: int = 250) -> Dict[str, Any]:
    """How the (unaugmented) views of ``split`` frame their objects, for ``train_geometry.predict``.

    ``fill`` is the median over up to ``max_samples`` samples (manifest order) of the object's
    bounding-square side over the image side, the object being the pixels whose mean RGB is
    below ``threshold``. Returns ``{"fill": float, "threshold": int, "samples": int,
    "fill_p10": float, "fill_p90": float}``.
    """
    fills = []
    info = split_info(data_dir, split)
    damaged = _reader.SkipLog()      # damaged data is the trainer's to count: skip it here
    for raw in _reader.read_shards([{"url": u} for u in info.files], handler=damaged):
        rgb_key = next((k for k in RGB_FIELDS if k in raw), None)
        if rgb_key is None:
            continue
        try:
            rgb = _decode_rgb(raw[rgb_key], f"{raw['__url__']}:{raw['__key__']}")
        except ValueError:
            continue
        fg = rgb.mean(axis=2) < threshold
        rows, cols = np.flatnonzero(fg.any(axis=1)), np.flatnonzero(fg.any(axis=0))
        if len(rows):
            side = max(rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1)
            fills.append(side / max(rgb.shape[:2]))
        if len(fills) >= max_samples:
            break
    if not fills:
        raise ValueError(f"{data_dir}: split {split!r} has no samples with a foreground")
    f = np.asarray(fills)
    return {"fill": float(np.median(f)), "threshold": int(threshold), "samples": int(len(f)),
            "fill_p10": float(np.percentile(f, 10)), "fill_p90": float(np.percentile(f, 90))}
