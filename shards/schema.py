"""The sample schema: keys, per-sample fields, encoding, decoding and validation.

A sample is a flat dict (webdataset convention): ``__key__`` plus one entry per file
extension. Every shard written by ``thickgen generate`` holds samples with these fields:

==================  ===========================================================
field               content
==================  ===========================================================
``__key__``         ``{category}_{model}_{view:03d}`` (sanitised; no dots)
``rgb.png``         (H, W, 3) uint8 RGB view (or ``rgb.jpg``)
``thick.npy``       (T, T) float16 thickness in image-width units (1 = full
                    image width at the object's centre depth)
``thick{G}.npy``    (G, G) float32 exact area average of the float32 thickness
                    onto the G x G target grid (T is a multiple of G), e.g.
                    ``thick19.npy``: a stored summary, checked against
                    ``thick.npy`` by :func:`validate_sample`; the training
                    target is recomputed from ``thick.npy`` (docs/train.md)
``mask.png``        (H, W) uint8 coverage of the RGB view (0..255)
``json``            metadata (UTF-8 JSON, sorted keys; see ``thickgen.sample``)
==================  ===========================================================

This module has no dependency on the renderers or on torch (the area average is
:func:`shards.grid.area_average`).
"""

from __future__ import annotations

import io
import json
import re
from typing import Any, Dict, List, Mapping, Optional

import numpy as np

from .grid import area_average

__all__ = [
    "SCHEMA_VERSION", "RGB_FIELDS", "THICK_FIELD", "MASK_FIELD", "JSON_FIELD",
    "SchemaError", "sanitize", "make_key", "grid_field", "grid_of_field",
    "encode_png", "encode_jpeg", "encode_npy", "encode_json", "decode_npy", "decode_image",
    "decode_sample", "validate_sample", "sample_fields",
]

SCHEMA_VERSION = 1
RGB_FIELDS = ("rgb.png", "rgb.jpg")
THICK_FIELD = "thick.npy"
MASK_FIELD = "mask.png"
JSON_FIELD = "json"

_UNSAFE = re.compile(r"[^A-Za-z0-9_-]+")
_GRID_FIELD = re.compile(r"^thick(\d+)\.npy$")
_KEY = re.compile(r"^[A-Za-z0-9_-]+_\d{3,}$")


class SchemaError(ValueError):
    """A sample that does not follow the schema (the message names the key and the reason)."""


# ---------------------------------------------------------------------------- keys
def sanitize(part: str) -> str:
    """Make one key component safe: runs of characters other than ``[A-Za-z0-9_-]``
    (dots, slashes, spaces, ...) become a single ``-``; leading/trailing ``-`` are dropped.

    >>> sanitize("02691156/1a04e3eab.obj")
    '02691156-1a04e3eab-obj'
    """
    s = _UNSAFE.sub("-", str(part)).strip("-")
    if not s:
        raise ValueError(f"key component {part!r} has no usable characters")
    return s


def make_key(category: str, model: str, view: int) -> str:
    """The ``__key__`` of one sample: ``{category}_{model}_{view:03d}``, no dots."""
    view = int(view)
    if view < 0:
        raise ValueError(f"view index must be >= 0, got {view}")
    return f"{sanitize(category)}_{sanitize(model)}_{view:03d}"


def grid_field(grid: int) -> str:
    """Field name of the grid target, e.g. ``grid_field(19) == 'thick19.npy'``."""
    grid = int(grid)
    if grid <= 0:
        raise ValueError(f"grid must be positive, got {grid}")
    return f"thick{grid}.npy"


def grid_of_field(name: str) -> Optional[int]:
    """Inverse of :func:`grid_field`; ``None`` for other field names."""
    m = _GRID_FIELD.match(name)
    return int(m.group(1)) if m else None


def sample_fields(grid: int, image_format: str = "png") -> List[str]:
    """The field names (without ``__key__``) of a sample, in the order they are written."""
    if image_format not in ("png", "jpg"):
        raise ValueError(f"image_format must be 'png' or 'jpg', got {image_format!r}")
    return sorted([JSON_FIELD, MASK_FIELD, f"rgb.{image_format}", THICK_FIELD, grid_field(grid)])


# ---------------------------------------------------------------------------- encoding
def encode_png(img: np.ndarray, compress_level: int = 3) -> bytes:
    """PNG bytes of an (H, W) or (H, W, 3) uint8 array (deterministic for fixed inputs)."""
    from PIL import Image

    img = np.ascontiguousarray(img)
    if img.dtype != np.uint8 or img.ndim not in (2, 3):
        raise ValueError(f"PNG needs an (H, W) or (H, W, 3) uint8 array, got {img.dtype} {img.shape}")
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=int(compress_level))
    return buf.getvalue()


def encode_jpeg(img: np.ndarray, quality: int = 95) -> bytes:
    """JPEG bytes of an (H, W, 3) uint8 array (4:4:4, no EXIF, deterministic)."""
    from PIL import Image

    img = np.ascontiguousarray(img)
    if img.dtype != np.uint8 or img.ndim != 3:
        raise ValueError(f"JPEG needs an (H, W, 3) uint8 array, got {img.dtype} {img.shape}")
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=int(quality), subsampling=0)
    return buf.getvalue()


def encode_npy(a: np.ndarray) -> bytes:
    """``.npy`` bytes (C order, no pickle)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def encode_json(meta: Mapping[str, Any]) -> bytes:
    """Canonical JSON bytes: sorted keys, compact separators, NaN rejected."""
    return json.dumps(meta, sort_keys=True, separators=(",", ":"), allow_nan=False,
                      default=_json_default).encode("utf-8")


# ---------------------------------------------------------------------------- decoding
def decode_npy(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


def decode_image(data: bytes, mode: Optional[str] = None) -> np.ndarray:
    """Decode PNG/JPEG bytes to a uint8 array ((H, W) for L, (H, W, 3) for RGB)."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        if mode is not None and im.mode != mode:
            im = im.convert(mode)
        return np.asarray(im).copy()


def decode_sample(raw: Mapping[str, Any]) -> Dict[str, Any]:
    """Decode a raw sample (field -> bytes, as read from a tar) into arrays.

    Returns
    -------
    dict with ``__key__``, ``rgb`` (H, W, 3) uint8, ``mask`` (H, W) uint8,
    ``thick`` (T, T) float32, ``target`` (G, G) float32, ``grid`` (int G),
    ``thick{G}`` (the same array as ``target``), ``meta`` (dict), and ``__url__`` when
    the raw sample has it.
    """
    key = raw.get("__key__", "?")
    out: Dict[str, Any] = {"__key__": key}
    if "__url__" in raw:
        out["__url__"] = raw["__url__"]
    rgb_name = next((f for f in RGB_FIELDS if f in raw), None)
    if rgb_name is None:
        raise SchemaError(f"sample {key!r}: no rgb.png / rgb.jpg field (has {sorted(raw)})")
    out["rgb"] = decode_image(raw[rgb_name], "RGB")
    if MASK_FIELD in raw:
        out["mask"] = decode_image(raw[MASK_FIELD], "L")
    if THICK_FIELD not in raw:
        raise SchemaError(f"sample {key!r}: no {THICK_FIELD} field")
    out["thick"] = decode_npy(raw[THICK_FIELD]).astype(np.float32)
    grids = sorted(g for g in (grid_of_field(f) for f in raw) if g is not None)
    if not grids:
        fields = sorted(k for k in raw if not k.startswith("__"))
        raise SchemaError(f"sample {key!r}: no grid target field (thick19.npy or another "
                          f"thick<N>.npy; the sample has {fields})")
    for g in grids:
        out[f"thick{g}"] = decode_npy(raw[grid_field(g)]).astype(np.float32)
    out["grid"] = grids[0]
    out["target"] = out[f"thick{grids[0]}"]
    if JSON_FIELD in raw:
        data = raw[JSON_FIELD]
        out["meta"] = json.loads(data.decode("utf-8") if isinstance(data, (bytes, bytearray))
                                 else data)
    return out


# ---------------------------------------------------------------------------- validation
def validate_sample(raw: Mapping[str, Any], *, rgb_size: Optional[int] = None,
                    thickness_size: Optional[int] = None, grid: Optional[int] = None,
                    atol: float = 2e-3) -> Dict[str, Any]:
    """Check one raw sample (field -> bytes) against the schema.

    Checks the key format, the presence and dtypes/shapes of all fields, that the grid
    target equals the area average of ``thick.npy`` (up to float16 rounding, ``atol``
    plus 0.1 % relative), that thickness is finite and non-negative, and the metadata's
    key fields. Optional expected sizes are compared when given.

    Returns
    -------
    The decoded sample (see :func:`decode_sample`).

    Raises
    ------
    SchemaError
        naming the key and the first problem found.
    """
    key = raw.get("__key__")
    if not isinstance(key, str) or not _KEY.match(key) or "." in key:
        raise SchemaError(f"bad sample key {key!r}: expected '{{category}}_{{model}}_{{view:03d}}' "
                          "of [A-Za-z0-9_-] without dots")
    extra = [f for f in raw if not f.startswith("__")
             and f not in (*RGB_FIELDS, THICK_FIELD, MASK_FIELD, JSON_FIELD)
             and grid_of_field(f) is None]
    if extra:
        raise SchemaError(f"sample {key!r}: unexpected fields {extra}")
    for f in (THICK_FIELD, MASK_FIELD, JSON_FIELD):
        if f not in raw:
            raise SchemaError(f"sample {key!r}: missing field {f!r}")
    try:
        s = decode_sample(raw)
    except SchemaError:
        raise
    except Exception as exc:  # corrupt bytes of any kind: report which sample
        raise SchemaError(f"sample {key!r}: cannot decode ({type(exc).__name__}: {exc})") from exc

    raw_thick = decode_npy(raw[THICK_FIELD])
    if raw_thick.dtype != np.float16 or raw_thick.ndim != 2 or raw_thick.shape[0] != raw_thick.shape[1]:
        raise SchemaError(f"sample {key!r}: thick.npy must be square float16, got "
                          f"{raw_thick.dtype} {raw_thick.shape}")
    t = s["thick"]
    if not np.all(np.isfinite(t)) or t.min() < 0:
        raise SchemaError(f"sample {key!r}: thickness has negative or non-finite values")
    if thickness_size is not None and t.shape != (thickness_size, thickness_size):
        raise SchemaError(f"sample {key!r}: thick.npy is {t.shape}, expected "
                          f"({thickness_size}, {thickness_size})")
    g = s["grid"]
    if grid is not None and g != grid:
        raise SchemaError(f"sample {key!r}: grid field thick{g}.npy, expected thick{grid}.npy")
    _check_grid_targets(key, raw, s, atol)
    _check_images(key, s, rgb_size)
    meta = s.get("meta")
    if not isinstance(meta, dict):
        raise SchemaError(f"sample {key!r}: json metadata is not an object")
    for f in ("model_id", "category", "seed", "camera", "view", "units"):
        if f not in meta:
            raise SchemaError(f"sample {key!r}: json metadata lacks {f!r}")
    if meta.get("key") not in (None, key):
        raise SchemaError(f"sample {key!r}: json metadata key {meta.get('key')!r} differs")
    return s


def _check_grid_targets(key: str, raw: Mapping[str, Any], s: Dict[str, Any],
                        atol: float) -> None:
    """Every ``thick{g}.npy`` is float32 (g, g) and the area average of ``thick.npy``."""
    t = s["thick"]
    for name in [k for k in s if k.startswith("thick") and k != "thick"]:
        gg = int(name[5:])
        tgt_raw = decode_npy(raw[grid_field(gg)])
        if tgt_raw.dtype != np.float32 or tgt_raw.shape != (gg, gg):
            raise SchemaError(f"sample {key!r}: {grid_field(gg)} must be float32 ({gg}, {gg}), "
                              f"got {tgt_raw.dtype} {tgt_raw.shape}")
        if t.shape[0] % gg:
            raise SchemaError(f"sample {key!r}: thickness size {t.shape[0]} is not a multiple "
                              f"of grid {gg}")
        expect = area_average(np.asarray(t, dtype=np.float64), gg)
        err = np.abs(expect - tgt_raw)
        if np.any(err > atol + 1e-3 * np.abs(expect)):
            raise SchemaError(f"sample {key!r}: {grid_field(gg)} differs from the area average of "
                              f"thick.npy by up to {err.max():.3g}")


def _check_images(key: str, s: Dict[str, Any], rgb_size: Optional[int]) -> None:
    """``rgb`` is (H, W, 3) uint8 (of ``rgb_size`` when given), ``mask`` uint8 (H, W)."""
    rgb = s["rgb"]
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise SchemaError(f"sample {key!r}: rgb must be (H, W, 3) uint8, got {rgb.dtype} {rgb.shape}")
    if rgb_size is not None and rgb.shape[:2] != (rgb_size, rgb_size):
        raise SchemaError(f"sample {key!r}: rgb is {rgb.shape[:2]}, expected ({rgb_size}, {rgb_size})")
    m = s["mask"]
    if m.dtype != np.uint8 or m.shape != rgb.shape[:2]:
        raise SchemaError(f"sample {key!r}: mask must be uint8 {rgb.shape[:2]}, got {m.dtype} {m.shape}")

