"""Photo -> thickness grid (+ geometric features): the geometry module at inference time.

Pipeline of :class:`Predictor` for each image (any size, path / PIL image / array):

1. **Load** as RGB uint8 (alpha composited onto white, grey expanded, float ``[0, 1]`` scaled).
2. **Find the object** (:func:`find_foreground`), after turning a uniform non-white
   background white (:func:`whiten_background`; photos on white are untouched): pixels whose
   mean RGB is below ``threshold`` (250, the authors' non-white test), cleaned with the
   authors' morphology (close with a 13 px ellipse, erode 5 px, open 4 px) at their working
   resolution (the image's longer side scaled to 256 px, aspect kept); the exact raw pixels next to the cleaned blob are added back, so the
   bounding box is pixel-exact and independent of the working scale.
3. **Frame** (:func:`frame_box`) as the training data is framed: a square crop centred on the
   object's bounding box whose side is ``max(box_w, box_h) / fill``; parts outside the photo are
   white. ``fill`` comes from the checkpoint (``extra["framing"]``) when the trainer recorded it,
   else :data:`DEFAULT_FRAMING`, else the ``framing=`` argument.
4. **Resize** the crop to the model's input size (area filter when shrinking, bilinear when
   growing) and normalise with the checkpoint's mean/std.
5. **Predict** with test-time augmentation over the 8 flips/rotations, each mapped back by its
   inverse, reduced by the median (default) or mean (:mod:`train_geometry.tta`).
6. **Mask** the grid with the object's coarse mask (cells that the cleaned foreground does not
   touch are set to 0, as in the authors' ``get_mask_and_rect``).

Units
-----
The model predicts thickness in units of the *crop's* width (``grid_framed``: the frame the model
saw, and the frame the paper's features and the 1/32 foreground threshold refer to). Cropping
changes that unit: ``grid = grid_framed * side / W`` expresses the same thickness in units of the
**original photo's width** ``W`` (``side`` = crop side in photo pixels). Both grids cover the crop
square: cell ``(r, c)`` spans photo pixels ``x0 + [c, c+1] * side / G``, ``y0 + [r, r+1] * side / G``.
Features (:func:`~train_geometry.features.geometric_features`) are computed on ``grid_framed``.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from train_geometry.features import (
    FOREGROUND_THRESHOLD, Rect, fit_rect, geometric_features, image2mass_vector,
)
from train_geometry.tta import N_TRANSFORMS, check_reduce, tta_predict

__all__ = [
    "Framing", "DEFAULT_FRAMING", "Prediction", "Predictor", "load_image", "find_foreground",
    "find_object", "frame_box", "crop_square", "render_overlay", "whiten_background",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Framing:
    """How an object is found in a photo and framed for the model.

    Attributes
    ----------
    fill : float
        Side of the object's bounding square divided by the side of the model's frame, in
        ``(0, 1]`` (0.8 = the object's longer extent covers 80% of the frame width). The
        default 0.775 is the middle of the generator's default ``ViewConfig.fill_range``
        (0.6, 0.95), which frames the object so that it reaches ``f`` of the half-frame.
    threshold : int
        A pixel is foreground when the mean of its R, G, B is below this (0..255).
    clean : bool
        Apply the authors' morphological clean-up (close 13, erode 5, open 4 px at 256 px).
    work_size : int
        Longer image side, in pixels, at which the clean-up kernels are applied.
    background : bool
        When the photo's border is a uniform colour that is not white (a grey or coloured
        studio background), turn the pixels of that colour white before finding the object
        (:func:`whiten_background`), as the model was trained on white backgrounds. Photos on
        white are left exactly as they are.
    """

    fill: float = 0.775
    threshold: int = 250
    clean: bool = True
    work_size: int = 256
    background: bool = True

    def __post_init__(self):
        if not 0.0 < float(self.fill) <= 1.0:
            raise ValueError(f"Framing.fill must be in (0, 1], got {self.fill!r}")
        if not 0 < int(self.threshold) <= 255:
            raise ValueError(f"Framing.threshold must be in 1..255, got {self.threshold!r}")
        if int(self.work_size) < 16:
            raise ValueError(f"Framing.work_size must be >= 16, got {self.work_size!r}")

    @classmethod
    def from_dict(cls, d) -> "Framing":
        names = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in dict(d).items() if k in names})

    def to_dict(self) -> dict:
        return {"fill": float(self.fill), "threshold": int(self.threshold),
                "clean": bool(self.clean), "work_size": int(self.work_size),
                "background": bool(self.background)}


DEFAULT_FRAMING = Framing()


@dataclass(frozen=True)
class Prediction:
    """The result for one image (see the module docstring for units).

    Attributes
    ----------
    grid : (G, G) float32
        Thickness in units of the ORIGINAL photo's width, on the crop square's cells.
    grid_framed : (G, G) float32
        Thickness in units of the crop's width (what the model predicts; features use it).
    mask : (H, W) bool
        Foreground of the original photo.
    grid_mask : (G, G) bool
        Foreground cells, ``grid_framed > 1/32``.
    box : (3,) tuple of int
        ``(x0, y0, side)``: the crop square in photo pixels (may extend past the photo).
    scale : float
        ``side / W``, so that ``grid = grid_framed * scale``.
    found : bool
        False when no foreground was found (the whole photo was framed instead).
    rect : Rect or None
        Fitted rectangle in cells of the framed grid (None when empty).
    features : dict or None
        :func:`geometric_features` of ``grid_framed`` when dims were given.
    vector : (35,) float64 or None
        :func:`image2mass_vector` of ``grid_framed`` when dims were given.
    image_size : (2,) tuple of int
        ``(H, W)`` of the photo.
    source : str or None
        The path, when the image came from a file.
    """

    grid: np.ndarray
    grid_framed: np.ndarray
    mask: np.ndarray
    grid_mask: np.ndarray
    box: tuple
    scale: float
    found: bool
    rect: Optional[Rect] = None
    features: Optional[dict] = None
    vector: Optional[np.ndarray] = None
    image_size: tuple = (0, 0)
    source: Optional[str] = None

    def rect_corners_px(self) -> Optional[np.ndarray]:
        """Corners of the fitted rectangle in photo pixel coordinates, ``(4, 2)`` ``(x, y)``."""
        if self.rect is None:
            return None
        x0, y0, side = self.box
        g = self.grid.shape[0]
        return self.rect.corners() * (side / g) + np.array([x0, y0], dtype=np.float64)

    def to_dict(self) -> dict:
        """JSON-friendly summary (grids as nested lists)."""
        d = {
            "source": self.source,
            "image_size": list(self.image_size),
            "found": bool(self.found),
            "box": [int(v) for v in self.box],
            "scale": float(self.scale),
            "grid": np.round(self.grid.astype(np.float64), 6).tolist(),
            "grid_framed": np.round(self.grid_framed.astype(np.float64), 6).tolist(),
        }
        # every key is always present (null when not computed), so consumers see one schema
        d["rect"] = None if self.rect is None else {
            "center": list(self.rect.center), "length": self.rect.length,
            "width": self.rect.width, "angle": self.rect.angle}
        d["features"] = None if self.features is None else dict(self.features)
        d["vector"] = None if self.vector is None else [float(v) for v in self.vector]
        return d


# ----------------------------------------------------------------------------- image handling

def load_image(image) -> tuple:
    """Return ``(rgb (H, W, 3) uint8, source or None)`` from a path, PIL image or array.

    Arrays may be (H, W) grey, (H, W, 3) RGB or (H, W, 4) RGBA; uint8, or float in ``[0, 1]``.
    Transparent pixels are composited onto white.
    """
    source = None
    if isinstance(image, (str, os.PathLike)):
        source = os.fspath(image)
        from PIL import Image, UnidentifiedImageError

        if not os.path.isfile(source):
            raise ValueError(f"{source}: image file does not exist")
        try:
            with Image.open(source) as im:
                im.load()
                image = _pil_to_array(im)
        except Image.DecompressionBombError as exc:
            raise ValueError(f"{source}: not opened, too many pixels: {exc} (a trusted file "
                             "this big opens with a higher limit: predict --max-pixels, or "
                             "PIL.Image.MAX_IMAGE_PIXELS)") from exc
        except (UnidentifiedImageError, OSError) as exc:
            raise ValueError(f"{source}: cannot read image: {exc}") from exc
    if type(image).__module__.startswith("PIL"):
        image = _pil_to_array(image)
    a = np.asarray(image)
    name = source or "image"
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] not in (1, 3, 4) or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"{name}: expected (H, W), (H, W, 3) or (H, W, 4), got {a.shape}")
    if a.dtype == np.bool_:
        a = a.astype(np.uint8) * 255
    if a.dtype != np.uint8:
        f = a.astype(np.float64)
        if not np.all(np.isfinite(f)):
            raise ValueError(f"{name}: image has NaN or infinite values")
        if np.issubdtype(a.dtype, np.floating):
            if f.min() < 0 or f.max() > 1:
                raise ValueError(f"{name}: float images must be in [0, 1]")
            f = f * 255.0
        elif a.dtype == np.uint16:       # 16-bit images (PNG, cv2.IMREAD_UNCHANGED)
            f = f * (255.0 / 65535.0)
        elif f.min() < 0 or f.max() > 65535:
            raise ValueError(f"{name}: integer image values must be in 0..255 (8 bit) or "
                             f"0..65535 (16 bit), got {f.min():g}..{f.max():g}")
        elif f.max() > 255:              # e.g. PIL's 32-bit "I" mode holding 16-bit data
            f = f * (255.0 / 65535.0)
        a = np.clip(np.rint(f), 0, 255).astype(np.uint8)
    if a.shape[2] == 1:
        a = np.repeat(a, 3, axis=2)
    elif a.shape[2] == 4:
        alpha = a[..., 3:4].astype(np.float32) / 255.0
        a = np.rint(a[..., :3] * alpha + 255.0 * (1.0 - alpha)).astype(np.uint8)
    return np.ascontiguousarray(a), source


def _pil_to_array(im) -> np.ndarray:
    """PIL image -> array for :func:`load_image`: RGB(A) uint8, or 16-bit grey as uint16.

    ``convert("RGB")`` clips 16-bit grey (modes ``I;16*`` and ``I``) at 255, which turns a
    16-bit photo white; those are returned as uint16 and rescaled by :func:`load_image`.
    """
    if im.mode.startswith("I;16") or im.mode == "I":
        a = np.asarray(im)
        return np.clip(a, 0, 65535).astype(np.uint16)
    if im.mode == "F":
        a = np.asarray(im, dtype=np.float64)
        return a / 255.0 if a.max(initial=0.0) > 1.0 else a
    if im.mode in ("RGBA", "LA", "PA", "La") or (im.mode == "P" and "transparency" in im.info):
        return np.asarray(im.convert("RGBA"))
    return np.asarray(im.convert("RGB"))


def _ellipse(k: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))


def _nonwhite(rgb: np.ndarray, threshold: int) -> np.ndarray:
    """``R + G + B < 3 * threshold`` (element-wise adds: much faster than a sum over axis 2)."""
    total = rgb[..., 0].astype(np.uint16) + rgb[..., 1] + rgb[..., 2]
    return total < 3 * int(threshold)


def whiten_background(rgb: np.ndarray, threshold: int = 250, min_share: float = 0.75,
                      min_tol: float = 10.0) -> np.ndarray:
    """(H, W, 3) uint8 photo with a uniform non-white background turned white.

    The background colour is the median of the 1-pixel border. ``rgb`` itself is returned when
    that is white already (mean >= ``threshold``) or fewer than ``min_share`` of the border
    pixels are within the tolerance of it (clutter, or the object fills the border); otherwise
    every pixel within the tolerance (max channel difference <= ``max(min_tol, 4 * MAD)`` of
    the border) becomes white.
    """
    if rgb.shape[0] < 3 or rgb.shape[1] < 3:
        return rgb
    border = np.concatenate([rgb[0], rgb[-1], rgb[1:-1, 0], rgb[1:-1, -1]]).astype(np.float32)
    bg = np.median(border, axis=0)
    if float(bg.mean()) >= threshold:
        return rgb
    dev = np.abs(border - bg).max(axis=1)
    tol = max(float(min_tol), 4.0 * float(np.median(dev)) * 1.4826)
    if float(np.mean(dev <= tol)) < min_share:
        return rgb
    near = np.abs(rgb.astype(np.int16) - bg.astype(np.int16)).max(axis=2) <= tol
    out = rgb.copy()
    out[near] = 255
    return out


def find_foreground(rgb: np.ndarray, framing: Framing = DEFAULT_FRAMING) -> np.ndarray:
    """Foreground (non-white) mask of an RGB photo.

    Parameters
    ----------
    rgb : (H, W, 3) uint8
    framing : Framing
        ``threshold``, ``clean`` and ``work_size`` are used.

    Returns
    -------
    (H, W) bool
        Cleaned object mask: the clean-up at ``work_size`` (the authors' kernels: close with a
        13 px ellipse, erode 5 px, open 4 px), upsampled, plus the raw non-white pixels within
        the clean-up's reach of it (so thin edges lost to the erosion come back exactly).
    """
    raw = _nonwhite(rgb, framing.threshold)
    if not framing.clean or not raw.any():
        return raw
    h, w = raw.shape
    s = float(framing.work_size) / max(h, w)
    ws = (max(1, int(round(w * s))), max(1, int(round(h * s))))
    small = cv2.resize(rgb, ws, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    m = _nonwhite(small, framing.threshold).astype(np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, _ellipse(13))
    m = cv2.erode(m, _ellipse(5), iterations=1)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, _ellipse(4))
    if not m.any():            # everything was thinner than the clean-up: keep the raw pixels
        return raw
    cleaned = cv2.resize(m, (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
    # "near": within the erosion (2 px) + opening (2 px) radii of the blob, plus margin, at the
    # working scale (dilating there keeps the kernel small for large photos)
    near_small = cv2.dilate(m, _ellipse(13))
    near = cv2.resize(near_small, (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
    return cleaned | (raw & near)


def frame_box(mask: np.ndarray, fill: float) -> Optional[tuple]:
    """Square crop ``(x0, y0, side)`` (ints, photo pixels) framing the mask's bounding box.

    The square is centred on the bounding box and its side is ``max(box_w, box_h) / fill``,
    rounded; when both centring sums ``x0 + x1`` and ``y0 + y1`` have the same parity the side
    is rounded up to that parity, so that the crop is exactly centred and mirrors/rotations of
    the photo give mirrored/rotated crops. Returns None for an empty mask.
    """
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    if m.ndim != 2 or not m.any():
        return None
    x0, y0, bw, bh = cv2.boundingRect(m)        # bounding box of the non-zero pixels
    x1, y1 = x0 + bw, y0 + bh
    side = max(1, int(round(max(x1 - x0, y1 - y0) / float(fill))))
    if (x0 + x1) % 2 == (y0 + y1) % 2 and side % 2 != (x0 + x1) % 2:
        side += 1
    left = int(np.floor((x0 + x1 - side) / 2.0))
    top = int(np.floor((y0 + y1 - side) / 2.0))
    return (left, top, side)


def find_object(rgb: np.ndarray, framing: Framing = DEFAULT_FRAMING) -> tuple:
    """Find the object and its training-style frame: ``(mask (H, W) bool, box or None)``.

    Two passes make the result independent of how much white surrounds the object: the first
    finds the object with the clean-up scaled to the whole photo; the second repeats the
    clean-up on that first frame (kernels scaled to the object's frame, as in the authors'
    framed product photos) and frames the object again. Foreground outside the first frame is
    dropped from the returned mask.
    """
    m1 = find_foreground(rgb, framing)
    box1 = frame_box(m1, framing.fill)
    if box1 is None:
        return m1, None
    x0, y0, side = box1
    h, w = rgb.shape[:2]
    mc = find_foreground(crop_square(rgb, box1), framing)
    mask = np.zeros((h, w), dtype=bool)
    sx0, sy0, sx1, sy1 = max(0, x0), max(0, y0), min(w, x0 + side), min(h, y0 + side)
    mask[sy0:sy1, sx0:sx1] = mc[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0]
    box = frame_box(mask, framing.fill)
    if box is None:
        return m1, box1
    return mask, box


def crop_square(rgb: np.ndarray, box: tuple, fill_value: int = 255) -> np.ndarray:
    """Crop ``box = (x0, y0, side)`` from ``rgb``; outside the photo is ``fill_value`` (white)."""
    x0, y0, side = (int(v) for v in box)
    h, w = rgb.shape[:2]
    out = np.full((side, side, rgb.shape[2]), fill_value, dtype=rgb.dtype)
    sx0, sy0 = max(0, x0), max(0, y0)
    sx1, sy1 = min(w, x0 + side), min(h, y0 + side)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = rgb[sy0:sy1, sx0:sx1]
    return out


def _resize(a: np.ndarray, size: int) -> np.ndarray:
    if a.shape[0] == size and a.shape[1] == size:
        return a
    interp = cv2.INTER_AREA if a.shape[0] > size else cv2.INTER_LINEAR
    return cv2.resize(a, (size, size), interpolation=interp)


# ----------------------------------------------------------------------------- predictor

class Predictor:
    """Thickness grids from photos with a trained geometry-module checkpoint.

    Parameters
    ----------
    checkpoint : str or GeometryModel
        Path of a checkpoint written by ``train_geometry.model.save_checkpoint`` (or a model).
    device : str
        ``"cpu"``, ``"cuda"``, ``"cuda:1"``, ... or ``"auto"`` (CUDA when available).
    tta : bool
        Test-time augmentation over the 8 flips/rotations (``False``: identity only).
    reduce : {"median", "mean"}
        How the 8 aligned predictions are combined.
    batch_size : int
        Images per forward pass (each becomes 8 model inputs with TTA).
    framing : Framing or dict, optional
        Overrides the framing stored in the checkpoint (``extra["framing"]``).
    mask_output : bool
        Zero the cells that the object's cleaned foreground does not touch (authors' behaviour).
    amp : bool
        bfloat16 autocast on CUDA (faster; off by default).
    """

    def __init__(self, checkpoint, device: str = "cpu", tta: bool = True, reduce: str = "median",
                 batch_size: int = 16, framing=None, mask_output: bool = True, amp: bool = False):
        import torch

        from train_geometry.model import GeometryModel, load_checkpoint, resolve_device

        check_reduce(reduce)
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size!r}")
        self.device = resolve_device(device)
        extra = {}
        if isinstance(checkpoint, GeometryModel):
            model = checkpoint
        else:
            model, _, extra = load_checkpoint(checkpoint, map_location="cpu")
        self.model = model.to(self.device).eval()
        if self.device.type == "cuda":          # as in training: NHWC convolutions are faster
            self.model = self.model.to(memory_format=torch.channels_last)
        self.config = model.config
        if framing is None:
            # the trainer may record the data's framing as extra["framing"] = {"fill": ...}
            stored = extra.get("framing") if isinstance(extra, dict) else None
            framing = Framing.from_dict(stored) if stored else DEFAULT_FRAMING
        elif isinstance(framing, dict):
            framing = Framing.from_dict(framing)
        self.framing = framing
        self.tta = bool(tta)
        self.reduce = reduce
        self.batch_size = int(batch_size)
        self.mask_output = bool(mask_output)
        self.amp = bool(amp) and self.device.type == "cuda"
        self._mean = torch.tensor(self.config.mean, dtype=torch.float32,
                                  device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor(self.config.std, dtype=torch.float32,
                                 device=self.device).view(1, 3, 1, 1)

    @property
    def grid_size(self) -> int:
        return int(self.config.grid)

    @property
    def input_size(self) -> int:
        return int(self.config.input_size)

    # -- preprocessing --------------------------------------------------------------------
    def prepare(self, image) -> dict:
        """Load, find, frame and resize one image; returns a dict used by :meth:`predict`.

        Raises ``ValueError`` for an unreadable image or a photo smaller than the grid (fewer
        pixels a side than grid cells: nothing to predict); logs a warning when the object
        found spans fewer pixels than the grid has cells.
        """
        photo, source = load_image(image)
        g = self.grid_size
        if min(photo.shape[:2]) < g:
            raise ValueError(f"{source or 'image'}: photo is {photo.shape[1]}x{photo.shape[0]} "
                             f"px, too small for the {g}x{g} grid (at least {g} px a side)")
        rgb = (whiten_background(photo, self.framing.threshold) if self.framing.background
               else photo)
        if rgb is not photo:
            log.info("%s: non-white background turned white", source or "image")
        mask, box = find_object(rgb, self.framing)
        found = box is not None
        if not found:
            h, w = rgb.shape[:2]
            side = max(h, w)
            box = ((w - side) // 2, (h - side) // 2, side)
            log.warning("%s: no foreground found; framing the whole image", source or "image")
        elif box[2] < g:
            log.warning("%s: the object's frame is only %d px for a %dx%d grid: the "
                            "prediction is an upsampled guess", source or "image", box[2], g, g)
        crop = _resize(crop_square(rgb, box), self.input_size)
        cmask = crop_square(mask[..., None].astype(np.float32), box, fill_value=0)[..., 0]
        coarse = cv2.resize(cmask, (g, g), interpolation=cv2.INTER_AREA) > 0.001
        return {"rgb": rgb, "source": source, "mask": mask, "box": box, "found": found,
                "crop": crop, "coarse": coarse}

    def _forward(self, crops: np.ndarray) -> np.ndarray:
        import torch

        x = torch.from_numpy(crops).to(self.device).permute(0, 3, 1, 2).float().div_(255.0)
        x = (x - self._mean) / self._std
        if self.device.type == "cuda":
            x = x.contiguous(memory_format=torch.channels_last)
        transforms = range(N_TRANSFORMS) if self.tta else [0]
        with torch.inference_mode():
            if self.amp:
                with torch.autocast("cuda", dtype=torch.bfloat16):
                    y = tta_predict(self.model, x, self.reduce, transforms)
            else:
                y = tta_predict(self.model, x, self.reduce, transforms)
        return y.float().cpu().numpy()

    # -- public -----------------------------------------------------------------------------
    def predict(self, images, dims=None, return_errors: bool = False) -> list:
        """Predict a list of images (paths, PIL images or arrays).

        Parameters
        ----------
        images : sequence
        dims : (3,) or sequence of (3,) or None
            The objects' ``(L, W, H)`` (one for all images, or one per image); enables
            ``features`` and ``vector``.
        return_errors : bool
            An image that cannot be used (unreadable, too small, over PIL's pixel limit) raises
            its ``ValueError`` (default); with True the error takes the image's place in the
            result and the other images are predicted (as ``asyncio.gather``'s
            ``return_exceptions``).

        Returns
        -------
        list of Prediction (or ValueError, with ``return_errors``), one per image, in order
        """
        if isinstance(images, (str, os.PathLike)) or isinstance(images, np.ndarray) \
                or type(images).__module__.startswith("PIL"):
            images = [images]
        images = list(images)
        per_dims = self._per_image_dims(dims, len(images))
        out = []
        for i in range(0, len(images), self.batch_size):
            chunk = [self._prepare_or_error(im, return_errors)
                     for im in images[i:i + self.batch_size]]
            good = [c for c in chunk if isinstance(c, dict)]
            grids = iter(self._forward(np.stack([c["crop"] for c in good])) if good else ())
            for j, c in enumerate(chunk):
                out.append(self._result(c, next(grids), per_dims[i + j])
                           if isinstance(c, dict) else c)
        return out

    def _prepare_or_error(self, image, return_errors: bool):
        try:
            return self.prepare(image)
        except ValueError as exc:
            if not return_errors:
                raise
            return exc

    def __call__(self, image, dims=None) -> Prediction:
        """Predict one image; see :meth:`predict`."""
        return self.predict([image], dims=None if dims is None else [dims])[0]

    @staticmethod
    def _per_image_dims(dims, n):
        if dims is None:
            return [None] * n
        arr = np.asarray(dims, dtype=np.float64)
        if arr.shape == (3,):
            return [arr] * n
        if arr.shape == (n, 3):
            return list(arr)
        raise ValueError(f"dims: expected (3,) or ({n}, 3), got {arr.shape}")

    def _result(self, c: dict, g: np.ndarray, dims) -> Prediction:
        g = np.maximum(g.astype(np.float32), 0.0)
        if self.mask_output:
            g = g * c["coarse"]
        x0, y0, side = c["box"]
        h, w = c["rgb"].shape[:2]
        scale = side / float(w)
        rect = fit_rect(g)
        features = vector = None
        if dims is not None:
            features = geometric_features(g, dims)
            vector = image2mass_vector(g, dims)
        return Prediction(
            grid=(g * np.float32(scale)).astype(np.float32), grid_framed=g, mask=c["mask"],
            grid_mask=g > FOREGROUND_THRESHOLD, box=(int(x0), int(y0), int(side)),
            scale=float(scale), found=c["found"], rect=rect, features=features, vector=vector,
            image_size=(int(h), int(w)), source=c["source"])


# ----------------------------------------------------------------------------- overlay

def render_overlay(image, prediction: Prediction, alpha: float = 0.55) -> np.ndarray:
    """Draw the predicted thickness and the fitted rectangle on the photo.

    Foreground cells are coloured by ``grid_framed`` (viridis, 0 .. the grid's max) and blended
    onto the photo with ``alpha``; the fitted rectangle is drawn in red, the crop square in grey.

    Returns
    -------
    (H, W, 3) uint8 RGB
    """
    rgb, _ = load_image(image)
    out = rgb.copy()
    h, w = rgb.shape[:2]
    x0, y0, side = prediction.box
    g = prediction.grid_framed
    vmax = float(g.max()) if g.max() > 0 else 1.0
    colours = cv2.applyColorMap(np.clip(g / vmax * 255, 0, 255).astype(np.uint8),
                                cv2.COLORMAP_VIRIDIS)[..., ::-1]
    big = cv2.resize(colours, (side, side), interpolation=cv2.INTER_NEAREST)
    sel = cv2.resize(prediction.grid_mask.astype(np.uint8), (side, side),
                     interpolation=cv2.INTER_NEAREST).astype(bool)
    sx0, sy0, sx1, sy1 = max(0, x0), max(0, y0), min(w, x0 + side), min(h, y0 + side)
    if sx1 > sx0 and sy1 > sy0:
        region = out[sy0:sy1, sx0:sx1].astype(np.float32)
        c = big[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0].astype(np.float32)
        s = sel[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0][..., None]
        out[sy0:sy1, sx0:sx1] = np.where(s, (1 - alpha) * region + alpha * c, region).astype(np.uint8)
    lw = max(1, int(round(max(h, w) / 300)))
    cv2.rectangle(out, (x0, y0), (x0 + side - 1, y0 + side - 1), (160, 160, 160), lw)
    corners = prediction.rect_corners_px()
    if corners is not None:
        cv2.polylines(out, [np.rint(corners).astype(np.int32).reshape(-1, 1, 2)], True,
                      (255, 0, 0), lw + 1)
    label = f"max thickness {float(prediction.grid.max()):.3f} photo widths"
    cv2.putText(out, label, (5, max(12, int(14 * lw))), cv2.FONT_HERSHEY_SIMPLEX, 0.4 * lw,
                (0, 0, 0), lw, cv2.LINE_AA)
    return out
