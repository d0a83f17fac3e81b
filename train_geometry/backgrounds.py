"""Train-time background replacement: the object over random colours, gradients or noise.

The shards' views are rendered on one background (white by default), so a network trained
on them can learn "white = background" and miss white or pale objects (docs/train.md,
item 4). :func:`composite` puts the rendered object over another background with its stored
coverage (``mask.png``, the renderer's anti-aliased alpha); :func:`random_background` draws
one from an explicit ``np.random.Generator``. ``AugmentConfig.background`` (train-geometry fit
``--aug-background P``) applies them to a share ``P`` of the training samples.

How the pieces fit (all arrays uint8 unless said otherwise):

1. :func:`over_white` re-expresses a render over its recorded background colour ``B`` (or a
   transparent render, ``B`` None) as the object over white: ``rgb + (1 - a) (255 - B)``.
2. The loader warps that image and the alpha together (white / 0 outside the source frame,
   :func:`train_geometry.data.warp_pair` with a 4-channel image), so
   ``rgb = a obj + (1 - a) 255`` holds everywhere in the warped frame too (the warp is
   linear).
3. :func:`composite` replaces the white: ``rgb + (1 - a) (bg - 255)`` = ``a obj + (1 - a) bg``.
"""

from __future__ import annotations

from typing import Optional, Sequence

import cv2
import numpy as np

__all__ = ["BACKGROUND_KINDS", "random_background", "over_white", "composite"]

#: kinds :func:`random_background` draws from, with equal probability
BACKGROUND_KINDS = ("flat", "gradient", "noise")


def _colour(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(0.0, 255.0, size=3)


def random_background(rng: np.random.Generator, size: int) -> np.ndarray:
    """A random ``(size, size, 3)`` uint8 background.

    One of :data:`BACKGROUND_KINDS`, equally likely: ``flat`` (one colour uniform in the RGB
    cube, so white, pale, dark and saturated backgrounds all occur), ``gradient`` (a linear
    ramp between two such colours along a random direction) or ``noise`` (a smooth random
    field: a 2-8 cells square grid of random colours upsampled bicubically, mixed with
    a random base colour).

    Parameters
    ----------
    rng : np.random.Generator
    size : int
        Side in pixels.

    Returns
    -------
    (size, size, 3) uint8
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    size = int(size)
    if size < 1:
        raise ValueError(f"background size must be >= 1, got {size}")
    kind = BACKGROUND_KINDS[int(rng.integers(len(BACKGROUND_KINDS)))]
    if kind == "flat":
        out = np.broadcast_to(_colour(rng), (size, size, 3))
    elif kind == "gradient":
        c0, c1 = _colour(rng), _colour(rng)
        angle = rng.uniform(0.0, 2.0 * np.pi)
        u = (np.arange(size) + 0.5) / size - 0.5
        t = np.cos(angle) * u[None, :] + np.sin(angle) * u[:, None]
        t = (t - t.min()) / max(float(t.max() - t.min()), 1e-9)
        out = c0 + t[:, :, None] * (c1 - c0)
    else:
        cells = int(rng.integers(2, 9))
        field = rng.uniform(0.0, 255.0, size=(cells, cells, 3)).astype(np.float32)
        field = cv2.resize(field, (size, size), interpolation=cv2.INTER_CUBIC)
        mix = rng.uniform(0.2, 1.0)
        out = (1.0 - mix) * _colour(rng) + mix * field
    return np.clip(np.asarray(out) + 0.5, 0, 255).astype(np.uint8)


def _alpha(mask: np.ndarray, shape: Sequence[int]) -> np.ndarray:
    m = np.asarray(mask)
    if m.dtype != np.uint8 or m.shape != tuple(shape[:2]):
        raise ValueError(f"mask must be uint8 {tuple(shape[:2])}, got {m.dtype} {m.shape}")
    return m.astype(np.float32)[:, :, None] / 255.0


def over_white(rgb: np.ndarray, mask: np.ndarray,
               background: Optional[Sequence[float]]) -> np.ndarray:
    """A render over its background colour, re-expressed as the same object over white.

    Parameters
    ----------
    rgb : (H, W, 3) uint8
        The rendered view.
    mask : (H, W) uint8
        Its coverage (0 background, 255 object, anti-aliased in between).
    background : (3,) floats in [0, 1] or None
        The background colour the view was rendered on (``json["scene"]["background"]``);
        None: a transparent render (``rgb`` is the un-premultiplied object colour).

    Returns
    -------
    (H, W, 3) uint8 ``a obj + (1 - a) 255``; ``rgb`` itself when ``background`` is white.
    """
    a = _alpha(mask, rgb.shape)
    if background is None:
        out = a * rgb.astype(np.float32) + (1.0 - a) * 255.0
    else:
        b = np.asarray(background, dtype=np.float32).reshape(3) * 255.0
        if np.all(b >= 254.5):
            return rgb
        out = rgb.astype(np.float32) + (1.0 - a) * (255.0 - b)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def composite(rgb: np.ndarray, mask: np.ndarray, background: np.ndarray) -> np.ndarray:
    """The object of a view over white put over ``background`` instead.

    Parameters
    ----------
    rgb : (H, W, 3) uint8
        ``a obj + (1 - a) 255`` (a render on white, or :func:`over_white`'s output).
    mask : (H, W) uint8
        Coverage ``a`` (x 255).
    background : (H, W, 3) uint8

    Returns
    -------
    (H, W, 3) uint8 ``a obj + (1 - a) background``: exact where the coverage is 0 or 255.
    """
    a = _alpha(mask, rgb.shape)
    if background.shape != rgb.shape or background.dtype != np.uint8:
        raise ValueError(f"background must be uint8 {rgb.shape}, got {background.dtype} "
                         f"{background.shape}")
    out = rgb.astype(np.float32) + (1.0 - a) * (background.astype(np.float32) - 255.0)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)
