"""Check the Embree thickness renderer against the built-in solids' closed form.

Each solid kind is placed at random poses and rendered with :class:`render.Tracer` from
random directions, orthographic and/or perspective. Per (kind, camera) we report

* the median and max of ``|traced - closed form| / size`` on *interior* pixels (rays that
  stay clear of silhouettes, sharp edges and grazing hits, see
  :meth:`thickgen.solids.Solid.interior_mask`), where the tessellated mesh must agree with
  the exact solid to ``tolerance`` (default ``1e-4``);
* for orthographic views the volume identity: the sum of thickness x pixel area over the
  image equals the solid's volume (``volume_error``, relative), beside the same sum of the
  closed-form thickness (``volume_grid_error``: the pixel grid's own discretisation). A
  row fails when the two differ by more than ``volume_tolerance`` plus the relative
  difference between the mesh's volume and the closed form (``mesh_volume_error``, which
  the tracer cannot be blamed for; ~2e-5 at the ``fine`` resolution);
* rays the tracer could not resolve (a row fails above ``max_unresolved`` of its hit
  pixels).

Used by ``thickgen validate`` and by the tests.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field, fields
from typing import Dict, Iterable, List, Optional, Sequence, Union

import numpy as np

from shards.atomic import atomic_write

from .solids import KINDS, MIN_COS, Solid, make_solid, random_pose

log = logging.getLogger(__name__)

__all__ = ["CAMERAS", "ValidationRow", "validate", "format_table", "write_heatmaps",
           "parse_trace_options"]

CAMERAS = ("ortho", "persp")


@dataclass(frozen=True, eq=False)
class ValidationRow:
    """Result for one solid kind and one camera type, over all poses.

    Attributes
    ----------
    kind, camera : str
    poses : int
        Poses (one view each) aggregated in this row.
    faces : int
        Faces of the tessellated mesh (first pose).
    pixels : int
        Pixels whose closed-form ray meets the solid.
    interior : int
        Interior pixels (where the error is measured).
    median_error, max_error : float
        ``|traced - closed form| / size`` on interior pixels (NaN when there are none).
    volume_error : float or None
        Orthographic only: ``sum(traced) * pixel_area / volume - 1`` (mean over poses of the
        absolute value, signed of the worst pose).
    volume_grid_error : float or None
        The same with the closed-form thickness (the grid's discretisation error).
    mesh_volume_error : float
        ``mesh.volume / volume - 1`` of the tessellation (largest over the poses).
    unresolved : int
        Pixels the tracer marked unresolved.
    tolerance : float
        Allowed ``max_error``.
    passed : bool
    reason : str
        Why the row failed ('' when it passed).
    error_map : (H, W) float32
        ``|traced - closed form| / size`` of the first pose on pixels hit by either
        (NaN elsewhere).
    interior_map : (H, W) bool
        Interior pixels of the first pose.
    """

    kind: str
    camera: str
    poses: int
    faces: int
    pixels: int
    interior: int
    median_error: float
    max_error: float
    volume_error: Optional[float]
    volume_grid_error: Optional[float]
    mesh_volume_error: float
    unresolved: int
    tolerance: float
    passed: bool
    reason: str = ""
    error_map: np.ndarray = field(default=None, repr=False)
    interior_map: np.ndarray = field(default=None, repr=False)

    def to_dict(self) -> Dict[str, object]:
        """JSON-friendly summary (without the maps)."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if f.name not in ("error_map", "interior_map")}


def parse_trace_options(items: Iterable[str]):
    """``["step=1e-6", "threads=2"]`` -> :class:`render.TraceOptions`.

    Raises ``ValueError`` naming the unknown option or the bad value.
    """
    from render import TraceOptions

    types = {f.name: f.type for f in fields(TraceOptions)}
    kwargs = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"trace option {item!r} must look like NAME=VALUE")
        name, value = item.split("=", 1)
        name = name.strip().replace("-", "_")
        if name not in types:
            raise ValueError(f"unknown trace option {name!r}; expected one of {sorted(types)}")
        default = getattr(TraceOptions(), name)
        try:
            if isinstance(default, bool):
                if value.lower() not in ("1", "0", "true", "false", "yes", "no"):
                    raise ValueError(value)
                kwargs[name] = value.lower() in ("1", "true", "yes")
            elif isinstance(default, int):
                number = float(value)
                if not number.is_integer():
                    raise ValueError(value)
                kwargs[name] = int(number)
            else:
                kwargs[name] = type(default)(value)
        except ValueError:
            raise ValueError(f"trace option {name!r}: cannot read {value!r} as "
                             f"{type(default).__name__}") from None
    return TraceOptions(**kwargs)


def _camera(kind: str, solid: Solid, center: np.ndarray, rng: np.random.Generator,
            size: int):
    from render.camera import Camera, look_at

    radius = float(np.linalg.norm(solid.half_extents))  # bounding sphere of the solid
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    dist = 3.0 * radius
    up = rng.normal(size=3)
    pose = look_at(center + dist * direction, center, up)
    if kind == "ortho":
        mag = 1.05 * radius
        return Camera.orthographic(size, size, mag, mag, pose)
    yfov = 2.0 * math.asin(min(radius / dist, 0.99)) * 1.05
    return Camera.perspective(size, size, yfov, pose)


def validate(kinds: Sequence[str] = KINDS, size: int = 96,
             cameras: Sequence[str] = CAMERAS, seed: int = 0, poses: int = 2,
             resolution: Union[int, str] = "fine", tolerance: float = 1e-4,
             volume_tolerance: float = 1e-3, max_unresolved: float = 0.01,
             margin: float = 0.01, min_cos: float = MIN_COS,
             trace_options=None) -> List[ValidationRow]:
    """Render every kind at random poses and compare with the closed form.

    Parameters
    ----------
    kinds : sequence of str
        Solid kinds (see :data:`thickgen.solids.KINDS`).
    size : int
        Image width and height in pixels.
    cameras : sequence of {'ortho', 'persp'}
    seed : int
        Seeds the solids, poses and cameras (same seed, same rows).
    poses : int
        Random poses (one view per camera type each) per kind.
    resolution : int or str
        Tessellation of the solids (see :data:`thickgen.solids.RESOLUTIONS`).
    tolerance : float
        Allowed max error on interior pixels, relative to the solid's size.
    volume_tolerance : float
        Allowed ``|volume_error - volume_grid_error|`` (orthographic rows), on top of the
        mesh's own volume error.
    max_unresolved : float
        Allowed share of hit pixels the tracer leaves unresolved.
    margin : float
        Interior margin relative to the solid's size.
    min_cos : float
        Smallest |cos| of the incidence angle at every crossing of an interior ray.
    trace_options : render.TraceOptions, optional

    Returns
    -------
    rows : list of ValidationRow, ordered by kind then camera.
    """
    from render import Tracer

    kinds, cameras = tuple(kinds), tuple(cameras)
    _check_arguments(kinds, cameras, size, poses, tolerance, volume_tolerance, margin)
    rows: List[ValidationRow] = []
    for kind in kinds:
        # one independent stream per kind: adding a kind does not change the others
        rng = np.random.default_rng([int(seed), KINDS.index(kind)])
        acc = {c: {"err": [], "pixels": 0, "unres": 0, "vol": [], "volg": [], "map": None,
                   "imap": None} for c in cameras}
        faces = 0
        mesh_err = 0.0
        for p in range(int(poses)):
            solid = make_solid(kind, rng, resolution=resolution)
            faces = faces or len(solid.mesh.faces)
            rel = float(solid.mesh.volume / solid.volume - 1.0)
            mesh_err = rel if abs(rel) > abs(mesh_err) else mesh_err
            pose = random_pose(rng, translate=0.1 * solid.size)
            tracer = Tracer(solid.mesh_at(pose), trace_options)
            for cam_kind in cameras:
                cam = _camera(cam_kind, solid, pose[:3, 3], rng, int(size))
                e = _compare_view(acc[cam_kind], solid, pose, cam, tracer.trace(cam), margin,
                                  min_cos)
                log.debug("%s %s pose %d: %d interior, max %.3g", kind, cam_kind, p, e.size,
                          float(e.max(initial=0.0)))
        for cam_kind in cameras:
            rows.append(_row(kind, cam_kind, acc[cam_kind], int(poses), int(faces), mesh_err,
                             tolerance, volume_tolerance, max_unresolved))
    return rows


def _check_arguments(kinds, cameras, size, poses, tolerance, volume_tolerance, margin) -> None:
    """``ValueError`` for an unknown kind or camera type or an out-of-range number."""
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise ValueError(f"unknown solid kind(s) {bad}; expected some of {KINDS}")
    bad = [c for c in cameras if c not in CAMERAS]
    if bad or not cameras:
        raise ValueError(f"unknown camera type(s) {bad}; expected some of {CAMERAS}")
    if int(size) != size or size < 8:
        raise ValueError(f"size must be an integer >= 8, got {size!r}")
    if int(poses) != poses or poses < 1:
        raise ValueError(f"poses must be a positive integer, got {poses!r}")
    for name, value in (("tolerance", tolerance), ("volume_tolerance", volume_tolerance),
                        ("margin", margin)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")


def _compare_view(a: Dict, solid: Solid, pose, cam, layers, margin: float,
                  min_cos: float) -> np.ndarray:
    """Add one traced view's errors against the closed form to the accumulator ``a``;
    returns the errors of its interior pixels."""
    o, d = cam.rays()
    ref = solid.thickness(o, d, transform=pose).reshape(cam.height, cam.width)
    interior = solid.interior_mask(o, d, margin * solid.size, transform=pose, min_cos=min_cos)
    interior = interior.reshape(cam.height, cam.width)
    traced = layers.thickness.astype(np.float64)
    err = np.abs(traced - ref) / solid.size
    a["err"].append(err[interior])
    hit = ref > 0
    a["pixels"] += int(hit.sum())
    a["unres"] += int(layers.unresolved.sum())
    if cam.is_orthographic:
        area = cam.pixel_area_at(1.0)
        a["vol"].append(traced.sum() * area / solid.volume - 1.0)
        a["volg"].append(ref.sum() * area / solid.volume - 1.0)
    if a["map"] is None:
        a["map"] = np.where(hit | (layers.hits > 0), err, np.nan).astype(np.float32)
        a["imap"] = interior
    return a["err"][-1]


def _row(kind: str, cam_kind: str, a: Dict, poses: int, faces: int, mesh_err: float,
         tolerance: float, volume_tolerance: float, max_unresolved: float) -> ValidationRow:
    """The verdict of one kind and camera type from its accumulated errors."""
    e = np.concatenate(a["err"])
    n_int = int(e.size)
    med = float(np.median(e)) if n_int else float("nan")
    mx = float(e.max()) if n_int else float("nan")
    vol = volg = None
    if a["vol"]:
        worst = int(np.argmax(np.abs(np.array(a["vol"]) - np.array(a["volg"]))))
        vol, volg = float(a["vol"][worst]), float(a["volg"][worst])
    reasons = []
    if not n_int:
        reasons.append("no interior pixels (increase --size)")
    elif not mx <= tolerance:
        reasons.append(f"max error {mx:.2e} > {tolerance:.0e}")
    if vol is not None and not abs(vol - volg) <= volume_tolerance + abs(mesh_err):
        reasons.append(f"volume identity off by {abs(vol - volg):.2e}")
    if a["unres"] > max_unresolved * max(a["pixels"], 1):
        reasons.append(f"{a['unres']} unresolved rays")
    return ValidationRow(
        kind=kind, camera=cam_kind, poses=poses, faces=faces,
        pixels=a["pixels"], interior=n_int, median_error=med, max_error=mx,
        volume_error=vol, volume_grid_error=volg, mesh_volume_error=mesh_err,
        unresolved=a["unres"],
        tolerance=float(tolerance), passed=not reasons, reason="; ".join(reasons),
        error_map=a["map"], interior_map=a["imap"])


def _fmt(x: Optional[float], spec: str = ".2e") -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and math.isnan(x):
        return "nan"
    return format(x, spec)


def format_table(rows: Sequence[ValidationRow]) -> str:
    """Plain-text table of the rows (one line each, plus a header and a summary)."""
    header = ("kind", "camera", "faces", "interior", "median", "max", "vol_err", "vol_grid",
              "unresolved", "result")
    lines = [[r.kind, r.camera, str(r.faces), f"{r.interior}/{r.pixels}",
              _fmt(r.median_error), _fmt(r.max_error), _fmt(r.volume_error, "+.2e"),
              _fmt(r.volume_grid_error, "+.2e"), str(r.unresolved),
              "ok" if r.passed else "FAIL: " + r.reason] for r in rows]
    widths = [max(len(h), *(len(l[i]) for l in lines)) if lines else len(h)
              for i, h in enumerate(header)]
    out = ["  ".join(h.ljust(w) for h, w in zip(header, widths)).rstrip()]
    out += ["  ".join(c.ljust(w) for c, w in zip(l, widths)).rstrip() for l in lines]
    failed = sum(not r.passed for r in rows)
    tol = rows[0].tolerance if rows else float("nan")
    out.append(f"errors are |traced - closed form| / size on interior pixels "
               f"(tolerance {tol:.0e}); {len(rows) - failed}/{len(rows)} rows passed")
    return "\n".join(out)


def write_heatmaps(path: str, rows: Sequence[ValidationRow]) -> str:
    """Write a PNG grid of error maps (rows: cameras, columns: kinds), atomically.

    Colour is ``log10(|traced - closed form| / size)``; pixels outside the interior are
    drawn faded. Returns ``path``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    if not rows:
        raise ValueError("no validation rows to draw")
    kinds = list(dict.fromkeys(r.kind for r in rows))
    cams = list(dict.fromkeys(r.camera for r in rows))
    fig, axes = plt.subplots(len(cams), len(kinds), squeeze=False,
                             figsize=(2.0 * len(kinds) + 1.5, 2.3 * len(cams)))
    im = None
    for r in rows:
        ax = axes[cams.index(r.camera), kinds.index(r.kind)]
        with np.errstate(divide="ignore", invalid="ignore"):
            lg = np.log10(np.maximum(r.error_map, 1e-9))
        alpha = np.where(r.interior_map, 1.0, 0.35)
        alpha = np.where(np.isnan(r.error_map), 0.0, alpha)
        im = ax.imshow(np.nan_to_num(lg, nan=-9.0), vmin=-8, vmax=-2, cmap="magma",
                       alpha=alpha, interpolation="nearest")
        ax.set_title(f"{r.kind} {r.camera}\nmax {_fmt(r.max_error)}"
                     + ("" if r.passed else " FAIL"), fontsize=8,
                     color="black" if r.passed else "red")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.6,
                 label="log10 |error| / size (faded: not interior)")
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    try:
        with atomic_write(path) as f:
            fig.savefig(f, dpi=100, format="png")
    finally:
        plt.close(fig)
    return path
