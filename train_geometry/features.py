"""Geometric features of a thickness grid (the inputs of image2mass's volume and density towers).

Two verbs:

* :func:`geometric_features` -- the paper's 14 features with clean, documented units.
* :func:`image2mass_vector` -- the 35-value auxiliary vector in the exact order (and with the
  unit quirks) of the authors' released code, so that our masks can be fed to their model.

Conventions (shared by everything in this module)
-------------------------------------------------
Grid
    ``mask`` is a ``(G, G)`` array of thickness in **image-width units** (1 = the full width of
    the image the grid covers; a sphere that just fills the frame has a maximum of 1).
    ``mask[r, c]`` is the cell in row ``r`` (downwards) and column ``c`` (rightwards).
Foreground
    A cell is foreground when its thickness is ``> 1/32`` image widths
    (:data:`FOREGROUND_THRESHOLD`), the threshold of the authors' code.
Cell coordinates
    Lengths are measured in **grid cells**: ``x`` along the columns (rightwards), ``y`` along the
    rows (downwards), origin at the top-left *corner* of the grid, so cell ``(r, c)`` covers
    ``[c, c + 1] x [r, r + 1]`` and its centre is ``(c + 0.5, r + 0.5)``. A thickness ``t`` in
    image widths is ``t * G`` cells, so depth and lengths share one unit and ratios are unit-free.
Rectangle
    ``cv2.minAreaRect`` over the four *corners* of every foreground cell (not the cell centres), so
    a face-on box that covers ``a x b`` cells gives an ``a x b`` rectangle and o1 = o2 = 1.
Angle
    OpenCV's own ``minAreaRect`` angle convention changed between versions (``[-90, 0)`` up to
    4.5.0, ``(0, 90]`` from 4.5.1; the installed 5.1 returns ``[-90, 0)`` again). We do not use it:
    the rectangle is rebuilt from ``cv2.boxPoints`` and normalised so that ``length >= width`` and
    ``angle`` is the direction of the **long side**, in degrees in ``(-90, 90]``, measured from the
    +x axis (columns, rightwards) towards +y (rows, downwards) -- i.e. clockwise as seen on screen.
    0 = long side horizontal, 90 = long side vertical, 30 = long side descending to the right.
    For a square (``length == width`` to 1e-6 relative) the angle is folded into ``(-45, 45]``.
    An empty mask has angle 0.
Depth
    ``depth`` is the maximum thickness in cells: the extent of the box along the viewing
    direction. It is not matched to any particular one of the user's dimensions.
Dimensions
    ``dims = (L, W, H)`` in any length unit (inches in the authors' data) enter only the two volume
    estimates: ``volume_3d = o1 * L * W * H`` (order-free) and ``volume_2d = o2 * d1 * d2`` where
    ``d1 >= d2 >= d3`` are the sorted dims (the paper writes ``o2 * L * W``; sorting makes the
    result independent of the order the user lists them in, and pairs the image rectangle with the
    largest face, as in a product photo). The rectangle sides are never matched to the dims.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Tuple

import cv2
import numpy as np

__all__ = [
    "FOREGROUND_THRESHOLD",
    "FEATURE_KEYS",
    "IMAGE2MASS_VECTOR_NAMES",
    "Rect",
    "normalise_rect",
    "fit_rect",
    "geometric_features",
    "image2mass_vector",
]

#: Foreground threshold on thickness, in image-width units (the authors' 1/32).
FOREGROUND_THRESHOLD = 1.0 / 32.0

#: Keys of :func:`geometric_features`, in the paper's order.
FEATURE_KEYS = (
    "length", "width", "depth", "center_x", "center_y", "angle", "mask_sum", "nonzero",
    "rect_area", "box_volume", "o1", "o2", "volume_3d", "volume_2d",
)

#: Names of the 35 entries of :func:`image2mass_vector`, in order.
IMAGE2MASS_VECTOR_NAMES = (
    "dims_product",                         # 0   L*W*H
    "dim_0", "dim_1", "dim_2",              # 1-3 dims as given
    "rect_w", "rect_h",                     # 4-5 rect sides, 32-grid cells (legacy OpenCV order)
    "max_x32",                              # 6   max thickness * 32
    "rect_cx", "rect_cy",                   # 7-8 rect centre, 32-grid cell-centre coordinates
    "rect_angle",                           # 9   legacy OpenCV angle, degrees in [-90, 0)
    "sum_x32",                              # 10  sum of the 19x19 mask * 32
    "count",                                # 11  cells of the 19x19 mask > 1/32
    "rect_area",                            # 12  rect_w * rect_h
    "box_volume",                           # 13  rect_w * rect_h * max_x32
    "o1",                                   # 14  sum(mask19) / box_volume (mixed units)
    "o2",                                   # 15  count / rect_area (mixed units)
    "volume_3d",                            # 16  dims_product * o1
    "volume_2d",                            # 17  dims_product * o2 (sic: all three dims)
    "dims_product_sqrt_o1",                 # 18  dims_product * sqrt(o1)
    "dims_product_sqrt_o2",                 # 19  dims_product * sqrt(o2)
    "o1_squared", "o2_squared",             # 20-21
    "sorted_0", "sorted_1", "sorted_2",     # 22-24 dims sorted descending
    "sorted_0_sq", "sorted_1_sq", "sorted_2_sq",    # 25-27
    "sorted_01", "sorted_02", "sorted_12",  # 28-30 pairwise products
    "sorted_1_over_0", "sorted_2_over_0",   # 31-32 ratios (0 when sorted_0 == 0)
    "rect_h_over_w", "max_x32_over_w",      # 33-34 (0 when rect_w == 0)
)

_SQUARE_RTOL = 1e-6


@dataclass(frozen=True)
class Rect:
    """A rotated rectangle in grid-cell coordinates, normalised (see the module docstring).

    Attributes
    ----------
    center : (2,) tuple of float
        ``(x, y)`` in cells, origin at the top-left corner of the grid.
    length, width : float
        Side lengths in cells, ``length >= width``.
    angle : float
        Direction of the long side in degrees, ``(-90, 90]``, from +x towards +y (clockwise on
        screen); ``(-45, 45]`` for squares.
    """

    center: tuple
    length: float
    width: float
    angle: float

    @property
    def area(self) -> float:
        return self.length * self.width

    def corners(self) -> np.ndarray:
        """Return the four corners, ``(4, 2)`` float64 ``(x, y)``, in order around the rectangle."""
        a = math.radians(self.angle)
        u = np.array([math.cos(a), math.sin(a)]) * (self.length / 2.0)
        v = np.array([-math.sin(a), math.cos(a)]) * (self.width / 2.0)
        c = np.asarray(self.center, dtype=np.float64)
        return np.stack([c - u - v, c + u - v, c + u + v, c - u + v])

    def to_opencv_legacy(self):
        """Return ``((cx, cy), (w, h), theta)`` in the OpenCV <= 4.5.0 convention.

        ``theta`` in ``[-90, 0)`` is the direction of side ``w`` from +x towards +y, the
        convention of the OpenCV the authors trained with (and of the installed 5.1).
        """
        phi, length, width = self.angle, self.length, self.width
        if phi >= 90.0 - 1e-9:
            theta, w, h = -90.0, length, width
        elif phi < 0.0:
            theta, w, h = phi, length, width
        else:
            theta, w, h = phi - 90.0, width, length
        return (tuple(self.center), (w, h), theta)


def _fold(angle: float, period: float) -> float:
    """Fold ``angle`` into ``(-period / 2, period / 2]``."""
    half = period / 2.0
    a = (angle + half) % period - half      # [-half, half)
    if a <= -half + 1e-7:
        a += period
    return float(a)


def normalise_rect(cv_rect) -> Rect:
    """Normalise an OpenCV ``RotatedRect`` tuple ``((cx, cy), (w, h), angle)`` to a :class:`Rect`.

    Works for any OpenCV version: the sides are read from ``cv2.boxPoints`` rather than from the
    version-dependent angle. Equivalent representations (``(h, w, angle + 90)``, ...) give the
    same :class:`Rect`.
    """
    (cx, cy), (w, h), ang = cv_rect
    pts = cv2.boxPoints(((float(cx), float(cy)), (float(w), float(h)), float(ang))).astype(np.float64)
    e1 = pts[1] - pts[0]
    e2 = pts[2] - pts[1]
    l1, l2 = float(np.hypot(*e1)), float(np.hypot(*e2))
    long_vec, length, width = (e1, l1, l2) if l1 >= l2 else (e2, l2, l1)
    if length <= 0.0:
        return Rect(center=(float(cx), float(cy)), length=0.0, width=0.0, angle=0.0)
    angle = math.degrees(math.atan2(long_vec[1], long_vec[0]))
    if length - width <= _SQUARE_RTOL * length:
        angle = _fold(angle, 90.0)
    else:
        angle = _fold(angle, 180.0)
    return Rect(center=(float(cx), float(cy)), length=length, width=width, angle=angle)


def _check_mask(mask) -> np.ndarray:
    m = np.asarray(mask, dtype=np.float64)
    if m.ndim != 2 or m.shape[0] != m.shape[1] or m.shape[0] < 1:
        raise ValueError(f"mask: expected a square (G, G) thickness grid, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("mask: contains NaN or infinite values")
    return m


def _check_dims(dims):
    if dims is None:
        return None
    d = np.asarray(dims, dtype=np.float64).reshape(-1)
    if d.shape != (3,):
        raise ValueError(f"dims: expected three values (L, W, H), got {np.asarray(dims).shape}")
    if not np.all(np.isfinite(d)) or np.any(d < 0):
        raise ValueError(f"dims: must be finite and non-negative, got {d.tolist()}")
    return d


def fit_rect(mask, threshold: float = FOREGROUND_THRESHOLD):
    """Fit the minimum-area rectangle to the corners of the foreground cells.

    Parameters
    ----------
    mask : (G, G) float
        Thickness in image-width units.
    threshold : float
        Foreground threshold in image-width units (``> threshold`` is foreground).

    Returns
    -------
    Rect or None
        In grid-cell coordinates; ``None`` when there is no foreground cell.
    """
    m = _check_mask(mask)
    rows, cols = np.nonzero(m > threshold)
    if rows.size == 0:
        return None
    corners = np.concatenate([
        np.stack([cols + dx, rows + dy], axis=1) for dx in (0, 1) for dy in (0, 1)
    ]).astype(np.float32)
    corners = np.unique(corners, axis=0)
    return normalise_rect(cv2.minAreaRect(corners))


def geometric_features(mask, dims=None, threshold: float = FOREGROUND_THRESHOLD) -> dict:
    """The paper's 14 geometric features of a thickness grid.

    Parameters
    ----------
    mask : (G, G) float
        Thickness in image-width units (e.g. ``Prediction.grid_framed`` or a ``thick19.npy``).
    dims : (3,) float or None
        The object's dimensions ``(L, W, H)`` in any length unit; ``None`` gives NaN volumes.
    threshold : float
        Foreground threshold in image-width units, default 1/32.

    Returns
    -------
    dict
        Floats under :data:`FEATURE_KEYS`:

        ``length``, ``width``
            sides of the fitted rectangle in cells, ``length >= width``;
        ``depth``
            maximum thickness in cells (``max(mask) * G``);
        ``center_x``, ``center_y``
            rectangle centre in cells from the grid's top-left corner (``G / 2`` when empty);
        ``angle``
            long-side direction, degrees in ``(-90, 90]``, clockwise on screen;
        ``mask_sum``
            sum of the foreground thickness in cells, i.e. the occupied volume in cells^3;
        ``nonzero``
            number of foreground cells (cells^2);
        ``rect_area``
            ``length * width`` (cells^2);
        ``box_volume``
            ``rect_area * depth`` (cells^3);
        ``o1``
            ``mask_sum / box_volume``: the share of the box's voxels the object occupies
            (1 for a face-on box, pi/6 for a sphere); 0 when the box is empty;
        ``o2``
            ``nonzero / rect_area``: the share of the rectangle's cells that are foreground;
        ``volume_3d``
            ``o1 * L * W * H`` in dims units^3;
        ``volume_2d``
            ``o2 * d1 * d2`` with ``d1 >= d2`` the two largest dims, in dims units^2.
    """
    m = _check_mask(mask)
    d = _check_dims(dims)
    g = m.shape[0]
    fg = m > threshold
    rect = fit_rect(m, threshold)
    if rect is None:
        length = width = 0.0
        cx = cy = g / 2.0
        angle = 0.0
    else:
        length, width, angle = rect.length, rect.width, rect.angle
        cx, cy = rect.center
    depth = float(m.max()) * g if fg.any() else 0.0
    mask_sum = float(m[fg].sum()) * g
    nonzero = float(fg.sum())
    rect_area = length * width
    box_volume = rect_area * depth
    o1 = mask_sum / box_volume if box_volume > 0 else 0.0
    o2 = nonzero / rect_area if rect_area > 0 else 0.0
    if d is None:
        volume_3d = volume_2d = float("nan")
    else:
        s = np.sort(d)[::-1]
        volume_3d = o1 * float(np.prod(d))
        volume_2d = o2 * float(s[0] * s[1])
    return {
        "length": float(length), "width": float(width), "depth": float(depth),
        "center_x": float(cx), "center_y": float(cy), "angle": float(angle),
        "mask_sum": mask_sum, "nonzero": nonzero, "rect_area": float(rect_area),
        "box_volume": float(box_volume), "o1": float(o1), "o2": float(o2),
        "volume_3d": float(volume_3d), "volume_2d": float(volume_2d),
    }


def legacy_rect(fit_mask):
    """The authors' rectangle: ``minAreaRect`` over cell *centres* of cells ``> 0.001``.

    Points are ``(column, row)`` cell indices; fewer than 3 points give ``(16, 16), (0, 0), 0``
    (their fallback). Returns ``(cx, cy, w, h, theta)`` in the legacy OpenCV convention
    (:meth:`Rect.to_opencv_legacy`), whatever OpenCV is installed.
    """
    m = _check_mask(fit_mask)
    rows, cols = np.nonzero(m > 0.001)
    if rows.size < 3:
        return (16.0, 16.0, 0.0, 0.0, 0.0)
    pts = np.stack([cols, rows], axis=1).astype(np.float32)
    (cx, cy), (w, h), theta = normalise_rect(cv2.minAreaRect(pts)).to_opencv_legacy()
    return (float(cx), float(cy), float(w), float(h), float(theta))


def _authors_masks(m: np.ndarray, fit_mask) -> Tuple[np.ndarray, np.ndarray]:
    """(the 19x19 mask, the 32x32 mask the rectangle is fitted on), see
    :func:`image2mass_vector`."""
    m19 = m if m.shape[0] == 19 else cv2.resize(m, (19, 19), interpolation=cv2.INTER_AREA)
    if fit_mask is not None:
        return m19, _check_mask(fit_mask)
    interp = cv2.INTER_AREA if m.shape[0] > 32 else cv2.INTER_LINEAR
    return m19, (m if m.shape[0] == 32 else cv2.resize(m, (32, 32), interpolation=interp))


def image2mass_vector(mask, dims, fit_mask=None) -> np.ndarray:
    """The 35-value auxiliary input of the authors' shape-aware model, in their order.

    Reproduces ``prepare_features`` of the authors' released code (tstandley/image2mass,
    ``features.py`` + ``model_wrapper.get_mask_and_rect``), including its quirks, which this
    function keeps on purpose (use :func:`geometric_features` for clean units):

    * the rectangle is fitted on a 32x32 mask (``fit_mask``), to cell **centres** of cells
      ``> 0.001``, so a box covering ``k`` cells gives a side of ``k - 1``; sides and centre are
      in 32-grid cell-index units, the angle in the legacy OpenCV convention ``[-90, 0)``;
    * ``max_x32`` and ``sum_x32`` multiply the 19x19 mask by 32 (not 19);
    * ``o1 = sum(mask19) / (w * h * max * 32)`` mixes image-width units with 32-grid cells and
      ``o2 = count19 / (w * h)`` mixes 19-grid counts with 32-grid areas;
    * "volume_2d" is ``L * W * H * o2`` (all three dims), unlike the paper's ``o2 * L * W``.

    Divisions the authors leave unguarded (``sorted_0``, ``rect_w``) return 0 when the
    denominator is 0; o1 and o2 are guarded as in their code.

    Parameters
    ----------
    mask : (19, 19) float
        Thickness in image-width units; another square size is area-resampled to 19x19 with
        ``cv2.INTER_AREA`` (the authors' own 32 -> 19 step).
    dims : (3,) float
        ``(L, W, H)``; the authors' model was trained with inches.
    fit_mask : (32, 32) float, optional
        The mask the rectangle is fitted on; the authors use their 32x32 prediction. When None,
        ``mask`` is resampled to 32x32 (``INTER_AREA`` when larger, ``INTER_LINEAR`` when
        smaller), an approximation of their pipeline for models that predict 19x19 directly.

    Returns
    -------
    (35,) float64
        Entries named in :data:`IMAGE2MASS_VECTOR_NAMES`.
    """
    m = _check_mask(mask)
    d = _check_dims(dims)
    if d is None:
        raise ValueError("dims: image2mass_vector needs the object's dimensions (L, W, H)")
    m19, f32 = _authors_masks(m, fit_mask)
    rx, ry, rw, rh, rtheta = legacy_rect(f32)

    s = np.sort(d)[::-1]
    est = (rw, rh, float(m19.max()) * 32.0)
    est_volume = est[0] * est[1] * est[2]
    object_volume = float(m19.sum())
    count = float(np.sum(m19 > FOREGROUND_THRESHOLD))
    dims_v = float(np.prod(d))
    o1 = object_volume / est_volume if est_volume != 0 else 0.0
    o2 = count / (rw * rh) if rw * rh != 0 else 0.0

    def ratio(a, b):
        return a / b if b != 0 else 0.0

    vec = [
        dims_v,
        d[0], d[1], d[2],
        est[0], est[1], est[2],
        rx, ry, rtheta,
        object_volume * 32.0,
        count,
        est[0] * est[1],
        est_volume,
        o1,
        o2,
        dims_v * o1,
        dims_v * o2,
        dims_v * o1 ** 0.5,
        dims_v * o2 ** 0.5,
        o1 ** 2,
        o2 ** 2,
        s[0], s[1], s[2],
        s[0] ** 2, s[1] ** 2, s[2] ** 2,
        s[0] * s[1], s[0] * s[2], s[1] * s[2],
        ratio(s[1], s[0]), ratio(s[2], s[0]),
        ratio(est[1], est[0]), ratio(est[2], est[0]),
    ]
    out = np.asarray(vec, dtype=np.float64)
    assert out.shape == (35,)
    return out
