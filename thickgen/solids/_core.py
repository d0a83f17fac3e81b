"""The :class:`Solid` record, its factory functions and its closed-form ray queries."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Sequence, Tuple, Union

import numpy as np
import trimesh

from . import _geometry as geo
from . import _mesh

KINDS: Tuple[str, ...] = ("box", "sphere", "cylinder", "cone", "torus", "capsule", "tube",
                          "cup", "bowl", "shell")

#: Named tessellation levels (vertices per ring around the axis of revolution).
#: ``"data"`` gives ~4-20k faces per solid (dataset generation); ``"fine"`` is dense enough
#: that Embree thickness matches the closed form to ``1e-4 * size`` on interior rays.
RESOLUTIONS: Dict[str, int] = {"data": 96, "fine": 512}

#: Default smallest |cos| between a ray and the surface normal at every crossing for a ray
#: to count as interior (see :meth:`Solid.interior_mask`).
MIN_COS = 0.25

_CHUNK = 1 << 15
_BASE = 32  # signature digits: piece id + 2 < 32
_MAX_DIGITS = 12


def _resolve_resolution(resolution: Union[int, str]) -> int:
    if isinstance(resolution, str):
        if resolution not in RESOLUTIONS:
            raise ValueError(f"unknown resolution {resolution!r}; expected an int >= 8 or "
                             f"one of {sorted(RESOLUTIONS)}")
        return RESOLUTIONS[resolution]
    if int(resolution) != resolution or resolution < 8:
        raise ValueError(f"resolution must be an integer >= 8, got {resolution!r}")
    return int(resolution)


def _as_rng(rng) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        return np.random.default_rng(int(rng))
    raise ValueError(f"rng must be a numpy.random.Generator or an int seed, got {type(rng)}")


def _check_rays(origins, directions) -> Tuple[np.ndarray, np.ndarray]:
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    if o.ndim != 2 or o.shape[1] != 3:
        raise ValueError(f"origins must have shape (n, 3), got {o.shape}")
    if d.shape == (1, 3) or d.shape == (3,):
        d = np.broadcast_to(d.reshape(1, 3), o.shape)
    if d.shape != o.shape:
        raise ValueError(f"directions must have shape {o.shape} (or (1, 3)), got {d.shape}")
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d))):
        raise ValueError("origins and directions must be finite")
    if np.any(np.einsum("ij,ij->i", d, d) == 0.0):
        raise ValueError("directions must be non-zero")
    return o, d


def _check_transform(transform) -> Tuple[np.ndarray, np.ndarray, float]:
    """Split a similarity transform (rotation * uniform scale + translation)."""
    T = np.asarray(transform, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"transform must be a finite 4x4 matrix, got shape {T.shape}")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError("transform's last row must be [0, 0, 0, 1]")
    M = T[:3, :3]
    det = np.linalg.det(M)
    if det <= 0:
        raise ValueError("transform must keep orientation (positive determinant)")
    s = det ** (1.0 / 3.0)
    if not np.allclose((M / s).T @ (M / s), np.eye(3), atol=1e-6):
        raise ValueError("transform must be a rotation, a uniform scale and a translation")
    return M, T[:3, 3], float(s)


def random_pose(rng: np.random.Generator, translate: float = 0.0) -> np.ndarray:
    """A uniformly random rotation plus a translation uniform in ``[-translate, translate]^3``.

    Returns
    -------
    pose : (4, 4) float64 object-to-world transform.
    """
    rng = _as_rng(rng)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    pose = trimesh.transformations.quaternion_matrix(q)
    pose[:3, 3] = rng.uniform(-translate, translate, size=3) if translate > 0 else 0.0
    return pose


@dataclass(frozen=True, eq=False)
class Solid:
    """One built-in solid: a watertight mesh plus its exact geometry.

    Attributes
    ----------
    kind : str
        One of :data:`KINDS`.
    params : dict
        The closed-form parameters (world units), see :data:`PARAMS`.
    mesh : trimesh.Trimesh
        Watertight, consistently wound, outward normals, bounding box centred at the origin,
        axis of revolution along +Y. Carries its visuals (vertex colours or a texture).
    volume : float
        Closed-form volume.
    closed : bool
        The solid is a closed volume (all built-in kinds are).
    color : (4,) uint8
        Base RGBA colour.
    texture : str
        ``plain``, ``checker`` or ``stripes``.
    resolution : int
        Vertices per ring of the tessellation.
    deviation : float
        Upper bound of the distance between the mesh and the analytic surface (world units).
    """

    kind: str
    params: Dict[str, float]
    mesh: trimesh.Trimesh = field(repr=False)
    volume: float
    closed: bool
    color: np.ndarray = field(repr=False)
    texture: str = "plain"
    resolution: int = 96
    deviation: float = 0.0
    _shape: Any = field(default=None, repr=False)

    def __reduce__(self):
        # the analytic shape holds closures; rebuild it from the parameters on unpickling
        return (_rebuild, (self.kind, dict(self.params), self.mesh, self.volume, self.closed,
                           np.array(self.color), self.texture, self.resolution,
                           self.deviation))

    # ------------------------------------------------------------------ properties
    @property
    def half_extents(self) -> np.ndarray:
        """(3,) float64 half-sizes of the analytic bounding box."""
        return np.array(self._shape.half_extents, dtype=np.float64)

    @property
    def size(self) -> float:
        """Largest side of the analytic bounding box (the unit of relative errors)."""
        return 2.0 * float(np.max(self.half_extents))

    def describe(self) -> Dict[str, Any]:
        """JSON-friendly record of the solid (for sample metadata)."""
        return {"kind": self.kind, "params": dict(self.params), "volume": self.volume,
                "closed": self.closed, "color": [int(c) for c in self.color],
                "texture": self.texture, "resolution": self.resolution,
                "faces": int(len(self.mesh.faces)), "size": self.size,
                "deviation": self.deviation}

    def mesh_at(self, pose=None) -> trimesh.Trimesh:
        """A copy of the mesh moved by ``pose`` (4x4 object-to-world), visuals kept."""
        m = self.mesh.copy()
        if pose is not None:
            _check_transform(pose)
            m.apply_transform(np.asarray(pose, dtype=np.float64))
        return m

    # ------------------------------------------------------------------ ray queries
    def _local(self, origins, directions, transform):
        """Rays in the solid's frame (the ray parameter is unchanged), plus the scale of
        the transform and the world length of each direction."""
        o, d = _check_rays(origins, directions)
        dn_world = np.sqrt(np.einsum("ij,ij->i", d, d))
        scale = 1.0
        if transform is not None:
            M, t, scale = _check_transform(transform)
            Minv_T = np.linalg.inv(M).T
            o = (o - t) @ Minv_T
            d = d @ Minv_T
        return np.ascontiguousarray(o), np.ascontiguousarray(d), scale, dn_world

    def _segments(self, o, d):
        """Sorted candidate parameters and the inside flag of each sub-interval.

        Returns
        -------
        T : (n, m) float64 sorted ray parameters (>= 0; column 0 is the origin)
        P : (n, m) int piece index of each parameter (-1 for padding / origin)
        inside : (n, m - 1) bool, membership of the midpoint of ``[T[:, k], T[:, k+1]]``
        """
        shape = self._shape
        dd = np.einsum("ij,ij->i", d, d)
        t0 = -np.einsum("ij,ij->i", o, d) / dd
        os_ = o + t0[:, None] * d
        cols, pids = [np.zeros((o.shape[0], 1))], [np.array([-1])]
        for k, piece in enumerate(shape.pieces):
            r = piece.roots(os_, d)
            cols.append(r + t0[:, None])
            pids.append(np.full(r.shape[1], k))
        T = np.concatenate(cols, axis=1)
        pid = np.concatenate(pids)
        ok = np.isfinite(T) & (T > 0.0)
        T = np.where(ok, T, 0.0)
        P = np.where(ok, pid[None, :], -1)
        order = np.argsort(T, axis=1, kind="stable")
        T = np.take_along_axis(T, order, axis=1)
        P = np.take_along_axis(P, order, axis=1)
        mids = 0.5 * (T[:, 1:] + T[:, :-1])
        pts = o[:, None, :] + mids[:, :, None] * d[:, None, :]
        inside = shape.inside(pts.reshape(-1, 3)).reshape(mids.shape)
        return T, P, inside

    def thickness(self, origins, directions, transform=None) -> np.ndarray:
        """Closed-form length of each ray's path inside the material.

        Only the part of the ray with parameter ``t >= 0`` counts; hollows (the inside of a
        tube, cup, bowl or shell) do not.

        Parameters
        ----------
        origins : (n, 3) float
        directions : (n, 3) float (or (1, 3)); need not be unit vectors.
        transform : (4, 4) float, optional
            Object-to-world pose (rotation, uniform scale, translation) of the solid; rays
            are then given in world coordinates and lengths are returned in world units.

        Returns
        -------
        thickness : (n,) float64
        """
        o, d, _, dn_world = self._local(origins, directions, transform)
        out = np.zeros(o.shape[0])
        # lengths are measured in the ray parameter, times |d| in world units
        for s in range(0, o.shape[0], _CHUNK):
            sl = slice(s, s + _CHUNK)
            T, _, inside = self._segments(o[sl], d[sl])
            out[sl] = np.sum(np.diff(T, axis=1) * inside, axis=1) * dn_world[sl]
        return out

    def _crossings(self, o, d, min_cos):
        """Per ray: an integer signature of the ordered pieces where membership changes,
        the number of changes and whether every change has |cos| >= min_cos."""
        T, P, inside = self._segments(o, d)
        n, m1 = inside.shape
        dn = np.sqrt(np.einsum("ij,ij->i", d, d))
        L = np.diff(T, axis=1)
        valid = L * dn[:, None] > 1e-9 * self.size
        idx = np.where(valid, np.arange(m1)[None, :], 0)
        idx = np.maximum.accumulate(idx, axis=1)
        ff = np.take_along_axis(inside, idx, axis=1)
        change = np.zeros((n, m1), dtype=bool)
        change[:, 1:] = ff[:, 1:] != ff[:, :-1]
        # a change between segment k-1 and k happens at T[:, k] on piece P[:, k]
        Tc, Pc = T[:, :m1], P[:, :m1]
        digit = np.clip(np.cumsum(change, axis=1) - 1, 0, _MAX_DIGITS - 1)
        sig = np.sum(np.where(change, (Pc + 2).astype(np.int64) * (_BASE ** digit), 0), axis=1)
        count = change.sum(axis=1)
        cos_ok = np.ones(n, dtype=bool)
        if min_cos > 0:
            rows, cols = np.nonzero(change)
            if rows.size:
                p = o[rows] + Tc[rows, cols, None] * d[rows]
                g = np.zeros_like(p)
                pc = Pc[rows, cols]
                for k, piece in enumerate(self._shape.pieces):
                    sel = pc == k
                    if np.any(sel):
                        g[sel] = piece.grad(p[sel])
                gn = np.linalg.norm(g, axis=1)
                with np.errstate(all="ignore"):
                    c = np.abs(np.einsum("ij,ij->i", g, d[rows])) / (gn * dn[rows])
                bad = ~(c >= min_cos)
                cos_ok[rows[bad]] = False
        # the first segment's state decides whether the origin is inside (then no offsets
        # make sense as a comparison of crossings alone)
        sig = sig * 2 + ff[:, 0].astype(np.int64)
        return sig, count, cos_ok

    def interior_mask(self, origins, directions, margin: float, transform=None,
                      min_cos: float = MIN_COS, hits_only: bool = True) -> np.ndarray:
        """Rays that stay clear of silhouettes, sharp edges, tangencies and grazing hits.

        A ray is interior when every ray parallel to it at lateral offset ``margin`` or
        ``margin / 2`` (16 directions) crosses the same surfaces in the same order, and it
        meets every surface it crosses at ``|cos(angle to the normal)| >= min_cos``. On these
        rays a mesh within ``deviation`` of the surface gives a thickness within about
        ``2 * deviation / min_cos`` of the closed form.

        Parameters
        ----------
        origins, directions : (n, 3) float
        margin : float
            World units (e.g. ``0.01 * solid.size``).
        transform : (4, 4) float, optional
            Object-to-world pose, as in :meth:`thickness`.
        min_cos : float
        hits_only : bool
            Only rays that cross the solid (default); otherwise clear misses count too.

        Returns
        -------
        mask : (n,) bool
        """
        if not (np.isfinite(margin) and margin > 0):
            raise ValueError(f"margin must be a positive number, got {margin!r}")
        o, d, scale, _ = self._local(origins, directions, transform)
        margin = margin / scale
        out = np.zeros(o.shape[0], dtype=bool)
        ang1 = 2 * math.pi * np.arange(8) / 8
        offsets = [(margin, a) for a in ang1] + [(margin / 2, a + math.pi / 8) for a in ang1]
        for s in range(0, o.shape[0], _CHUNK):
            sl = slice(s, s + _CHUNK)
            oo, dd = o[sl], d[sl]
            sig0, count, ok = self._crossings(oo, dd, min_cos)
            if hits_only:
                ok &= count > 0
            du = dd / np.linalg.norm(dd, axis=1, keepdims=True)
            helper = np.eye(3)[np.argmin(np.abs(du), axis=1)]
            u = np.cross(du, helper)
            u /= np.linalg.norm(u, axis=1, keepdims=True)
            v = np.cross(du, u)
            for rad, a in offsets:
                if not np.any(ok):
                    break
                sel = np.nonzero(ok)[0]
                shift = rad * (math.cos(a) * u[sel] + math.sin(a) * v[sel])
                sig, _, _ = self._crossings(oo[sel] + shift, dd[sel], 0.0)
                ok[sel[sig != sig0[sel]]] = False
            out[sl] = ok
        return out


def _rebuild(kind, params, mesh, volume, closed, color, texture, resolution, deviation):
    color.setflags(write=False)
    return Solid(kind=kind, params=params, mesh=mesh, volume=volume, closed=closed, color=color,
                 texture=texture, resolution=resolution, deviation=deviation,
                 _shape=geo.build_shape(kind, params))


def make_solid(kind: str, rng, resolution: Union[int, str] = "data", color=None,
               texture: Optional[str] = None, walls=None, **params) -> Solid:
    """Build one built-in solid.

    Parameters
    ----------
    kind : str
        One of :data:`KINDS`.
    rng : numpy.random.Generator or int
        Draws every parameter, the colour and the texture that are not given.
    resolution : int or {'data', 'fine'}
        Vertices per ring around the axis (arcs use the same angular step).
    color : (4,) or (3,) uint8, optional
    texture : {'plain', 'checker', 'stripes'}, optional
    walls : str or (2,) float, optional
        Range of the hollow kinds' (tube, cup, bowl, shell) wall thickness drawn when
        ``thickness`` is not given, as fractions of the radius: a name of
        :data:`WALL_PRESETS` (``"thin"``: 2-10 %) or ``(lo, hi)`` with ``0 < lo <= hi < 1``.
        Default: the per-kind ranges of :data:`WALLS` (6-40 %). The same draws are made
        either way, so the other parameters do not change with it.
    **params : float
        Closed-form parameters (see :data:`PARAMS`), e.g. ``radius=0.4``.

    Returns
    -------
    Solid
    """
    if kind not in KINDS:
        raise ValueError(f"unknown solid kind {kind!r}; expected one of {KINDS}")
    rng = _as_rng(rng)
    segments = _resolve_resolution(resolution)
    values = geo.sample_params(kind, rng, params, walls=walls)
    shape = geo.build_shape(kind, values)
    if color is None:
        color = _mesh.random_color(rng)
    color = np.asarray(color, dtype=np.uint8).reshape(-1)
    if color.shape == (3,):
        color = np.append(color, np.uint8(255))
    if color.shape != (4,):
        raise ValueError(f"color must be RGB or RGBA, got shape {color.shape}")
    if texture is None:
        texture = str(rng.choice(_mesh.TEXTURES, p=[0.4, 0.3, 0.3]))
    if texture not in _mesh.TEXTURES:
        raise ValueError(f"unknown texture {texture!r}; expected one of {_mesh.TEXTURES}")

    if kind == "box":
        mesh = _mesh.box_mesh(shape.half_extents)
        deviation = 0.0
    else:
        ref = shape.half_extents[0]  # largest distance from the axis
        size = 2.0 * max(shape.half_extents)
        mesh = _mesh.revolve(geo.sample_profile(shape.chains, segments, ref, size / 8.0),
                             segments)
        deviation = (_mesh.ring_deviation(ref, segments)
                     + geo.arc_deviation(shape.chains, segments, ref))
    _mesh.apply_visuals(mesh, color, texture, rng, shape.half_extents)
    color.setflags(write=False)
    return Solid(kind=kind, params=values, mesh=mesh, volume=float(shape.volume), closed=True,
                 color=color, texture=texture, resolution=segments, deviation=float(deviation),
                 _shape=shape)


def random_solid(rng, kinds: Sequence[str] = KINDS, resolution: Union[int, str] = "data",
                 **kwargs) -> Solid:
    """A solid of a kind drawn uniformly from ``kinds``, with random parameters."""
    rng = _as_rng(rng)
    kinds = tuple(kinds)
    if not kinds:
        raise ValueError("kinds must not be empty")
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        raise ValueError(f"unknown solid kind(s) {bad}; expected some of {KINDS}")
    kind = kinds[int(rng.integers(len(kinds)))]
    return make_solid(kind, rng, resolution=resolution, **kwargs)
