"""Assemble one training sample (the flat webdataset dict of ``shards.schema``).

:func:`build_sample` (the one path every caller takes) draws the view and calls
:func:`make_sample`, which traces thickness with a reused :class:`render.raycast.Tracer`, renders
RGB with a reused :class:`render.rgb.RGBRenderer`, and encodes everything to bytes. The
per-sample random state comes from one integer seed (recorded in the metadata), split into
two independent streams: one for the view (:func:`view_rng`) and one for the scene
(lights, colours: :func:`scene_rng`), so a sample can be regenerated from its metadata.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Any, Dict, Optional, Tuple

import numpy as np

from shards import schema
from shards.cli import check_field_types, opt
from render.scene_options import (ANTIALIAS as SCENE_ANTIALIAS,
                                  AUTO_SSAA2_FACES_PER_PIXEL as SCENE_AUTO_FACES,
                                  DEFAULT_RANGES as SCENE_RANGES)
from shards.grid import area_average
from thickgen.object_info import object_fields
from thickgen.views import View, ViewConfig, sample_view

__all__ = ["SampleConfig", "sample_seed", "view_rng", "scene_rng", "object_points",
           "make_sample", "build_sample", "package_versions"]


@dataclass(frozen=True)
class SampleConfig:
    """What one sample looks like.

    Attributes
    ----------
    rgb_size : int
        RGB image side in pixels.
    thickness_size : int
        Thickness map side; a multiple of ``grid`` so the grid target is an exact average.
    grid : int
        Side of the target grid (``thick{grid}.npy``).
    image_format : {'png', 'jpg'}
    jpeg_quality, png_compression : int
    exposure : (2,) float
    antialias : {'auto', 'ssaa2', 'msaa4'}
        :attr:`render.scene_options.SceneOptions.antialias` of every view; ``'auto'`` is
        resolved per mesh and size (the JSON's ``scene.antialias`` is the mode used,
        ``scene.antialias_config`` this value).
    view : ViewConfig
    """

    # help of ``thickgen generate``'s flags (shards.cli's dataclass <-> argparse bridge)
    rgb_size: int = opt(256, "RGB side in pixels")
    thickness_size: int = opt(152, "thickness side, a multiple of --grid")
    grid: int = opt(19, "target grid side")
    image_format: str = opt("png", "RGB encoding", choices=("png", "jpg"))
    jpeg_quality: int = opt(95, "JPEG quality, 1..100 (--image-format jpg)")
    png_compression: int = opt(3, "PNG compression level, 0..9")
    exposure: Tuple[float, float] = opt(
        SCENE_RANGES["exposure"], "range of the scene exposure that multiplies every light "
        "(e.g. 0.6,0.7 keeps white objects from clipping to the white background)",
        flag="--exposure", comma=True)
    antialias: str = opt(
        "auto", "RGB anti-aliasing of the pyrender backend: ssaa2 (2x2 supersampling), "
        "msaa4 (pyrender's 4x MSAA, the images before ssaa2; slower on heavy meshes) or "
        "auto (per mesh and size the cheaper: ssaa2 above "
        f"{SCENE_AUTO_FACES} triangles per pixel, else msaa4)",
        choices=SCENE_ANTIALIAS)
    view: ViewConfig = opt(default_factory=ViewConfig)

    def __post_init__(self):
        check_field_types(self)  # a ValueError naming the key (config files)
        for name in ("rgb_size", "thickness_size", "grid"):
            v = getattr(self, name)
            if int(v) != v or v <= 0:
                raise ValueError(f"SampleConfig.{name} must be a positive integer, got {v!r}")
        if self.thickness_size % self.grid:
            raise ValueError(f"thickness size {self.thickness_size} must be an integer multiple "
                             f"of the grid {self.grid} (e.g. {self.grid * max(1, round(self.thickness_size / self.grid))})")
        if self.image_format not in ("png", "jpg"):
            raise ValueError(f"image_format must be 'png' or 'jpg', got {self.image_format!r}")
        if self.antialias not in SCENE_ANTIALIAS:
            raise ValueError(f"antialias must be one of {SCENE_ANTIALIAS}, got {self.antialias!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        if not 0 <= self.png_compression <= 9:
            raise ValueError(f"png_compression must be in 0..9, got {self.png_compression}")
        lo, hi = (float(v) for v in self.exposure)
        if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
            raise ValueError(f"SampleConfig.exposure must be a range 0 < lo <= hi, "
                             f"got {self.exposure!r}")
        object.__setattr__(self, "exposure", (lo, hi))
        if isinstance(self.view, dict):
            object.__setattr__(self, "view", ViewConfig.from_dict(self.view))

    def to_dict(self) -> Dict[str, Any]:
        d = asdict(self)
        d["view"] = self.view.to_dict()
        return d


# ---------------------------------------------------------------------------- seeds
def _id_int(model_id: str) -> int:
    return int.from_bytes(hashlib.sha256(str(model_id).encode("utf-8")).digest()[:8], "little")


def sample_seed(run_seed: int, model_id: str, view_index: int) -> int:
    """The 63-bit seed of one sample, from ``np.random.SeedSequence((run_seed, id, view))``.

    Depends only on the run seed, the model id and the view index: never on the worker,
    the shard layout or the order of work.
    """
    ss = np.random.SeedSequence([int(run_seed) & (2**63 - 1), _id_int(model_id),
                                 int(view_index)])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def view_rng(seed: int) -> np.random.Generator:
    """Random stream for the camera of the sample with this seed."""
    return np.random.default_rng([int(seed), 0])


def scene_rng(seed: int) -> np.random.Generator:
    """Random stream for the scene (lights, materials) of the sample with this seed."""
    return np.random.default_rng([int(seed), 1])


def object_points(mesh) -> np.ndarray:
    """(n, 3) float64 points bounding the object's silhouette: convex hull vertices, or the
    bounding-box corners when the hull cannot be computed (flat or degenerate meshes)."""
    try:
        pts = np.asarray(mesh.convex_hull.vertices, dtype=np.float64)
        if len(pts) >= 4 and np.all(np.isfinite(pts)):
            return pts
    except Exception:  # qhull raises assorted errors on degenerate input; fall back to the box
        pass
    return np.asarray(mesh.bounds, dtype=np.float64)


@lru_cache(maxsize=1)
def package_versions() -> Dict[str, str]:
    """Versions of the packages that shape a sample's bytes."""
    from importlib import metadata

    out = {}
    for name in ("thickgen", "numpy", "trimesh", "embreex", "pyrender", "pillow", "webdataset"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            if name == "thickgen":
                import thickgen

                out[name] = thickgen.__version__
    return out


def _json_safe(d):
    if isinstance(d, dict):
        return {str(k): _json_safe(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_json_safe(v) for v in d]
    if isinstance(d, np.generic):
        return d.item()
    if isinstance(d, np.ndarray):
        return d.tolist()
    if isinstance(d, float) and not np.isfinite(d):
        return None
    return d


def _stats(a: np.ndarray, mask: np.ndarray) -> Dict[str, float]:
    v = a[mask]
    if v.size == 0:
        return {"max": 0.0, "mean": 0.0}
    return {"max": float(v.max()), "mean": float(v.mean())}


# ---------------------------------------------------------------------------- samples
def make_sample(loaded, view: View, tracer, renderer, config: SampleConfig, seed: int, *,
                view_index: int = 0, run_seed: Optional[int] = None,
                timings: Optional[Dict[str, float]] = None) -> Dict[str, Any]:
    """Build one encoded sample.

    Parameters
    ----------
    loaded : thickgen.sources.LoadedMesh
        The model (``mesh`` for RGB, ``trace_mesh`` behind ``tracer``).
    view : View
        Camera at ``config.rgb_size`` (see :func:`thickgen.views.sample_view`).
    tracer : render.raycast.Tracer
        Built on ``loaded.trace_mesh``.
    renderer : render.rgb.RGBRenderer or render.raycast_shading.RaycastRGBRenderer
        (see :func:`render.renderers.make_renderer`); its name and platform go into the
        JSON (``renderer``).
    config : SampleConfig
    seed : int
        The sample seed (:func:`sample_seed`); the scene is drawn from :func:`scene_rng`.
    timings : dict, optional
        Seconds per stage (``thickness``, ``rgb``, ``encode``) are added to it.

    Returns
    -------
    dict
        ``__key__`` plus ``rgb.png``/``rgb.jpg``, ``thick.npy``, ``thick{grid}.npy``,
        ``mask.png`` and ``json``, all bytes.
    """
    timings = timings if timings is not None else {}
    cam = view.camera
    if cam.width != config.rgb_size or cam.height != config.rgb_size:
        cam = cam.with_size(config.rgb_size, config.rgb_size)
    tcam = cam.with_size(config.thickness_size, config.thickness_size)

    t0 = time.perf_counter()
    th = _trace_thickness(tracer, tcam, view.target_depth, config.grid)
    t1 = time.perf_counter()
    timings["thickness"] = timings.get("thickness", 0.0) + (t1 - t0)

    options, rgb, mask, used = _render(loaded, cam, seed, renderer, config.exposure,
                                       config.antialias)
    t2 = time.perf_counter()
    timings["rgb"] = timings.get("rgb", 0.0) + (t2 - t1)

    key = schema.make_key(loaded.record.category, loaded.record.id, view_index)
    meta = _metadata(loaded, view, cam, tcam, tracer, th, options, used, mask, key, seed,
                     view_index, run_seed)
    meta["scene"]["antialias_config"] = config.antialias  # 'auto' where the config says so
    out = _encode(key, config, rgb, mask, th, meta)
    timings["encode"] = timings.get("encode", 0.0) + (time.perf_counter() - t2)
    return out


@dataclass(frozen=True)
class _Thickness:
    """The traced thickness of one view: image-width units, world units, grid, layers."""

    image: np.ndarray  # (H, W) float32, image-width units, 0 where there is no material
    world: np.ndarray  # (H, W) float32, world units
    grid: np.ndarray  # (grid, grid) float32 exact block mean of ``image``
    layers: Any  # render.raycast.Layers


def _trace_thickness(tracer, tcam, depth: float, grid: int) -> _Thickness:
    """Trace the thickness camera; thickness in image widths and its grid target."""
    from render.raycast import to_image_width_units

    layers = tracer.trace(tcam)
    thick_world = np.asarray(layers.thickness, dtype=np.float32)
    thick = np.asarray(to_image_width_units(thick_world, tcam, depth), dtype=np.float32)
    thick = np.where(np.isfinite(thick) & (thick > 0), thick, np.float32(0)).astype(np.float32)
    # exact block mean (the size is a multiple of the grid), the same bits on every machine
    target = area_average(thick, grid).astype(np.float32)
    return _Thickness(thick, thick_world, target, layers)


def _render(loaded, cam, seed: int, renderer, exposure: Tuple[float, float],
            antialias: str = SCENE_RANGES["antialias"]):
    """The scene drawn from :func:`scene_rng` (``exposure``: its exposure range;
    ``antialias``: :attr:`render.scene_options.SceneOptions.antialias`) as rendered (the
    pyrender backend resolves ``'auto'`` to the mode it used), the RGB image and coverage
    mask (uint8) and the renderer's ``{backend, platform}`` for the JSON."""
    from render.renderers import render_rgb
    from render.scene_options import sample_scene_options

    options = sample_scene_options(scene_rng(seed), exposure=tuple(exposure),
                                   antialias=antialias)
    # one part per material keeps every texture (LoadedMesh.mesh merges multi-material models)
    parts = getattr(loaded, "render_meshes", None)
    res = render_rgb(list(parts) if parts else loaded.mesh, cam, options, renderer=renderer,
                     depth=False)
    rgb = np.ascontiguousarray(res.rgb, dtype=np.uint8)
    mask = np.ascontiguousarray(res.mask, dtype=np.uint8)
    return res.options, rgb, mask, {"backend": res.backend, "platform": res.platform}


def _metadata(loaded, view: View, cam, tcam, tracer, th: _Thickness, options, renderer_used,
              mask, key: str, seed: int, view_index: int,
              run_seed: Optional[int]) -> Dict[str, Any]:
    """The sample's ``json`` (JSON-safe): provenance, cameras, units, object, statistics."""
    rec = loaded.record
    depth = view.target_depth
    width_world = float(tcam.image_width_at(depth))  # normalised-mesh units per image width
    scale = float(getattr(loaded, "scale", 1.0) or 1.0)
    hits = np.asarray(th.layers.hits)
    hit = hits > 0
    unresolved = np.asarray(th.layers.unresolved, dtype=bool)
    extents = np.asarray(loaded.mesh.extents, dtype=np.float64)
    opt_dict = options.to_dict() if hasattr(options, "to_dict") else asdict(options)
    meta = {
        "schema_version": schema.SCHEMA_VERSION,
        "key": key,
        "model_id": rec.id,
        "category": rec.category,
        "source": rec.source,
        "source_path": str(rec.path),
        "split": rec.split,
        "view_index": int(view_index),
        "seed": {"sample": int(seed), "run": None if run_seed is None else int(run_seed)},
        "camera": cam.to_dict(),
        "thickness_camera": {"width": tcam.width, "height": tcam.height},
        "view": view.to_dict(),
        "units": {
            "thickness": "image_width",
            "image_width_world": width_world,
            "image_width_source_units": width_world * scale,
            "world_per_normalized_unit": 1.0,
            "source_units_per_normalized_unit": scale,
            "reference_depth": float(depth),
        },
        "object": {
            "extents_world": extents.tolist(),
            "extents_source_units": (extents * scale).tolist(),
            "extents_image": (extents / width_world).tolist(),
            "bounding_radius_world": float(view.params.get("object_radius", 0.0)),
            "mask_coverage": float(mask.mean() / 255.0),
            # volume (world units) and hollowness where known (thickgen.object_info)
            **object_fields(rec.category, getattr(loaded, "stats", None), tracer),
        },
        "thickness": {
            "image": _stats(th.image, hit),
            "world": _stats(th.world, hit),
            "grid_max": float(th.grid.max()),
        },
        "hits": {
            "pixels": int(hit.sum()),
            "fraction": float(hit.mean()),
            "max_layers": int(hits.max()) if hits.size else 0,
            "mean_layers": float(hits[hit].mean()) if hit.any() else 0.0,
            "unresolved": int(unresolved.sum()),
        },
        "scene": opt_dict,
        "renderer": renderer_used,
        "mesh": dict(getattr(loaded, "stats", {}) or {}),
        "versions": package_versions(),
    }
    return _json_safe(meta)


def _encode(key: str, config: SampleConfig, rgb, mask, th: _Thickness,
            meta: Dict[str, Any]) -> Dict[str, Any]:
    """The flat webdataset sample: every field encoded to bytes."""
    if config.image_format == "png":
        rgb_bytes = schema.encode_png(rgb, config.png_compression)
    else:
        rgb_bytes = schema.encode_jpeg(rgb, config.jpeg_quality)
    return {
        "__key__": key,
        f"rgb.{config.image_format}": rgb_bytes,
        schema.THICK_FIELD: schema.encode_npy(th.image.astype(np.float16)),
        schema.grid_field(config.grid): schema.encode_npy(th.grid),
        schema.MASK_FIELD: schema.encode_png(mask, config.png_compression),
        schema.JSON_FIELD: schema.encode_json(meta),
    }


def build_sample(loaded, tracer, points, renderer, config: SampleConfig, seed: int, *,
                 view_index: int = 0, run_seed: Optional[int] = None,
                 timings: Optional[Dict[str, float]] = None) -> Dict[str, Any]:
    """The one sample path: draw the view of sample ``seed`` (:func:`view_rng`) around the
    silhouette ``points`` and build the encoded sample (:func:`make_sample`).

    Parameters
    ----------
    loaded : thickgen.sources.LoadedMesh
    tracer : render.raycast.Tracer
        Built on ``loaded.trace_mesh``.
    points : (n, 3) float array
        :func:`object_points` of ``loaded.mesh``.
    renderer : render.rgb.RGBRenderer
    config : SampleConfig
    seed : int
        The sample seed (:func:`sample_seed`).
    view_index, run_seed, timings
        As for :func:`make_sample`.
    """
    view = sample_view(points, view_rng(seed), config.view, width=config.rgb_size,
                       height=config.rgb_size)
    return make_sample(loaded, view, tracer, renderer, config, seed, view_index=view_index,
                       run_seed=run_seed, timings=timings)
