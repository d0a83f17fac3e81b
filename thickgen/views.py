"""Camera sampling: where to look at an object from, and how close.

Every sampler takes an explicit ``np.random.Generator``. :func:`sample_view` draws

1. a viewing direction -- uniform on the sphere, or azimuth / elevation ranges typical of
   product photos (azimuth about +Y from +Z towards +X, elevation above the XZ plane);
2. an in-plane roll about the viewing axis;
3. a projection -- perspective with a vertical field of view from a range, or
   orthographic with probability ``orthographic_prob``;
4. a fill fraction ``f``; the distance (perspective) or magnification (orthographic) is then
   solved in closed form so that the object's points reach exactly ``f`` of the half-frame
   along the tighter image axis: every point projects inside ``[-f, f]`` in normalised
   device coordinates, so the object is never cut off when ``f <= 1``.

The points are the object's convex hull vertices (exact silhouette bound) or its bounding box
corners (conservative).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Dict, Tuple

import numpy as np

from render.camera import Camera, look_at
from shards.cli import opt

__all__ = ["ViewConfig", "View", "sample_view", "fit_points"]

_DISTRIBUTIONS = ("sphere", "ranges")


@dataclass(frozen=True)
class ViewConfig:
    """How views are sampled (angles in degrees).

    Attributes
    ----------
    distribution : {'sphere', 'ranges'}
        Uniform directions on the sphere, or uniform azimuth and (area-uniform) elevation
        within ``azimuth_range`` / ``elevation_range``.
    azimuth_range, elevation_range : (float, float)
    roll_range : (float, float)
        In-plane rotation about the viewing axis.
    fov_range : (float, float)
        Vertical field of view of perspective cameras.
    orthographic_prob : float
        Probability of an orthographic camera instead.
    fill_range : (float, float)
        Fraction of the half-frame the object reaches along the tighter image axis.
    allow_cutoff : bool
        Allow ``fill_range`` above 1 (the object then extends past the frame).
    up : (float, float, float)
        World up direction.
    """

    # help and flags of ``thickgen generate`` (shards.cli's dataclass <-> argparse bridge)
    distribution: str = opt("ranges", "uniform on the sphere, or the azimuth/elevation ranges",
                            choices=_DISTRIBUTIONS, flag="--view-distribution")
    azimuth_range: Tuple[float, float] = opt((0.0, 360.0), "degrees (ranges mode)",
                                             flag="--azimuth", comma=True)
    elevation_range: Tuple[float, float] = opt((-10.0, 60.0), "degrees (ranges mode)",
                                               flag="--elevation", comma=True)
    roll_range: Tuple[float, float] = opt((-15.0, 15.0), "in-plane roll, degrees",
                                          flag="--roll", comma=True)
    fov_range: Tuple[float, float] = opt((25.0, 55.0), "vertical field of view, degrees",
                                         flag="--fov", comma=True)
    orthographic_prob: float = opt(0.0, "share of orthographic cameras",
                                   flag="--orthographic-prob")
    fill_range: Tuple[float, float] = opt((0.6, 0.95), "frame fill fraction (<= 1 unless "
                                          "--allow-cutoff)", flag="--fill", comma=True)
    allow_cutoff: bool = opt(False, "allow --fill above 1 (the object may extend past the "
                             "frame)", flag="--allow-cutoff")
    up: Tuple[float, float, float] = opt((0.0, 1.0, 0.0), "world up direction", flag="--up",
                                         comma=True)

    def __post_init__(self):
        for name in ("azimuth_range", "elevation_range", "roll_range", "fov_range",
                     "fill_range", "up"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        if self.distribution not in _DISTRIBUTIONS:
            raise ValueError(f"ViewConfig.distribution must be one of {_DISTRIBUTIONS}, "
                             f"got {self.distribution!r}")
        for name in ("azimuth_range", "elevation_range", "roll_range", "fov_range",
                     "fill_range"):
            lo, hi = getattr(self, name)
            if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
                raise ValueError(f"ViewConfig.{name} must be finite (lo, hi) with lo <= hi, "
                                 f"got {(lo, hi)}")
        lo, hi = self.elevation_range
        if lo < -90 or hi > 90:
            raise ValueError(f"ViewConfig.elevation_range must lie in [-90, 90], got {(lo, hi)}")
        lo, hi = self.fov_range
        if lo <= 0 or hi >= 180:
            raise ValueError(f"ViewConfig.fov_range must lie in (0, 180) degrees, got {(lo, hi)}")
        lo, hi = self.fill_range
        if lo <= 0 or (hi > 1 and not self.allow_cutoff):
            raise ValueError(f"ViewConfig.fill_range must lie in (0, 1] (set allow_cutoff to go "
                             f"beyond 1), got {(lo, hi)}")
        if not 0.0 <= self.orthographic_prob <= 1.0:
            raise ValueError(f"ViewConfig.orthographic_prob must be in [0, 1], "
                             f"got {self.orthographic_prob}")
        if np.linalg.norm(self.up) < 1e-9:
            raise ValueError("ViewConfig.up must be a non-zero vector")

    def to_dict(self) -> Dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "ViewConfig":
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})


@dataclass(frozen=True, eq=False)
class View:
    """A sampled view: the camera plus the parameters that produced it."""

    camera: Camera
    params: Dict[str, Any] = field(default_factory=dict)

    @property
    def target(self) -> np.ndarray:
        """(3,) float64 the point the camera looks at (the object's box centre)."""
        return np.asarray(self.params["target"], dtype=np.float64)

    @property
    def target_depth(self) -> float:
        """Camera-space depth of :attr:`target`."""
        return float(self.params["target_depth"])

    def to_dict(self) -> Dict[str, Any]:
        return dict(self.params)


def _uniform(rng: np.random.Generator, lo_hi) -> float:
    lo, hi = lo_hi
    return float(lo) if lo == hi else float(rng.uniform(lo, hi))


def _direction(rng: np.random.Generator, cfg: ViewConfig) -> Tuple[float, float]:
    """(azimuth, elevation) in degrees."""
    if cfg.distribution == "sphere":
        v = rng.standard_normal(3)
        while np.linalg.norm(v) < 1e-9:
            v = rng.standard_normal(3)
        v /= np.linalg.norm(v)
        az = np.degrees(np.arctan2(v[0], v[2])) % 360.0
        el = np.degrees(np.arcsin(np.clip(v[1], -1.0, 1.0)))
        return float(az), float(el)
    az = _uniform(rng, cfg.azimuth_range)
    # area-uniform elevation: sin(el) uniform
    s0, s1 = np.sin(np.radians(cfg.elevation_range))
    el = float(np.degrees(np.arcsin(s0 if s0 == s1 else rng.uniform(s0, s1))))
    return az, el


def _as_points(points_or_bounds) -> np.ndarray:
    p = np.asarray(points_or_bounds, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"expected (n, 3) points or (2, 3) bounds, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("object points contain NaN or inf")
    if p.shape[0] == 2:  # bounds -> 8 box corners
        lo, hi = p
        p = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                      for z in (lo[2], hi[2])])
    return p


def fit_points(points, rotation, target, fill, *, projection, width, height, yfov=None):
    """Distance (perspective) or half-width (orthographic) that makes ``points`` fill ``fill``.

    Parameters
    ----------
    points : (n, 3) float
    rotation : (3, 3) float
        Camera-to-world rotation (columns: camera x, y, z axes in world coordinates).
    target : (3,) float
        Point on the viewing axis; the camera sits at ``target + distance * z_axis``.
    fill : float
        Largest normalised device coordinate reached by any point.

    Returns
    -------
    distance : float
    xmag : float or None (orthographic only; ``ymag = xmag * height / width``)
    """
    q = (np.asarray(points) - target) @ np.asarray(rotation)  # camera-frame offsets
    x, y, z = np.abs(q[:, 0]), np.abs(q[:, 1]), q[:, 2]
    radius = float(np.max(np.linalg.norm(q, axis=1))) or 1.0
    aspect = width / height
    if projection == "orthographic":
        xmag = max(float(np.max(x)), float(np.max(y)) * aspect) / fill
        xmag = max(xmag, 1e-6 * radius)
        distance = float(np.max(z)) + radius + 1.0
        return distance, xmag
    ty = np.tan(np.radians(yfov) / 2.0)
    hx, hy = aspect * ty, ty
    # point i stays inside ndc `fill` iff depth_i = d - z_i >= max(|x_i|/hx, |y_i|/hy)/fill
    need = z + np.maximum(x / hx, y / hy) / fill
    distance = float(np.max(need))
    distance = max(distance, float(np.max(z)) + 0.05 * radius)  # keep everything in front
    return distance, None


def _object_frame(points_or_bounds):
    """``(points or None, target, radius)``: the object's points (``None`` for a bare bounding
    radius), the centre of their bounding box and the radius about it."""
    if np.ndim(points_or_bounds) == 0:
        radius = float(points_or_bounds)
        if not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"bounding radius must be positive, got {points_or_bounds!r}")
        return None, np.zeros(3), radius
    pts = _as_points(points_or_bounds)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    target = (lo + hi) / 2.0
    radius = float(np.max(np.linalg.norm(pts - target, axis=1)))
    if radius <= 0:
        raise ValueError("object points are all identical: cannot frame a view")
    return pts, target, radius


def _frame_sphere(radius: float, fill: float, yfov, aspect: float):
    """``(distance, xmag)`` framing a sphere exactly: its silhouette reaches ``fill``
    (orthographic when ``yfov`` is None; ``xmag`` None for perspective)."""
    if yfov is None:
        return 2.0 * radius + 1.0, radius * max(1.0, aspect) / fill
    h = np.tan(np.radians(yfov) / 2.0) * min(1.0, aspect)
    return radius * float(np.sqrt(1.0 + 1.0 / (fill * h) ** 2)), None


def _achieved_fill(cam: Camera, pts, radius: float, distance: float, xmag, yfov) -> float:
    """The fill the camera reached: exact for a sphere (``pts`` None), else the largest
    normalised image coordinate of the projected points."""
    width, height = cam.width, cam.height
    if pts is None:
        if yfov is None:
            return radius / min(xmag, xmag * height / width)
        ty = np.tan(np.radians(yfov) / 2.0)
        return radius / np.sqrt(distance ** 2 - radius ** 2) / (ty * min(1.0, width / height))
    pix, _ = cam.project(pts)
    return np.abs(np.stack([pix[:, 0] / width * 2 - 1, pix[:, 1] / height * 2 - 1],
                           axis=1)).max()


def sample_view(points_or_bounds, rng: np.random.Generator, config: ViewConfig = ViewConfig(),
                *, width: int = 256, height: int = 256) -> View:
    """Sample one camera looking at an object.

    Parameters
    ----------
    points_or_bounds : (n, 3) or (2, 3) float, or float
        Object points (e.g. convex hull vertices), its axis-aligned bounds, or the radius of
        a bounding sphere centred at the origin (framed exactly: its silhouette reaches
        ``fill``).
    rng : np.random.Generator
    config : ViewConfig
    width, height : int
        Image size of the returned camera (use ``camera.with_size`` for other sizes: the
        framing is resolution independent).

    Returns
    -------
    View
        ``params`` records azimuth, elevation, roll, projection, yfov / xmag, fill (target
        and achieved), distance, target, target_depth and the object radius.
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"sample_view needs an np.random.Generator, got {type(rng).__name__}")
    pts, target, radius = _object_frame(points_or_bounds)
    sphere = pts is None

    az, el = _direction(rng, config)
    roll = _uniform(rng, config.roll_range)
    ortho = bool(config.orthographic_prob > 0 and rng.uniform() < config.orthographic_prob)
    yfov = None if ortho else _uniform(rng, config.fov_range)
    fill = _uniform(rng, config.fill_range)

    a, e = np.radians(az), np.radians(el)
    u = np.array([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)])  # target -> eye
    base = look_at(target + u, target, config.up)
    cr, sr = np.cos(np.radians(roll)), np.sin(np.radians(roll))
    rz = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    rot = base[:3, :3] @ rz
    projection = "orthographic" if ortho else "perspective"
    aspect = width / height
    if sphere:  # exact: the tangent cone (perspective) / circle (orthographic) reaches fill
        distance, xmag = _frame_sphere(radius, fill, yfov, aspect)
        depths = np.array([distance - radius, distance + radius])
    else:
        distance, xmag = fit_points(pts, rot, target, fill, projection=projection,
                                    width=width, height=height, yfov=yfov)
        depths = distance - (pts - target) @ rot[:, 2]
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = target + distance * rot[:, 2]
    znear = max(1e-4, 0.5 * float(depths.min()))
    zfar = float(depths.max()) * 2.0 + radius + 1.0
    if ortho:
        cam = Camera.orthographic(width, height, xmag, xmag * height / width, pose,
                                  znear=znear, zfar=zfar)
    else:
        cam = Camera.perspective(width, height, np.radians(yfov), pose, znear=znear, zfar=zfar)
    achieved = _achieved_fill(cam, pts, radius, distance, xmag, yfov)
    params = {
        "distribution": config.distribution,
        "azimuth_deg": az,
        "elevation_deg": el,
        "roll_deg": roll,
        "projection": projection,
        "yfov_deg": yfov,
        "xmag": xmag,
        "fill": fill,
        "fill_achieved": float(achieved),
        "distance": float(distance),
        "target": target.tolist(),
        "target_depth": float(distance),
        "object_radius": radius,
    }
    return View(cam, params)
