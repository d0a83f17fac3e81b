"""Closed-form geometry of the built-in solids: surfaces ("pieces"), inside tests, profiles.

Every solid lives in its own frame: bounding box centred at the origin, axis of
revolution (where there is one) along +Y. A solid is described by

* ``pieces``: the analytic surfaces that bound it (planes, cylinders, spheres, a cone, a
  torus). Each piece gives the ray parameters where a ray meets it and its (unnormalised)
  gradient, i.e. an outward or inward normal direction.
* ``inside(points)``: exact point membership (closed set).
* ``profile``: chains of lines and circular arcs in the ``(r, y)`` half-plane that the
  mesher revolves about the Y axis (not for the box).

Thickness along a ray is then computed generically (see :mod:`._core`): all candidate
parameters of all pieces are sorted, and the length of every sub-interval whose midpoint
lies inside the solid is summed. Extra candidates never change the result, so a piece may
report roots that do not lie on the solid's boundary (e.g. the part of an infinite cylinder
beyond a cap).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

# ---------------------------------------------------------------------------- root helpers


def _quadratic(a, b, c) -> np.ndarray:
    """Real roots of ``a t^2 + 2 b t + c = 0`` per ray.

    Parameters
    ----------
    a, b, c : (n,) float64

    Returns
    -------
    roots : (n, 2) float64, NaN where there is no real root.
    """
    out = np.full((a.shape[0], 2), np.nan)
    with np.errstate(all="ignore"):
        disc = b * b - a * c
        sq = np.sqrt(np.where(disc >= 0.0, disc, np.nan))
        q = -(b + np.copysign(sq, b))
        lin = np.abs(a) <= 1e-14 * (np.abs(b) + np.abs(c) + 1e-300)
        t1 = np.where(lin, -c / (2.0 * b), q / a)
        t2 = np.where(lin, np.nan, c / q)
    out[:, 0] = t1
    out[:, 1] = t2
    return out


def _quartic_depressed(p, q, r) -> np.ndarray:
    """Candidate real roots of ``t^4 + p t^2 + q t + r = 0`` per ray.

    Companion-matrix eigenvalues (batched LAPACK), then two Newton steps on each real
    part. Both the raw real parts and the polished values are returned: surplus
    candidates are harmless to the interval summation, missing ones are not.

    Returns
    -------
    roots : (n, 8) float64
    """
    n = p.shape[0]
    comp = np.zeros((n, 4, 4))
    comp[:, 1, 0] = 1.0
    comp[:, 2, 1] = 1.0
    comp[:, 3, 2] = 1.0
    comp[:, 0, 3] = -r
    comp[:, 1, 3] = -q
    comp[:, 2, 3] = -p
    ev = np.linalg.eigvals(comp) if n else np.zeros((0, 4), dtype=complex)
    t = ev.real.copy()
    raw = t.copy()
    pp, qq, rr = p[:, None], q[:, None], r[:, None]
    with np.errstate(all="ignore"):
        for _ in range(3):
            t2 = t * t
            f = (t2 + pp) * t2 + qq * t + rr
            df = 4.0 * t2 * t + 2.0 * pp * t + qq
            step = f / df
            t = np.where(np.isfinite(step) & (np.abs(step) < 1.0), t - step, t)
    return np.concatenate([raw, t], axis=1)


# ---------------------------------------------------------------------------- pieces


@dataclass(frozen=True)
class Piece:
    """One analytic surface. ``roots(o, d)`` -> (n, k); ``grad(p)`` -> (n, 3)."""

    name: str
    roots: Callable[[np.ndarray, np.ndarray], np.ndarray]
    grad: Callable[[np.ndarray], np.ndarray]


def plane(axis: int, value: float, name: str) -> Piece:
    def roots(o, d):
        with np.errstate(all="ignore"):
            t = (value - o[:, axis]) / d[:, axis]
        return t[:, None]

    def grad(p):
        g = np.zeros_like(p)
        g[:, axis] = 1.0
        return g

    return Piece(name, roots, grad)


def cylinder_y(radius: float, name: str) -> Piece:
    """Infinite cylinder ``x^2 + z^2 = radius^2``."""

    def roots(o, d):
        a = d[:, 0] ** 2 + d[:, 2] ** 2
        b = o[:, 0] * d[:, 0] + o[:, 2] * d[:, 2]
        c = o[:, 0] ** 2 + o[:, 2] ** 2 - radius * radius
        return _quadratic(a, b, c)

    def grad(p):
        g = p.copy()
        g[:, 1] = 0.0
        return g

    return Piece(name, roots, grad)


def sphere_y(center_y: float, radius: float, name: str) -> Piece:
    """Sphere of ``radius`` centred at ``(0, center_y, 0)``."""

    def roots(o, d):
        oc = o.copy()
        oc[:, 1] -= center_y
        a = np.einsum("ij,ij->i", d, d)
        b = np.einsum("ij,ij->i", oc, d)
        c = np.einsum("ij,ij->i", oc, oc) - radius * radius
        return _quadratic(a, b, c)

    def grad(p):
        g = p.copy()
        g[:, 1] -= center_y
        return g

    return Piece(name, roots, grad)


def cone_y(apex_y: float, slope: float, name: str) -> Piece:
    """Double cone ``x^2 + z^2 = slope^2 (apex_y - y)^2``."""
    k2 = slope * slope

    def roots(o, d):
        w0 = apex_y - o[:, 1]
        a = d[:, 0] ** 2 + d[:, 2] ** 2 - k2 * d[:, 1] ** 2
        b = o[:, 0] * d[:, 0] + o[:, 2] * d[:, 2] + k2 * w0 * d[:, 1]
        c = o[:, 0] ** 2 + o[:, 2] ** 2 - k2 * w0 * w0
        return _quadratic(a, b, c)

    def grad(p):
        g = p.copy()
        g[:, 1] = k2 * (apex_y - p[:, 1])
        return g

    return Piece(name, roots, grad)


def torus_y(major: float, minor: float, name: str) -> Piece:
    """Torus about the Y axis: ``(sqrt(x^2 + z^2) - major)^2 + y^2 = minor^2``."""
    scale = major + minor

    def roots(o, d):
        # work in units of the torus' outer radius, with the origin moved to the point of
        # the ray closest to the centre (unit direction), where the quartic is depressed
        dn = np.linalg.norm(d, axis=1)
        u = d / dn[:, None]
        t0 = -np.einsum("ij,ij->i", o, u)
        c = (o + t0[:, None] * u) / scale
        R, r = major / scale, minor / scale
        e = np.einsum("ij,ij->i", c, c) + R * R - r * r
        A = u[:, 0] ** 2 + u[:, 2] ** 2
        B = c[:, 0] * u[:, 0] + c[:, 2] * u[:, 2]
        C = c[:, 0] ** 2 + c[:, 2] ** 2
        out = np.full((o.shape[0], 8), np.nan)
        near = np.einsum("ij,ij->i", c, c) <= 1.0 + 1e-9  # the ray meets the bounding sphere
        if np.any(near):
            s = _quartic_depressed(2.0 * e[near] - 4.0 * R * R * A[near],
                                   -8.0 * R * R * B[near],
                                   e[near] ** 2 - 4.0 * R * R * C[near])
            out[near] = (s * scale + t0[near, None]) / dn[near, None]
        return out

    def grad(p):
        rho = np.sqrt(p[:, 0] ** 2 + p[:, 2] ** 2)
        with np.errstate(all="ignore"):
            f = np.where(rho > 0, (rho - major) / rho, 0.0)
        return np.stack([p[:, 0] * f, p[:, 1], p[:, 2] * f], axis=1)

    return Piece(name, roots, grad)


# ---------------------------------------------------------------------------- profiles
# A profile chain is a list of segments: ("line", (r0, y0), (r1, y1)) or
# ("arc", (cr, cy), radius, angle0, angle1). Chains either run from the axis to the axis
# (open) or are closed loops. The material lies to the LEFT of the direction of travel in
# the (r, y) plane (r to the right, y up).


@dataclass(frozen=True)
class Chain:
    segments: Tuple[tuple, ...]
    closed: bool = False


def _rxz(p):
    return p[:, 0] ** 2 + p[:, 2] ** 2


@dataclass(frozen=True)
class Shape:
    """Analytic description of one solid in its own frame."""

    pieces: Tuple[Piece, ...]
    inside: Callable[[np.ndarray], np.ndarray]
    chains: Tuple[Chain, ...]          # empty for the box
    half_extents: Tuple[float, float, float]
    volume: float


def _tol(*lengths) -> float:
    # tolerance of the inside tests: relative to the solid's scale (keeps the tests closed sets
    # robust against roundoff at exact boundary points; the sums only use midpoints)
    return 1e-12 * max(lengths)


def box_shape(width, height, depth) -> Shape:
    a, b, c = width / 2.0, height / 2.0, depth / 2.0
    eps = _tol(a, b, c)
    pieces = (plane(0, -a, "x-"), plane(0, a, "x+"), plane(1, -b, "y-"), plane(1, b, "y+"),
              plane(2, -c, "z-"), plane(2, c, "z+"))

    def inside(p):
        return (np.abs(p[:, 0]) <= a + eps) & (np.abs(p[:, 1]) <= b + eps) & \
            (np.abs(p[:, 2]) <= c + eps)

    return Shape(pieces, inside, (), (a, b, c), width * height * depth)


def sphere_shape(radius) -> Shape:
    R = radius
    eps = _tol(R)

    def inside(p):
        return np.einsum("ij,ij->i", p, p) <= (R + eps) ** 2

    chain = Chain((("arc", (0.0, 0.0), R, -math.pi / 2, math.pi / 2),))
    return Shape((sphere_y(0.0, R, "sphere"),), inside, (chain,), (R, R, R),
                 4.0 / 3.0 * math.pi * R ** 3)


def cylinder_shape(radius, height) -> Shape:
    R, h = radius, height / 2.0
    eps = _tol(R, h)

    def inside(p):
        return (_rxz(p) <= (R + eps) ** 2) & (np.abs(p[:, 1]) <= h + eps)

    chain = Chain((("line", (0.0, -h), (R, -h)), ("line", (R, -h), (R, h)),
                   ("line", (R, h), (0.0, h))))
    return Shape((cylinder_y(R, "side"), plane(1, -h, "bottom"), plane(1, h, "top")), inside,
                 (chain,), (R, h, R), math.pi * R * R * height)


def cone_shape(radius, height) -> Shape:
    R, h = radius, height / 2.0
    k = R / height
    eps = _tol(R, h)

    def inside(p):
        w = np.maximum(h - p[:, 1], 0.0)
        return (np.abs(p[:, 1]) <= h + eps) & (np.sqrt(_rxz(p)) <= k * w + eps)

    chain = Chain((("line", (0.0, -h), (R, -h)), ("line", (R, -h), (0.0, h))))
    return Shape((cone_y(h, k, "side"), plane(1, -h, "bottom")), inside, (chain,), (R, h, R),
                 math.pi * R * R * height / 3.0)


def torus_shape(major_radius, minor_radius) -> Shape:
    R, r = major_radius, minor_radius
    eps = _tol(R, r)

    def inside(p):
        rho = np.sqrt(_rxz(p))
        return (rho - R) ** 2 + p[:, 1] ** 2 <= (r + eps) ** 2

    chain = Chain((("arc", (R, 0.0), r, 0.0, 2 * math.pi),), closed=True)
    return Shape((torus_y(R, r, "torus"),), inside, (chain,), (R + r, r, R + r),
                 2.0 * math.pi ** 2 * R * r * r)


def capsule_shape(radius, length) -> Shape:
    r, h = radius, length / 2.0
    eps = _tol(r, h)

    def inside(p):
        y = np.clip(p[:, 1], -h, h)
        return _rxz(p) + (p[:, 1] - y) ** 2 <= (r + eps) ** 2

    chain = Chain((("arc", (0.0, -h), r, -math.pi / 2, 0.0), ("line", (r, -h), (r, h)),
                   ("arc", (0.0, h), r, 0.0, math.pi / 2)))
    pieces = (cylinder_y(r, "side"), sphere_y(-h, r, "bottom"), sphere_y(h, r, "top"))
    return Shape(pieces, inside, (chain,), (r, h + r, r),
                 math.pi * r * r * length + 4.0 / 3.0 * math.pi * r ** 3)


def tube_shape(radius, thickness, height) -> Shape:
    R, Ri, h = radius, radius - thickness, height / 2.0
    eps = _tol(R, h)

    def inside(p):
        q = _rxz(p)
        return (q <= (R + eps) ** 2) & (q >= (Ri - eps) ** 2) & (np.abs(p[:, 1]) <= h + eps)

    chain = Chain((("line", (Ri, -h), (R, -h)), ("line", (R, -h), (R, h)),
                   ("line", (R, h), (Ri, h)), ("line", (Ri, h), (Ri, -h))), closed=True)
    pieces = (cylinder_y(R, "outer"), cylinder_y(Ri, "inner"), plane(1, -h, "bottom"),
              plane(1, h, "top"))
    return Shape(pieces, inside, (chain,), (R, h, R), math.pi * (R * R - Ri * Ri) * height)


def cup_shape(radius, thickness, bottom, height) -> Shape:
    R, Ri, h = radius, radius - thickness, height / 2.0
    yb = -h + bottom
    eps = _tol(R, h)

    def inside(p):
        q = _rxz(p)
        y = p[:, 1]
        solid = (q <= (R + eps) ** 2) & (np.abs(y) <= h + eps)
        hollow = (q < (Ri - eps) ** 2) & (y > yb + eps)
        return solid & ~hollow

    chain = Chain((("line", (0.0, -h), (R, -h)), ("line", (R, -h), (R, h)),
                   ("line", (R, h), (Ri, h)), ("line", (Ri, h), (Ri, yb)),
                   ("line", (Ri, yb), (0.0, yb))))
    pieces = (cylinder_y(R, "outer"), cylinder_y(Ri, "inner"), plane(1, -h, "bottom"),
              plane(1, h, "rim"), plane(1, yb, "floor"))
    volume = math.pi * R * R * height - math.pi * Ri * Ri * (height - bottom)
    return Shape(pieces, inside, (chain,), (R, h, R), volume)


def bowl_shape(radius, thickness) -> Shape:
    R, Ri = radius, radius - thickness
    c = R / 2.0  # sphere centre and rim plane; the bowl spans y in [-R/2, R/2]
    eps = _tol(R)

    def inside(p):
        q = _rxz(p) + (p[:, 1] - c) ** 2
        return (q <= (R + eps) ** 2) & (q >= (Ri - eps) ** 2) & (p[:, 1] <= c + eps)

    chain = Chain((("arc", (0.0, c), R, -math.pi / 2, 0.0), ("line", (R, c), (Ri, c)),
                   ("arc", (0.0, c), Ri, 0.0, -math.pi / 2)))
    pieces = (sphere_y(c, R, "outer"), sphere_y(c, Ri, "inner"), plane(1, c, "rim"))
    return Shape(pieces, inside, (chain,), (R, R / 2.0, R),
                 2.0 / 3.0 * math.pi * (R ** 3 - Ri ** 3))


def shell_shape(radius, thickness) -> Shape:
    R, Ri = radius, radius - thickness
    eps = _tol(R)

    def inside(p):
        q = np.einsum("ij,ij->i", p, p)
        return (q <= (R + eps) ** 2) & (q >= (Ri - eps) ** 2)

    chains = (Chain((("arc", (0.0, 0.0), R, -math.pi / 2, math.pi / 2),)),
              Chain((("arc", (0.0, 0.0), Ri, math.pi / 2, -math.pi / 2),)))
    pieces = (sphere_y(0.0, R, "outer"), sphere_y(0.0, Ri, "inner"))
    return Shape(pieces, inside, chains, (R, R, R), 4.0 / 3.0 * math.pi * (R ** 3 - Ri ** 3))


# ---------------------------------------------------------------------------- parameters
# Random proportions at a base scale of about 1 (largest side 0.2 to 1.2 world units).


def _u(rng, lo, hi) -> float:
    return float(rng.uniform(lo, hi))


#: Default wall thickness of the hollow kinds, as a range of fractions of their radius.
WALLS: Dict[str, Tuple[float, float]] = {"tube": (0.1, 0.4), "cup": (0.08, 0.3),
                                         "bowl": (0.06, 0.35), "shell": (0.06, 0.35)}

#: Named wall ranges for :func:`thickgen.solids.make_solid`'s ``walls``: ``"thin"`` is the
#: walls of real containers (cups, mugs, bowls: 2-10 % of the radius).
WALL_PRESETS: Dict[str, Tuple[float, float]] = {"thin": (0.02, 0.1)}


def resolve_walls(walls) -> Optional[Tuple[float, float]]:
    """``None`` (the per-kind defaults of :data:`WALLS`), a preset name of
    :data:`WALL_PRESETS` or a ``(lo, hi)`` range with ``0 < lo <= hi < 1`` -> the range."""
    if walls is None:
        return None
    if isinstance(walls, str):
        if walls not in WALL_PRESETS:
            raise ValueError(f"unknown walls preset {walls!r}; expected one of "
                             f"{sorted(WALL_PRESETS)} or a (lo, hi) range")
        return WALL_PRESETS[walls]
    try:
        lo, hi = (float(w) for w in walls)
    except (TypeError, ValueError):
        raise ValueError(f"walls must be a preset name or a (lo, hi) range of fractions of "
                         f"the radius, got {walls!r}") from None
    if not (0.0 < lo <= hi < 1.0):
        raise ValueError(f"walls range must satisfy 0 < lo <= hi < 1, got {walls!r}")
    return lo, hi


def _sample_params(kind: str, rng: np.random.Generator, given: Dict[str, float],
                   walls: Optional[Tuple[float, float]] = None) -> Dict[str, float]:
    """Fill in the parameters of ``kind`` not in ``given`` (in a fixed order, so that the
    same seed and the same given parameters always draw the same values). ``walls``
    replaces the hollow kinds' wall range (fractions of the radius); it takes the same
    draws, so every other parameter is the same as with the default range."""
    g = dict(given)
    wlo, whi = walls if walls is not None else WALLS.get(kind, (0.0, 0.0))

    def take(name, draw):
        if name not in g:
            g[name] = draw()
        return g[name]

    if kind == "box":
        for n in ("width", "height", "depth"):
            take(n, lambda: _u(rng, 0.2, 1.0))
    elif kind == "sphere":
        take("radius", lambda: _u(rng, 0.25, 0.5))
    elif kind in ("cylinder", "cone"):
        take("radius", lambda: _u(rng, 0.12, 0.5))
        take("height", lambda: _u(rng, 0.2, 1.0))
    elif kind == "torus":
        R = take("major_radius", lambda: _u(rng, 0.25, 0.45))
        take("minor_radius", lambda: R * _u(rng, 0.15, 0.6))
    elif kind == "capsule":
        take("radius", lambda: _u(rng, 0.1, 0.35))
        take("length", lambda: _u(rng, 0.1, 0.8))
    elif kind == "tube":
        R = take("radius", lambda: _u(rng, 0.15, 0.5))
        take("thickness", lambda: R * _u(rng, wlo, whi))
        take("height", lambda: _u(rng, 0.2, 1.0))
    elif kind == "cup":
        R = take("radius", lambda: _u(rng, 0.15, 0.45))
        take("thickness", lambda: R * _u(rng, wlo, whi))
        H = take("height", lambda: _u(rng, 0.25, 1.0))
        take("bottom", lambda: H * _u(rng, 0.05, 0.2))
    elif kind in ("bowl", "shell"):
        R = take("radius", lambda: _u(rng, 0.25, 0.5))
        take("thickness", lambda: R * _u(rng, wlo, whi))
    return g


PARAMS: Dict[str, Tuple[str, ...]] = {
    "box": ("width", "height", "depth"),
    "sphere": ("radius",),
    "cylinder": ("radius", "height"),
    "cone": ("radius", "height"),
    "torus": ("major_radius", "minor_radius"),
    "capsule": ("radius", "length"),
    "tube": ("radius", "thickness", "height"),
    "cup": ("radius", "thickness", "bottom", "height"),
    "bowl": ("radius", "thickness"),
    "shell": ("radius", "thickness"),
}

_BUILDERS = {
    "box": box_shape, "sphere": sphere_shape, "cylinder": cylinder_shape, "cone": cone_shape,
    "torus": torus_shape, "capsule": capsule_shape, "tube": tube_shape, "cup": cup_shape,
    "bowl": bowl_shape, "shell": shell_shape,
}


def check_params(kind: str, params: Dict[str, float]) -> None:
    """Raise ``ValueError`` naming the kind and the parameter when ``params`` is invalid."""
    names = PARAMS[kind]
    unknown = sorted(set(params) - set(names))
    if unknown:
        raise ValueError(f"solid {kind!r}: unknown parameter(s) {unknown}; "
                         f"expected {list(names)}")
    for n in names:
        v = params.get(n)
        if v is None or not np.isfinite(v) or v <= 0:
            raise ValueError(f"solid {kind!r}: parameter {n!r} must be a positive finite "
                             f"number, got {v!r}")
    if kind == "torus" and not params["minor_radius"] < params["major_radius"]:
        raise ValueError(f"solid 'torus': minor_radius ({params['minor_radius']}) must be "
                         f"smaller than major_radius ({params['major_radius']})")
    if kind in ("tube", "cup", "bowl", "shell") and not params["thickness"] < params["radius"]:
        raise ValueError(f"solid {kind!r}: thickness ({params['thickness']}) must be smaller "
                         f"than radius ({params['radius']})")
    if kind == "cup" and not params["bottom"] < params["height"]:
        raise ValueError(f"solid 'cup': bottom ({params['bottom']}) must be smaller than "
                         f"height ({params['height']})")


def build_shape(kind: str, params: Dict[str, float]) -> Shape:
    return _BUILDERS[kind](**{n: float(params[n]) for n in PARAMS[kind]})


def sample_params(kind: str, rng: np.random.Generator, given: Dict[str, float],
                  walls=None) -> Dict[str, float]:
    unknown = sorted(set(given) - set(PARAMS[kind]))
    if unknown:
        raise ValueError(f"solid {kind!r}: unknown parameter(s) {unknown}; "
                         f"expected {list(PARAMS[kind])}")
    g = {k: float(v) for k, v in given.items()}
    out = _sample_params(kind, rng, g, resolve_walls(walls))
    out = {n: float(out[n]) for n in PARAMS[kind]}
    check_params(kind, out)
    return out


def _arc_steps(sweep: float, radius: float, segments: int, ref_radius: float) -> int:
    """Number of chords for an arc: the angular step is ``2 pi / segments`` scaled by
    ``sqrt(ref_radius / radius)`` (same chord deviation as the ring of radius
    ``ref_radius``), and at most ``pi / 8``."""
    step = 2.0 * math.pi / segments * math.sqrt(max(ref_radius / radius, 1.0))
    step = min(step, math.pi / 8.0)
    return max(2, int(math.ceil(abs(sweep) / step - 1e-9)))


def sample_profile(chains: Sequence[Chain], segments: int, ref_radius: float,
                   max_edge: float) -> List[Tuple[np.ndarray, bool]]:
    """Turn profile chains into polylines, straddling arcs.

    Arcs are split into equal steps (see :func:`_arc_steps`) and their points are pushed
    out from the arc centre by ``2 / (1 + cos(step / 2))``, so that the chords lie half
    inside and half outside the true arc (max deviation
    ``radius * (1 - cos(step/2)) / (1 + cos(step/2))`` either way instead of twice that on
    one side). Lines are exact; they are split into pieces no longer than ``max_edge`` (for
    well-shaped triangles, which smooth shading and texturing prefer). Where a line meets
    an arc it takes the arc's (pushed) end point.

    Returns
    -------
    list of (points (k, 2) float64, closed bool)
        One polyline per chain; see :func:`arc_deviation` for the resulting error bound.
    """
    out = []
    for chain in chains:
        parts = []
        for seg in chain.segments:
            if seg[0] == "line":
                p0, p1 = np.asarray(seg[1], np.float64), np.asarray(seg[2], np.float64)
                k = max(1, int(math.ceil(np.linalg.norm(p1 - p0) / max_edge - 1e-9)))
                w = np.arange(k + 1)[:, None] / k
                pts = p0 * (1.0 - w) + p1 * w
                pts[0], pts[-1] = p0, p1
                parts.append((False, pts))
            else:
                _, (cr, cy), rad, a0, a1 = seg
                k = _arc_steps(a1 - a0, rad, segments, ref_radius)
                step = (a1 - a0) / k
                push = 2.0 / (1.0 + math.cos(step / 2.0))
                ang = a0 + step * np.arange(k + 1)
                pts = np.stack([cr + rad * push * np.cos(ang), cy + rad * push * np.sin(ang)], 1)
                # points meant to be on the axis stay exactly on it
                pts[np.abs(pts[:, 0]) < 1e-12 * max(rad, 1.0), 0] = 0.0
                parts.append((True, pts))
        pts = [parts[0][1]]
        for i in range(1, len(parts)):
            is_arc, p = parts[i]
            prev_arc = parts[i - 1][0]
            if is_arc and not prev_arc:
                pts[-1] = pts[-1][:-1]  # the arc's first point replaces the line's end
                pts.append(p)
            else:
                pts.append(p[1:])
        poly = np.concatenate(pts, axis=0)
        if chain.closed:
            first_arc, last_arc = parts[0][0], parts[-1][0]
            if first_arc and not last_arc:
                poly = poly[:-1]
            elif not first_arc and last_arc:
                poly[0] = poly[-1]
                poly = poly[:-1]
            else:
                poly = poly[:-1]
        out.append((poly, chain.closed))
    return out


def arc_deviation(chains: Sequence[Chain], segments: int, ref_radius: float) -> float:
    """Largest distance between a straddled arc polygon and its arc (world units)."""
    dev = 0.0
    for chain in chains:
        for seg in chain.segments:
            if seg[0] == "arc":
                _, _, rad, a0, a1 = seg
                k = _arc_steps(a1 - a0, rad, segments, ref_radius)
                c = math.cos(abs(a1 - a0) / k / 2.0)
                dev = max(dev, rad * (1.0 - c) / (1.0 + c))
    return dev
