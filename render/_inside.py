"""Winding-number inside rule for bodies that are not closed (private to :mod:`render`).

A body that stays open after the repairs of :mod:`render._prepare` (a scan with holes in
its base, walls modelled with thickness but open along a rim, a nearly closed fuselage) is
judged once per model by the generalised winding number ``w`` (Jacobson et al. 2013) of
all open bodies together (:func:`judge_open_bodies`):

* **surface test**: at points just behind and just in front of area-sampled faces (offset
  ``1e-3`` x the body's size along the face normal), a closed-in-intent surface has ``w``
  close to an integer on both sides: 1 behind and 0 in front (2 and 1 on a face inside
  another of overlapping parts; 0 / -1: the body is inside out and is flipped); a sheet
  or a single-surface lamp shade has about +-1/2 on either side (samples with integers on
  both sides but no jump of 1, where the offset crossed a thin part, are left out);
* **opening test** (:func:`opening_samples`): on the fans that close each chain of boundary
  edges, the largest distance from the boundary at which ``w`` is still ambiguous
  (``1/4 < |w| < 3/4``), / the body's size, must be at most ``MAX_OPENING`` (0.095). A
  hole of radius r, or a vase's mouth, is ambiguous across its whole span (depth ~ r); a
  narrow gap between openings that face each other (a wall open along its rim, a hole
  through both sides of a thin wall, parts with gaps) only in a band as wide as the gap;
* **mouth test** (:func:`rim_shape`): an opening whose ambiguous band no other opening
  bounds, whose rim is flat (``FLAT_RIM``) and where the surface turns by more than 75
  degrees (``RIM_TURN``: a wall ends there, as at the mouth of an open box, rather than
  going on across it, as around a hole) is a container's mouth however narrow: the body
  is not solid;
* **volume test**: at points spread over the body's bounding box, the share of ambiguous
  ``w`` among the samples that are not outside; above ``SHELL_AMBIGUOUS`` (a zero-wall
  mug, a bowl, a lamp shade) the body is a shell for sure.

A body passing the surface, opening and mouth tests is **solid by winding number** unless
its boundary passes close to that of a body that is not, of ``MAX_OPENING`` x its size
and ``FRAGMENT_AREA`` x its area (:func:`_demote_beside_shells`: its ``w`` was judged
with the other's). ``w`` is computed exactly from Embree rays (:class:`CappedWinding`:
the faces plus fans closing their unbalanced edges are a closed surface, whose winding
number is an integer ray count, minus the fans' own winding number). :func:`closing_fans`
(called by :mod:`render._prepare`) then closes the openings of a solid body by fans where
a fan fits them, or by a triangulation of the loop continuing the faces along it where
the loop wraps around the edge of a part thinner than the hole (:mod:`render._holefill`)
(the body becomes a closed solid: ``winding_filled_bodies``); the others (``WSOLID``:
coplanar openings of a wall open along a flat rim, cuts along two half-planes) keep their
faces driving the winding counter like a closed solid's, and the rays whose crossings do
not match (through a hole) get their intervals decided by ``w`` (:func:`resolve_rays`,
with libigl's fast winding number, Barill et al. 2018). A body failing the surface or the
volume test is a thin shell; one in between is **uncertain**, a shell too (no flood).

Whatever their verdicts, open bodies whose flat boundary loops pair up across bodies (the
outer and inner wall of a tube open at both rims: coplanar, nested, opposite loops) are
bridged by strips (:func:`render._bridges.rim_bridges`) where the winding number of the open bodies calls
the wall below the strips material and the hollow below the inner loop empty: they become
closed solids (``winding_filled_bodies``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ._embree import embree_scene, extendable_scene
from ._holefill import WRAPPED, loop_triangulations
from .cleaning import _by_blocks, column_bounds, graph_labels, radius_about, used_vertices

log = logging.getLogger(__name__)

# decision thresholds (measured on the cases of tests/test_inside_rule.py)
W_IN = 0.75          # |w| above: inside
W_OUT = 0.25         # |w| below: outside
SOLID_SURFACE = 0.9  # share of surface samples that must look like a closed surface
SHELL_SURFACE = 0.6  # below: a shell for sure
SHELL_AMBIGUOUS = 0.25  # share of ambiguous volume samples (of the non-outside ones)
N_SURFACE = 64       # surface samples per body (each gives two queries)
N_VOLUME = 256       # volume samples per body
MAX_JUDGED = 64      # open bodies judged per model (the largest by area); the rest: shells
MIN_FACES = 4        # smaller bodies are shells without a test
MAX_OPENING = 0.095  # opening depth (x body size) up to which a body may be solid
MAX_SLIT = 0.2      # mean radius (x size) above which a lone narrow chain is a slit
RIM_TURN = 0.25     # mean |cos| between the rim's faces and a lone opening's fan below
# which (the surface turns by more than 75 deg there: a wall ends, it does not go on
# across the opening) a flat opening is the mouth of a container
FLAT_RIM = 0.02     # off-plane distance (x mean radius) up to which a rim is flat
SLIT_AMBIGUOUS = 0.08  # ambiguous volume share up to which a body with a slit is solid
FAN_IN_SOLID = 0.1   # share of a closing fan inside material (|w| > 3/4): not filled
FILL_CONSISTENT = 0.95  # share of the area of a loop's triangulation that must close
# the surface consistently (render._holefill; else the loop keeps its fan)
NEAR_OPENING = 2 * MAX_OPENING  # a solid's boundary this close (x its size) to a
# non-solid's: uncertain (a gap that narrow may have made it pass the opening test)
FRAGMENT_AREA = 0.01  # area share (x the solid's): a fragment, no cause to be uncertain


def _size(vertices, bounds=None) -> float:
    """Diagonal of the bounding box of (n, 3) ``vertices`` (``norm(ptp(v, axis=0))``,
    column by column: the same values); ``bounds``: their :func:`column_bounds` when
    known."""
    lo, hi = column_bounds(vertices) if bounds is None else bounds
    return float(np.linalg.norm(hi - lo))


class WindingField:
    """Generalised winding number of a fixed triangle set (libigl's BVH, built once).

    Parameters
    ----------
    vertices : (nv, 3) float
    faces : (nf, 3) int
    """

    def __init__(self, vertices, faces):
        import igl

        self.n_faces = len(faces)
        self._bvh = igl.FastWindingNumberBVH()
        self._bvh.init(np.ascontiguousarray(vertices, dtype=np.float64),
                       np.ascontiguousarray(faces, dtype=np.int64))

    def __call__(self, points) -> np.ndarray:
        """(k,) float64 winding numbers at (k, 3) ``points``."""
        q = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        if not len(q):
            return np.zeros(0)
        return np.asarray(self._bvh.winding_number(q), dtype=np.float64).reshape(-1)


@dataclass(frozen=True)
class Judgement:
    """Outcome of :func:`judge_open_bodies` for the bodies judged.

    Attributes
    ----------
    bodies : (k,) int64
        Body ids judged.
    verdict : (k,) int8
        ``SOLID_W`` (1), ``UNCERTAIN`` (2) or ``SHELL_W`` (3).
    flip : (k,) bool
        The body is inside out (w close to -1 behind its faces): flip it.
    surface : (k,) float64
        Share of surface samples that look like a closed surface.
    ambiguous : (k,) float64
        Share of ambiguous volume samples among the non-outside ones (or among a quarter
        of all, when fewer are not outside).
    field : CappedWinding or None
        The winding number of the judged bodies (as found, before any flip).
    opening : (k,) float64 or None
        Depth of the openings (:func:`opening_samples`) / body size.
    """

    bodies: np.ndarray
    verdict: np.ndarray
    flip: np.ndarray
    surface: np.ndarray
    ambiguous: np.ndarray
    field: Optional["CappedWinding"] = None
    opening: Optional[np.ndarray] = None


SOLID_W, UNCERTAIN, SHELL_W = 1, 2, 3


def judge_open_bodies(vertices, faces, body, candidates, seed: int = 0,
                      cap_edges=None, bounds=None, area=None) -> Judgement:
    """Judge open bodies by the winding number of all of them together.

    Parameters
    ----------
    vertices : (nv, 3) float64
    faces : (nf, 3) int64
    body : (nf,) int64
        Body of each face.
    candidates : (k,) int64
        Open bodies to judge, sorted (already capped and filtered by size).
    seed : int
        Seed of the sample points (fixed: same mesh, same decision).
    cap_edges : (b, 2) int64, optional
        :func:`unbalanced_edges` of the candidates' faces, when already known.
    bounds : ((3,), (3,)) float64, optional
        :func:`render.cleaning.column_bounds` of ``vertices``, when already known.
    area : (nf,) float64, optional
        :func:`_cross_length` of each face (twice its area), when already known.

    Returns
    -------
    Judgement
    """
    candidates = np.asarray(candidates, dtype=np.int64)
    k = len(candidates)
    empty = Judgement(candidates, np.full(k, SHELL_W, np.int8), np.zeros(k, bool),
                      np.zeros(k), np.ones(k))
    if not k:
        return empty
    member = np.isin(body, candidates)
    fidx = np.flatnonzero(member)
    f = faces if len(fidx) == len(faces) else faces[fidx]
    # a scene the tracer casts into when no fan is added (render._prepare: Prepared.judged)
    field = CappedWinding(vertices, f, scene=extendable_scene(vertices, f),
                          step=1e-6 * _size(vertices, bounds),
                          cap_edges=cap_edges)
    fb = body[fidx]
    vb, lo, hi, size = _body_boxes(vertices, f, fb, candidates)
    # twice the faces' areas, once (the queries' sampling and _demote_beside_shells), from
    # contiguous corner columns (the bits of np.cross and of einsum's sum of squares,
    # (0 + 2) + 1, several times faster), block by block
    if area is None:
        area = _by_blocks(vertices, f, _cross_length)
    elif len(fidx) != len(faces):
        area = area[fidx]
    queries = _judge_queries(vertices, f, fb, candidates, lo, hi, size,
                             np.random.default_rng(seed), area)
    # openings measured against the largest judged body whose box holds the body's (the
    # inner wall of a hollow ball with holes through both walls: the ball's size)
    inside = (lo[:, None, :] >= lo[None, :, :]).all(axis=2) & \
        (hi[:, None, :] <= hi[None, :, :]).all(axis=2)
    outer = np.where(inside, size[None, :], 0.0).max(axis=1)
    # the opening test's fan samples cast with the queries (the same values as apart)
    plan = opening_samples(field, vertices, vb, outer, MAX_OPENING)
    w, *w_fan = field.many([queries.reshape(-1, 3)] + ([] if plan is None else [plan[0]]))
    w = w.reshape(k, 2 * N_SURFACE + N_VOLUME)
    behind, front, vol = (w[:, :N_SURFACE], w[:, N_SURFACE:2 * N_SURFACE],
                          w[:, 2 * N_SURFACE:])
    flip, surface = _surface_shares(behind, front)
    av = np.abs(vol)
    amb = ((av > W_OUT) & (av < W_IN)).sum(axis=1)
    inn = (av >= W_IN).sum(axis=1)
    # share of the ambiguous among the non-outside samples (at least a quarter of all:
    # the bounding box of a cavity's wall holds almost no material)
    ambiguous = amb / np.maximum(amb + inn, N_VOLUME // 4)
    opening, slit, mouth = opening_verdict(plan, w_fan[0] if w_fan else None, outer, faces=f)
    verdict = np.full(k, UNCERTAIN, np.int8)
    # a slit is judged by the share of ambiguous volume samples it leaves, as a whole; a
    # container's mouth, however narrow, leaves the body open
    verdict[(surface >= SOLID_SURFACE) & (opening <= MAX_OPENING) & ~mouth
            & (~slit | (ambiguous <= SLIT_AMBIGUOUS))] = SOLID_W
    verdict[(surface < SHELL_SURFACE) | (ambiguous > SHELL_AMBIGUOUS)] = SHELL_W
    _demote_beside_shells(verdict, field.cap_edges, vertices, vb, size, f, area)
    return Judgement(candidates, verdict, flip, surface, ambiguous, field, opening)


def _body_boxes(vertices, f, fb, candidates):
    """Bounding box of each candidate body from its vertices: ``(vb (nv,) int64, the
    candidate (0..k-1) of each vertex or -1, lo (k, 3), hi (k, 3), size (k,))``."""
    k = len(candidates)
    vb = np.full(len(vertices), -1, np.int64)
    vb[f.reshape(-1)] = np.repeat(np.searchsorted(candidates, fb), 3)
    if k <= 4:  # a pass per body costs less than sorting the vertices by body
        lo = np.empty((k, 3))
        hi = np.empty((k, 3))
        for j in range(k):
            sel = vb == j
            lo[j], hi[j] = column_bounds(vertices if k == 1 and sel.all() else vertices[sel])
    else:
        vo = np.argsort(vb, kind="stable")
        vo = vo[vb[vo] >= 0]
        cut = np.searchsorted(vb[vo], np.arange(k))
        lo = np.minimum.reduceat(vertices[vo], cut, axis=0)
        hi = np.maximum.reduceat(vertices[vo], cut, axis=0)
    return vb, lo, hi, np.linalg.norm(hi - lo, axis=1)


def _judge_queries(vertices, f, fb, candidates, lo, hi, size, rng, area):
    """The sample points of :func:`judge_open_bodies`, (k, 2 * N_SURFACE + N_VOLUME, 3):
    per body, N_SURFACE area-sampled face centres moved 1e-3 x its size behind its face,
    the same in front, and N_VOLUME points uniform in its bounding box. ``area``: the
    :func:`_cross_length` of each face of ``f``."""
    from .cleaning import corner_columns

    k = len(candidates)
    sorted_ = k == 1 or bool((fb[1:] >= fb[:-1]).all())
    order = np.arange(len(fb)) if sorted_ else np.argsort(fb, kind="stable")
    starts = np.searchsorted(fb[order], candidates)
    ends = np.searchsorted(fb[order], candidates, side="right")
    sel = np.empty((k, N_SURFACE), np.int64)
    for j in range(k):
        loc = order[starts[j]:ends[j]]
        a = area[loc]
        pick = rng.integers(0, len(loc), N_SURFACE) if a.sum() <= 0 else \
            rng.choice(len(loc), N_SURFACE, p=a / a.sum())
        sel[j] = loc[pick]
    sel = sel.reshape(-1)
    tri = vertices[f[sel]]
    cross = _corner_cross(*corner_columns(vertices, f[sel]))  # of the sampled faces only
    normal = np.stack(cross, axis=1) / np.maximum(area[sel], 1e-300)[:, None]
    off = normal * (1e-3 * np.repeat(size, N_SURFACE))[:, None]
    c = tri.mean(axis=1)
    vol = lo[:, None, :] + rng.random((k, N_VOLUME, 3)) * (hi - lo)[:, None, :]
    return np.concatenate([(c - off).reshape(k, N_SURFACE, 3),
                           (c + off).reshape(k, N_SURFACE, 3), vol], axis=1)


def _corner_cross(a, b, c):
    """Cross products (b - a) x (c - a) of faces given as corner columns (three (m,)
    arrays each): the bits of ``np.cross``."""
    from .cleaning import cross_columns

    return cross_columns([b[j] - a[j] for j in range(3)], [c[j] - a[j] for j in range(3)])


def _cross_length(a, b, c):
    """Length of :func:`_corner_cross`, squares summed as einsum sums them ((0 + 2) + 1)."""
    x = _corner_cross(a, b, c)
    return np.sqrt((x[0] * x[0] + x[2] * x[2]) + x[1] * x[1])


def _surface_shares(behind, front):
    """The surface test of :func:`judge_open_bodies` from w just behind and just in front
    of the sampled faces ((k, N_SURFACE) each): ``(flip (k,) bool, surface (k,))``.

    w near an integer on both sides (it jumps by 1 across a face): 1 behind and 0 in front
    on the outer surface, 2 and 1 on a face inside another part (overlapping closed parts,
    one of whose shared faces was dropped as a duplicate); 0 and -1 when inside out. Where
    w is an integer on both sides without that jump the offset crossed another face (a
    part thinner than the offset): no information."""
    rb, rf = np.round(behind), np.round(front)
    whole = (np.abs(behind - rb) < W_OUT) & (np.abs(front - rf) < W_OUT)
    near = whole & (rb == rf + 1)
    told = np.maximum((near | ~whole).sum(axis=1), N_SURFACE // 2)
    good_out = (near & (rf >= 0)).sum(axis=1) / told
    good_in = (near & (rb <= 0)).sum(axis=1) / told
    return good_in > good_out, np.maximum(good_out, good_in)


def _demote_beside_shells(verdict, edges, vertices, owner, size, faces, area):
    """Bodies judged solid whose boundary passes within ``NEAR_OPENING`` x their size of the
    boundary of a body that is not (the outer wall of a cup open along its rim, its
    inner wall not solid) become ``UNCERTAIN`` in place: their winding number was judged
    with the other body's, alone it would fill what the other closes (no flood). Only a
    body of ``MAX_OPENING`` x the solid's size and ``FRAGMENT_AREA`` x its area
    (``faces``; ``area``: their :func:`_cross_length`) can: a fragment left
    inside a hole cannot."""
    from scipy.spatial import cKDTree

    bv = np.unique(np.asarray(edges).reshape(-1))  # none: solid.all() below
    ob = owner[bv]
    solid = verdict[ob] == SOLID_W
    if solid.all() or not solid.any():
        return
    pts = np.asarray(vertices, np.float64)
    dist, idx = cKDTree(pts[bv[solid]]).query(pts[bv[~solid]])
    near, other = ob[solid][idx], ob[~solid]
    hit = (dist <= NEAR_OPENING * size[near]) & (size[other] >= MAX_OPENING * size[near])
    if hit.any():  # twice the bodies' areas
        area = np.bincount(owner[faces[:, 0]], area, len(size))
        hit &= area[other] >= FRAGMENT_AREA * area[near]
    verdict[np.unique(near[hit])] = UNCERTAIN


def opening_samples(field, vertices, owner, size, min_depth, n_fan: int = 48):
    """The opening test, first half: the points of the closing fans at which ``w`` is
    needed and what :func:`opening_verdict` needs with them: ``(points (p, 3), ...)``, or
    None (no chain to sample). The points are ``field``'s queries, so they can be cast
    together with others (:meth:`CappedWinding.many`); :func:`opening_verdict` then gives
    ``(depth, slit, mouth)`` from ``w`` at them.

    How deep the openings of open bodies are: per body, the largest distance from the
    body's boundary of a point of its closing fans where ``w`` is ambiguous
    (1/4 < |w| < 3/4), / the body's size.

    A hole of radius r in a closed-in-intent surface, or the wide opening of a single-
    surface vase, leaves ``w`` about 1/2 across the whole opening: depth ~ r. Where two
    openings face each other across a narrow gap (walls modelled with thickness but open
    along their rim, a thin wall with a hole through both its sides, parts with gaps
    between them) the fans span regions where ``w`` is 0 or 1 and only a band as wide as
    the gap is ambiguous: depth ~ half the gap. A long chain with ambiguous points that no
    other chain's boundary bounds (a slit along a shaft, the narrow mouth of a squashed
    cap) is narrow along its length: its depth does not show its extent, it is flagged.
    Such a lone chain that is flat and where the surface turns by more than 75 degrees
    (:func:`rim_shape`: a wall ends at it, as at the mouth of an open box or a mug, rather
    than going on across it, as around a hole in a surface) is a **mouth**, however
    narrow the opening.

    Parameters
    ----------
    field : CappedWinding
        Winding number of the bodies (its fans close their unbalanced edges).
    vertices : (nv, 3) float64
    owner : (nv,) int64
        Body (0..k-1) of each vertex, -1 for the others.
    size : (k,) float64
        Bounding-box diagonal of each body.
    min_depth : float
        Fraction of the size below which a depth need not be known: chains whose fan lies
        within ``min_depth`` x size of their boundary are not sampled.
    n_fan : int
        Fan triangles sampled per chain (at the apex and 1/4, 1/2, 3/4 of the way to the
        middle of the triangle's boundary edge).

    Returns
    -------
    tuple or None
        ``(points (p, 3), ...)``: the plan :func:`opening_verdict` takes.
    """
    from scipy.spatial import cKDTree

    e = field.cap_edges
    if not len(e):
        return None
    pts = np.asarray(vertices, np.float64)
    ci, apex = fan_chains(pts, e) if field.chains is None else field.chains
    body = owner[e[:, 0]]
    reach = np.zeros(len(apex))
    np.maximum.at(reach, ci, np.linalg.norm(pts[e[:, 0]] - apex[ci], axis=1))
    cb = np.zeros(len(apex), np.int64)
    cb[ci] = body
    todo = np.flatnonzero(reach > min_depth * size[cb])
    if not len(todo):
        return None
    # boundary polylines sampled at 1/100 of the smallest body size judged here
    h = 0.01 * float(size[cb[todo]].min())
    a, b = pts[e[:, 0]], pts[e[:, 1]]
    m = np.clip(np.ceil(np.linalg.norm(b - a, axis=1) / h), 1, 64).astype(np.int64)
    seg = np.repeat(np.arange(len(e)), m)
    frac = (np.arange(len(seg)) - np.repeat(np.cumsum(m) - m, m)) / np.repeat(m, m)
    tree = cKDTree(a[seg] + frac[:, None] * (b - a)[seg])
    q, qc = fan_samples(pts, e, ci, apex, todo, size[cb], n_fan)
    return q, qc, tree, seg, ci, cb, a, apex, e, pts


def opening_verdict(plan, w, size, faces=None):
    """The opening test, second half: ``(depth, slit, mouth)`` from
    :func:`opening_samples`' ``plan`` and the winding number ``w`` (p,) at its points (both
    None: no chain sampled).

    Parameters
    ----------
    plan : tuple or None
        :func:`opening_samples`' result.
    w : (p,) float or None
    size : (k,) float64
        Bounding-box diagonal of each body.
    faces : (nf, 3) int64, optional
        The faces of the field (their normals along the rims tell mouths); without them no
        body has a mouth.

    Returns
    -------
    depth : (k,) float64
    slit : (k,) bool
        Bodies with a slit: a chain with ambiguous points that no other chain bounds within
        ``2 * MAX_OPENING`` x size, of mean radius above ``MAX_SLIT`` x size.
    mouth : (k,) bool
        Bodies with a mouth: such a lone chain (of any radius) that is flat to
        ``FLAT_RIM`` x its mean radius, its faces' normals at a mean ``|cos|`` below
        ``RIM_TURN`` to its fan's normal.
    """
    k = len(size)
    out = np.zeros(k)
    slit = np.zeros(k, bool)
    mouth = np.zeros(k, bool)
    if plan is None:
        return out, slit, mouth
    q, qc, tree, seg, ci, cb, a, apex, e, pts = plan
    w = np.abs(w)
    amb = (w > W_OUT) & (w < W_IN)
    if amb.any():
        lone = _ambiguous_reach(tree, seg, ci, cb, a, apex, q[amb], qc[amb], size, out, slit)
        if faces is not None and len(lone):
            turn, flat = rim_shape(pts, faces, e, ci, lone, max_flat=FLAT_RIM)
            mouth[cb[lone[(turn < RIM_TURN) & (flat <= FLAT_RIM)]]] = True
    return out, slit, mouth


def _ambiguous_reach(tree, seg, ci, cb, a, apex, qa, own, size, out, slit):
    """:func:`opening_samples` from its ambiguous samples ``qa`` (of chains ``own``): per
    body (``out``, in place) the largest distance / size of one from the boundary polyline
    points in ``tree`` (of edges ``seg``, chains ``ci``, bodies ``cb`` per chain, edge
    starts ``a``); ``slit`` (in place) where a chain of mean radius above ``MAX_SLIT`` x
    size has samples that no other chain bounds within ``2 * MAX_OPENING`` x size.
    Returns the chains with such samples (lone chains), (j,) int64.

    A band bounded by another chain within a plausible gap is a gap; a band that only its
    own chain bounds (a slit, the mouth of a squashed cap) may be narrow along the whole
    chain."""
    sz = size[cb[own]]
    if len(apex) == 1:  # a single chain: no other chain bounds any sample
        near = tree.query(qa, k=1)[0].reshape(len(qa))
        gap = np.zeros(len(qa), bool)
    else:
        k = min(64, len(seg))
        dist, idx = tree.query(qa, k=k)
        dist, idx = dist.reshape(len(qa), k), idx.reshape(len(qa), k)
        other = ci[seg[idx]] != own[:, None]
        d_other = np.where(other.any(axis=1),
                           dist[np.arange(len(qa)), other.argmax(axis=1)], np.inf)
        gap = d_other <= 2 * MAX_OPENING * sz
        near = dist[:, 0]
    np.maximum.at(out, cb[own], near / sz)
    lone = np.unique(own[~gap])
    if len(lone):
        # a chain only its own boundary bounds, of mean radius above MAX_SLIT x size:
        # a slit, whose extent the depth does not show
        radius = np.bincount(ci, weights=np.linalg.norm(a - apex[ci], axis=1)) / \
            np.bincount(ci)
        long_ = lone[radius[lone] > MAX_SLIT * size[cb[lone]]]
        slit[cb[long_]] = True
    return lone


def chain_planes(vertices, edges, c, j):
    """The plane of each chain of half-edges: ``edges`` (b, 2) u -> v in chains ``c``
    (b,) int64 numbered 0..j-1.

    Returns
    -------
    cnt : (j,) int64
        Half-edges per chain.
    centre : (j, 3) float64
        Centroid of the half-edges' starts.
    normal : (j, 3) float64
        Unit normal of the chain's fan about ``centre``.
    radius : (j,) float64
        Mean distance of the starts from ``centre``.
    off : (j,) float64
        Largest distance of a start from the plane through ``centre``.
    """
    a, b = vertices[edges[:, 0]], vertices[edges[:, 1]]
    cnt = np.bincount(c, minlength=j)
    centre = np.stack([np.bincount(c, weights=a[:, i], minlength=j) for i in range(3)],
                      axis=1) / cnt[:, None]
    vec = np.stack([np.bincount(c, weights=x, minlength=j)
                    for x in np.cross(b - centre[c], a - centre[c]).T], axis=1)
    n = vec / np.maximum(np.linalg.norm(vec, axis=1, keepdims=True), 1e-300)
    d = a - centre[c]
    radius = np.bincount(c, weights=np.linalg.norm(d, axis=1), minlength=j) / cnt
    off = np.zeros(j)
    np.maximum.at(off, c, np.abs(np.einsum("ij,ij->i", d, n[c])))
    return cnt, centre, n, radius, off


def rim_shape(vertices, faces, edges, chain, chains, max_flat: float = np.inf):
    """How the surface meets the openings ``chains``: per chain, the length-weighted
    mean ``|cos|`` between the normals of the faces holding its half-edges and the normal
    of its fan (1: the surface goes on across the opening, as around a hole cut in it; 0:
    it turns by 90 degrees, as at the rim of a wall ending at a mouth), and how far its
    edges' starts lie off the fan's plane through their centroid, / their mean distance
    from it (0: a flat rim).

    Parameters
    ----------
    vertices : (nv, 3) float64
    faces : (nf, 3) int64
    edges : (b, 2) int64
        Half-edges u -> v (:func:`unbalanced_edges` of ``faces``), grouped into chains by
        ``chain`` (b,) int64 (:func:`fan_chains`).
    chains : (j,) int64
        Chains measured, sorted.
    max_flat : float
        ``turn`` is measured only on chains with ``flat`` up to this (NaN elsewhere).

    Returns
    -------
    turn : (j,) float64
    flat : (j,) float64
    """
    sel = np.flatnonzero(np.isin(chain, chains))
    e = edges[sel]
    c = np.searchsorted(chains, chain[sel])
    j = len(chains)
    a, b = vertices[e[:, 0]], vertices[e[:, 1]]
    _, _, n, radius, off = chain_planes(vertices, e, c, j)
    flat = off / np.maximum(radius, 1e-300)
    turn = np.full(j, np.nan)
    keep = flat[c] <= max_flat
    if not keep.any():
        return turn, flat
    e, c, a, b = e[keep], c[keep], a[keep], b[keep]
    face = edge_faces(faces, e, len(vertices))
    p0, p1, p2 = (vertices[faces[face, i]] for i in range(3))
    fn = np.cross(p1 - p0, p2 - p0)
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    length = np.linalg.norm(b - a, axis=1)
    cos = np.abs(np.einsum("ij,ij->i", fn, n[c]))
    total = np.bincount(c, weights=length, minlength=j)
    got = np.bincount(c, minlength=j) > 0
    turn[got] = (np.bincount(c, weights=length * cos, minlength=j) /
                 np.maximum(total, 1e-300))[got]
    return turn, flat


def edge_faces(faces, edges, nv) -> np.ndarray:
    """(b,) int64: a face of ``faces`` (m, 3) holding each half-edge u -> v of ``edges``
    (b, 2) (each must be one of the faces' directed edges)."""
    from .cleaning import directed_edges as _directed_edges

    # the face holding each half-edge (the first in face order) is among the faces at
    # the half-edges' start vertices: only those are searched
    at = np.zeros(nv, bool)
    at[edges[:, 0]] = True
    near = at.take(faces)  # (a gather of the rows: no transposed copy of every face)
    near = np.flatnonzero(near[:, 0] | near[:, 1] | near[:, 2])
    src, dst = _directed_edges(faces[near])
    key = src * nv + dst
    order = np.argsort(key, kind="stable")
    pos = np.minimum(np.searchsorted(key[order], edges[:, 0] * nv + edges[:, 1]),
                     len(key) - 1)
    return near[order[pos] // 3]


def fan_samples(vertices, edges, chain, apex, chains, size, n_fan: int = 48):
    """Points on the fans of ``chains``: at the apex and 1/4, 1/2, 3/4 of the way to the
    middle of up to ``n_fan`` of each chain's edges, moved off the fan by 1e-3 x the
    chain's ``size`` (where the ray count of :class:`CappedWinding` is ambiguous).

    Parameters
    ----------
    vertices : (nv, 3) float64
    edges : (b, 2) int64
        Half-edges u -> v, closed by fan triangles (apex, v, u).
    chain : (b,) int64
    apex : (nc, 3) float64
    chains : (j,) int64
        Chains sampled.
    size : (nc,) float64

    Returns
    -------
    points : (p, 3) float64
    owner : (p,) int64
        Chain of each point.
    """
    a, b = vertices[edges[:, 0]], vertices[edges[:, 1]]
    order = np.argsort(chain, kind="stable")
    start = np.searchsorted(chain[order], np.arange(len(apex) + 1))
    s_ = np.array([0.25, 0.5, 0.75])
    q, qc = [np.zeros((0, 3))], [np.zeros(0, np.int64)]
    for c in chains:
        mine = order[start[c]:start[c + 1]]
        pick = mine[np.linspace(0, len(mine) - 1, min(n_fan, len(mine))).astype(np.int64)]
        mid = 0.5 * (a[pick] + b[pick])
        p = apex[c] + s_[None, :, None] * (mid - apex[c])[:, None, :]
        nrm = np.cross(b[pick] - apex[c], a[pick] - apex[c])
        nrm *= 1e-3 * size[c] / np.maximum(np.linalg.norm(nrm, axis=1), 1e-300)[:, None]
        p += nrm[:, None, :]
        q.append(np.vstack([apex[c][None] + nrm[:1], p.reshape(-1, 3)]))
        qc.append(np.full(1 + 3 * len(pick), c))
    return np.vstack(q), np.concatenate(qc)


def fans_in_solid(field, vertices, edges, chain, apex, size, n_fan: int = 16):
    """Share of the points of each chain's fan (:func:`fan_samples`) where ``|w|`` of
    ``field`` exceeds 3/4: a fan that cuts through what the winding number calls material
    (a piece of a sphere cut along two half-planes, closed by a fan to its centroid,
    beside the other pieces) would lose it.

    Returns
    -------
    (nc,) float64
    """
    nc = len(apex)
    if not nc:
        return np.zeros(0)
    q, qc = fan_samples(np.asarray(vertices, np.float64), edges, chain, apex,
                        np.arange(nc), size, n_fan)
    w = np.abs(field(q))
    return np.bincount(qc, weights=w > W_IN, minlength=nc) / np.bincount(qc, minlength=nc)


def closing_fans(vertices, faces, body, solid, field, edges=None, bounds=None):
    """Fans that close the openings of the bodies ``solid`` (judged solid by winding
    number): one fan per chain of unbalanced edges (:func:`unbalanced_edges`), to
    :func:`fill_apex`. A fan counts the wall across a hole in full (the winding number is
    about 0 in a hole through a thin wall, both of whose sides are open). A chain that
    is one simple loop, or falls into simple loops at the vertices it passes more than once
    (:func:`render._holefill.chain_loops`: holes touching at a vertex), far from flat
    (off its plane by more than ``WRAPPED`` x its mean radius) whose faces' planes miss
    one point (a hole wrapping around the edge of a part thinner than the hole: a knife
    blade; a hole across the inner corner of a cup, whose centroid fan spans its hollow)
    is closed instead by :func:`render._holefill.continued_triangulation` of its (each
    loop's) own vertices, when it has at
    most ``render._holefill.MAX_LOOP`` half-edges, fits in what is left of the mesh's
    ``render._holefill.LOOP_BUDGET`` (loops taken in chain order) and its triangulation
    closes the surface consistently (:func:`_consistent_fills`, ``FILL_CONSISTENT``);
    else it keeps its fan. A body is left
    open (decided by ``w`` at trace time) when one of its fans would coincide with another
    (:func:`coplanar_chains`: a wall open along a flat rim) or cut through what ``w`` calls
    material (:func:`fans_in_solid` above ``FAN_IN_SOLID``: parts with gaps between them).

    Parameters
    ----------
    vertices : (nv, 3) float64
    faces : (nf, 3) int64
        Every face (zero-area ones included: they take part in the topology).
    body : (nf,) int64
    solid : (s,) int64
        Bodies to close.
    field : CappedWinding
        The winding number they were judged by.
    edges : (b, 2) int64, optional
        :func:`unbalanced_edges` of the faces of ``solid``, when known (the field's
        ``cap_edges`` when it was built on exactly these faces).
    bounds : ((3,), (3,)) float64, optional
        :func:`render.cleaning.column_bounds` of ``vertices``, when already known.

    Returns
    -------
    apex : (c, 3) float64
        New vertices, numbered from ``nv`` on.
    fan_faces : (t, 3) int64
        The fans, then the triangulated loops.
    fan_body : (t,) int64
    """
    nv = len(vertices)
    none = (np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64))
    if not len(solid):
        return none
    mine = np.isin(body, solid)
    fm = faces if mine.all() else faces[mine]
    he = unbalanced_edges(fm, nv) if edges is None else edges
    if not len(he):
        return none
    # the field's chains when these are its edges (only the apexes differ)
    same = edges is not None and edges is field.cap_edges
    known = field.chains[0] if same and field.chains is not None else None
    ci, apex = fan_chains(vertices, he, dome=0.0, chain=known)
    vbody = np.zeros(nv, np.int64)
    vbody[faces.reshape(-1)] = np.repeat(body, 3)
    cb = np.zeros(len(apex), np.int64)
    cb[ci] = vbody[he[:, 0]]
    scale = _size(vertices, bounds)
    apex, meet, held = fill_apex(vertices, fm, he, ci, apex, bounds)
    # the samples are moved off the fans by 1e-3 x min(mesh size, 10 x the fan's reach)
    reach = np.zeros(len(apex))
    np.maximum.at(reach, ci, np.linalg.norm(vertices[he[:, 0]] - apex[ci], axis=1))
    cut = fans_in_solid(field, vertices, he, ci, apex, np.minimum(scale, 10 * reach))
    cut[reach <= 0.01 * scale] = 0.0  # fans this close to their boundary cut little
    skip = cb[coplanar_chains(vertices, ci, he, 1e-5 * scale) | (cut > FAN_IN_SOLID)]
    fill = ~np.isin(cb, skip)
    if not fill.any():
        return none
    # loops far from flat that no point continues (around the edge of a part thinner
    # than the hole): triangulated by their own vertices, continuing the surface on
    # either side (render._holefill)
    fan = fill.copy()
    tri, tri_chain = np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    wrap = np.flatnonzero(fill & ~meet)
    if len(wrap):
        _, _, _, radius, off = chain_planes(vertices, he, ci, len(apex))
        wrap = wrap[off[wrap] > WRAPPED * radius[wrap]]
    if len(wrap):
        tri, tri_chain, done, over = loop_triangulations(vertices, he, fm[held], ci, wrap,
                                                         faces=fm)
        if over:
            log.info("%d of %d wrapped loops keep their fan (LOOP_BUDGET)", over,
                     len(wrap))
        if done.any():
            keep = _consistent_fills(vertices, fm, he, ci, apex, fill, tri, tri_chain,
                                     radius, scale, field if same else None)
            tri, tri_chain = tri[keep[tri_chain]], tri_chain[keep[tri_chain]]
            fan[np.unique(tri_chain)] = False
    idx = np.cumsum(fan) - 1 + nv
    e = fan[ci]
    return (apex[fan], np.concatenate([np.stack([idx[ci[e]], he[e, 1], he[e, 0]], axis=1),
                                       tri]),
            np.concatenate([cb[ci[e]], cb[tri_chain]]))


def _consistent_fills(vertices, faces, edges, chain, apex, fill, tri, tri_chain, radius,
                      scale, same=None):
    """Which chains' triangulations ``tri`` (chain ``tri_chain``) close the surface
    consistently: with all of them in place and every other chain of ``fill`` closed by
    its fan, the winding number of the surface so closed, rounded, is 1 just behind and 0
    just in front of (offset 1e-3 x the chain's mean ``radius``) the centroids of at least
    ``FILL_CONSISTENT`` of the area of the chain's triangles. The winding number is
    :class:`CappedWinding`'s (one ray per point, in a random direction, no
    :meth:`CappedWinding.on_lines` check): a centroid whose ray grazes an edge may count
    wrong, which the 5 % margin absorbs. A triangulation of a loop around the rim of a wall
    much thinner than the hole's sagitta crosses the other side's (the walls of a bowl
    0.0008 thick with holes of radius 0.023: +41 % on one view); such a chain keeps its
    fan.

    Parameters
    ----------
    same : CappedWinding, optional
        The winding number of exactly ``faces`` (the judgement's, when it was built on
        them): the closed surface's is then ``same`` plus the libigl winding number of the
        triangulations and fans alone (no Embree scene of every face is built).

    Returns
    -------
    (nc,) bool
        True for the chains whose triangulation is kept.
    """
    nv = len(vertices)
    nc = len(apex)
    own = np.zeros(nc, bool)
    own[tri_chain] = True
    e = fill[chain] & ~own[chain]
    added = np.concatenate([tri, np.stack([nv + chain[e], edges[e, 1], edges[e, 0]],
                                          axis=1)])
    pts = np.concatenate([vertices, apex])
    a, b, c = (pts[tri[:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    length = np.linalg.norm(n, axis=1)
    good = length > 0
    n = n[good] / length[good, None]
    off = (1e-3 * radius[tri_chain[good]])[:, None] * n
    centre = (a + b + c)[good] / 3.0
    q = np.concatenate([centre - off, centre + off])
    if same is not None:
        w = same(q) + WindingField(*used_vertices(pts, added))(q)
    else:
        w = CappedWinding(pts, np.concatenate([faces, added]), step=1e-6 * scale)(q)
    k = len(centre)
    ok = (np.rint(w[:k]) == 1) & (np.rint(w[k:]) == 0)
    area = length[good]
    share = np.bincount(tri_chain[good], weights=area * ok, minlength=nc) / np.maximum(
        np.bincount(tri_chain[good], weights=area, minlength=nc), 1e-300)
    log.debug("consistent share of the triangulated loops: %s", share[np.unique(tri_chain)])
    return share >= FILL_CONSISTENT


def fill_apex(vertices, faces, edges, chain, centre, bounds=None):
    """Apex of the fan closing each chain of boundary half-edges: the point nearest (in
    least squares) to the planes of the faces along the chain, the faces' surface
    continued across the opening (the tip of a cone, the corner of a box cut off by a
    hole; above a hole in a sphere, the apex of its tangent cone), regularised towards
    the chain's centroid ``centre`` (where the planes are parallel: a hole in a flat
    face); the centroid itself where the planes miss that point by more than 5 % of the
    chain's mean radius (rms); kept within the chain's mean radius of it and inside the
    bounding sphere of ``vertices``.

    Parameters
    ----------
    vertices : (nv, 3) float64
    faces : (m, 3) int64
        Faces holding the half-edges.
    edges : (b, 2) int64
        Half-edges u -> v of ``faces`` that are unbalanced.
    chain : (b,) int64
    centre : (nc, 3) float64
    bounds : ((3,), (3,)) float64, optional
        :func:`render.cleaning.column_bounds` of ``vertices``, when already known.

    Returns
    -------
    apex : (nc, 3) float64
    meet : (nc,) bool
        Whether the planes meet near one point (else ``apex`` is from the centroid).
    face : (b,) int64
        The face of ``faces`` holding each half-edge (:func:`edge_faces`).
    """
    face = edge_faces(faces, edges, len(vertices))
    a, b, c = (vertices[faces[face, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    d = np.einsum("ij,ij->i", n, a)
    nc = len(centre)
    cnt = np.bincount(chain, minlength=nc).astype(np.float64)
    A = np.zeros((nc, 3, 3))
    np.add.at(A, chain, n[:, :, None] * n[:, None, :])
    rhs = np.zeros((nc, 3))
    np.add.at(rhs, chain, n * d[:, None])
    lam = 1e-3 * cnt
    A += lam[:, None, None] * np.eye(3)
    rhs += lam[:, None] * centre
    x = np.linalg.solve(A, rhs[:, :, None])[:, :, 0]
    radius = np.bincount(chain, weights=np.linalg.norm(vertices[edges[:, 0]] - centre[chain],
                                                       axis=1), minlength=nc) / cnt
    # planes that do not meet near one point (a cut along a great circle of a sphere):
    # the centroid
    res = np.bincount(chain, weights=(np.einsum("ij,ij->i", n, x[chain]) - d) ** 2,
                      minlength=nc)
    # (not for a single missing triangle: it is closed by itself)
    meet = (np.sqrt(res / cnt) <= 0.05 * radius) & (cnt > 3)
    x = np.where(meet[:, None], x, centre)
    off = x - centre
    far = np.linalg.norm(off, axis=1)
    x = centre + off * np.minimum(1.0, radius / np.maximum(far, 1e-300))[:, None]
    # inside the mesh's bounding sphere (no ray may find more material than its diameter)
    lo, hi = column_bounds(vertices) if bounds is None else bounds
    mid = 0.5 * (lo + hi)
    big = radius_about(vertices, mid)
    r = np.linalg.norm(x - mid, axis=1)
    return (mid + (x - mid) * np.minimum(1.0, big / np.maximum(r, 1e-300))[:, None], meet,
            face)


def resolve_rays(scene, kind, field, org, dirs, t_end, step, shell, max_hits,
                 rounds: int = 6):
    """Thickness of rays whose crossings do not match, decided by the winding number.

    Along each ray the crossings split ``[0, t_end]`` into segments. A segment is material
    where the winding counter of the closed solids (``kind == 0``, clamped at 0) is
    positive, or where ``field`` (the winding number of the bodies solid by winding
    number) exceeds 1/2: tested just after its start, at its middle and just before its
    end; where two of these disagree the transition (a ray entering through a hole) is
    found by bisection (``rounds`` halvings, then linear interpolation of ``w``). Shell
    crossings outside the material add ``shell``.

    Parameters
    ----------
    scene : embreex EmbreeScene
    kind : (nf,) int8
        Face kinds of the scene (``render._prepare.SOLID`` / ``SHELL`` / ``WSOLID``).
    field : WindingField
        Winding number of the ``WSOLID`` faces.
    org : (n, 3) float32
        Ray starts (outside the mesh's bounding box, or the camera).
    dirs : (n, 3) or (1, 3) float32
        Unit directions.
    t_end : (n,) float64
        Ray parameter where the ray leaves the bounding box.
    step, shell : float
        World units.
    max_hits : int

    Returns
    -------
    (n,) float64 thickness
    """
    from ._crossings import collect_crossings

    n = len(org)
    ray, t, prim, enter = collect_crossings(scene, org, dirs, step, max_hits)
    fk = kind[prim]
    counts, off, pos, a, b, seg_ray, state = _segments(ray, t, enter, fk, n, t_end)
    d = np.asarray(dirs, dtype=np.float64)
    o = np.asarray(org, dtype=np.float64)

    def wat(r, x):
        dd = d if len(d) == 1 else d[r]
        return field(o[r] + dd * x[:, None])

    length = np.maximum(b - a, 0.0)
    inside_len = np.where(state > 0, length, 0.0)
    test = np.flatnonzero((state == 0) & (length > 0))
    ia = np.zeros(len(a), bool)
    ib = np.zeros(len(a), bool)
    if len(test):
        inside_len[test], ia[test], ib[test] = _inside_by_w(wat, a[test], b[test],
                                                            seg_ray[test], step, rounds)
    thick = np.bincount(seg_ray, weights=inside_len, minlength=n)
    if len(ray):
        before = off[ray] + pos  # the segment ending at each crossing
        outside = (state[before] == 0) & ~ib[before] & (state[before + 1] == 0) & \
            ~ia[before + 1]
        sh = (fk == 1) & outside
        thick += shell * np.bincount(ray, weights=sh, minlength=n)
    return thick


def _segments(ray, t, enter, fk, n, t_end):
    """The segments between the crossings (``ray``, ``t``, ``enter`` sorted along each
    ray; ``fk`` their face kinds) of ``n`` rays, ``[0, t_end]`` split, and the clamped
    winding counter of the closed solids on each: ``S_i - min(0, min_{j<=i} S_j)``.

    Returns ``(counts (n,), off (n+1,), pos, a, b, seg_ray, state)``: crossings per ray,
    the first segment of each ray, each crossing's index on its ray, segment starts and
    ends, the ray of each segment and its counter."""
    counts = np.bincount(ray, minlength=n)
    nseg = counts + 1
    off = np.concatenate([[0], np.cumsum(nseg)])
    pos = np.arange(len(ray)) - np.repeat(np.cumsum(counts) - counts, counts)
    a = np.zeros(off[-1])
    b = np.empty(off[-1])
    b[off[1:] - 1] = np.maximum(t_end, 0.0)
    b[off[ray] + pos] = t
    a[off[ray] + pos + 1] = t
    seg_ray = np.repeat(np.arange(n), nseg)
    delta = np.where(fk == 0, np.where(enter, 1, -1), 0)
    state = np.zeros(off[-1], np.int64)
    if len(ray):
        mm = int(counts.max())
        run = np.zeros(n, np.int64)
        low = np.zeros(n, np.int64)
        dm = np.zeros((n, mm), np.int64)
        dm[ray, pos] = delta
        for i in range(mm):
            run += dm[:, i]
            np.minimum(low, run, out=low)
            has = counts > i
            state[off[:-1][has] + i + 1] = (run - low)[has]
    return counts, off, pos, a, b, seg_ray, state


def _inside_by_w(wat, ta, tb_, r, step, rounds):
    """Length inside the material of the segments ``[ta, tb_]`` of rays ``r`` outside the
    closed solids, by ``wat(r, x)`` (w at parameter ``x`` of ray ``r``): tested just
    after the start, at the middle and just before the end, the transitions between them
    found by bisection (``rounds`` halvings) and linear interpolation of w - 1/2.

    Returns ``(length, inside at the start, inside at the end)``, (s,) each."""
    e = np.minimum(50 * step, 0.25 * (tb_ - ta))
    pa, pm, pb = ta + e, 0.5 * (ta + tb_), tb_ - e
    k = len(ta)
    wv = wat(np.concatenate([r, r, r]), np.concatenate([pa, pm, pb]))
    w = wv > 0.5
    sa, sb = w[:k], w[2 * k:]
    # the bits [a, pa] and [pb, b] follow their end's state
    total = e * sa + e * sb
    x0 = np.concatenate([pa, pm])
    x1 = np.concatenate([pm, pb])
    w0 = np.concatenate([wv[:k], wv[k:2 * k]])
    w1 = np.concatenate([wv[k:2 * k], wv[2 * k:]])
    s0 = w0 > 0.5
    rr = np.concatenate([r, r])
    half = np.where(s0, x1 - x0, 0.0)
    mix = np.flatnonzero(s0 != (w1 > 0.5))
    if len(mix):
        # bisection, then linear interpolation of w - 1/2 inside the last bracket
        lo, hi, wl, wh, sl = x0[mix], x1[mix], w0[mix], w1[mix], s0[mix]
        for _ in range(rounds):
            mid = 0.5 * (lo + hi)
            wm = wat(rr[mix], mid)
            same = (wm > 0.5) == sl
            lo, wl = np.where(same, mid, lo), np.where(same, wm, wl)
            hi, wh = np.where(same, hi, mid), np.where(same, wh, wm)
        frac = np.clip((0.5 - wl) / np.where(wh != wl, wh - wl, 1.0), 0.0, 1.0)
        xs = lo + frac * (hi - lo)
        half[mix] = np.where(sl, xs - x0[mix], x1[mix] - xs)
    return total + (half[:k] + half[k:]), sa, sb


def unbalanced_edges(faces, nv) -> np.ndarray:
    """Half-edges ``u -> v`` (b, 2) that close ``faces``: one per unit of edge imbalance
    (an undirected edge used more often in one direction than in the other: a boundary
    edge, an inconsistently wound non-manifold edge), in the surplus direction. The edge
    counts are those of :func:`render.cleaning.edge_net`."""
    from .cleaning import edge_net

    return half_edges(*edge_net(faces, nv))


def half_edges(a, b, net) -> np.ndarray:
    """:func:`unbalanced_edges` from edge counts (:func:`render.cleaning.edge_net`'s
    ``(a, b, net)``, or a subset of them in the same order)."""
    bad = np.flatnonzero(net != 0)
    u = np.where(net[bad] > 0, a[bad], b[bad])  # the surplus direction u -> v
    v = np.where(net[bad] > 0, b[bad], a[bad])
    rep = np.abs(net[bad])
    return np.stack([np.repeat(u, rep), np.repeat(v, rep)], axis=1)


def fan_chains(vertices, edges, dome: float = 0.01, chain=None):
    """The connected chains of half-edges ``edges`` (b, 2) (non-simple boundaries, such as
    two holes touching at a vertex, make one chain) and the apex of each chain's fan: its
    centroid, raised by ``dome`` x the chain's mean radius along the fan's normal (so that
    the fans of two coplanar openings, the outer and inner rim of a cup, never coincide).
    ``chain``: the chains of these edges when known (from a call with another ``dome``):
    only the apexes are computed.

    Returns
    -------
    chain : (b,) int64
        Chain of each half-edge.
    apex : (nc, 3) float64
    """
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if not len(e):
        return np.zeros(0, np.int64), np.zeros((0, 3))
    u, v = e[:, 0], e[:, 1]
    ci = _chain_labels(e) if chain is None else chain
    pts = np.asarray(vertices, np.float64)
    cnt = np.bincount(ci)
    centre = np.stack([np.bincount(ci, weights=pts[u, k]) for k in range(3)], axis=1)
    centre /= cnt[:, None]
    pu, pv = pts[u] - centre[ci], pts[v] - centre[ci]
    vec = np.stack([np.bincount(ci, weights=x) for x in np.cross(pv, pu).T], axis=1)
    nrm = np.linalg.norm(vec, axis=1, keepdims=True)
    radius = np.bincount(ci, weights=np.linalg.norm(pu, axis=1)) / cnt
    centre += vec / np.maximum(nrm, 1e-300) * (dome * radius)[:, None]
    return ci, centre


def _chain_labels(e) -> np.ndarray:
    """Chain (connected component) of each of the half-edges ``e`` (b, 2), (b,) int64,
    numbered in order of their lowest vertex: :func:`render.cleaning.graph_labels` on the
    chains' vertices (numbered in vertex order; union-find, without scipy's graph
    validation, ~0.3 ms, most of a few hundred edges' cost)."""
    used, local = np.unique(e, return_inverse=True)
    local = local.reshape(-1, 2)
    return graph_labels(local[:, 0], local[:, 1], len(used))[local[:, 0]]


def coplanar_chains(vertices, chain, edges, tol):
    """Which chains of half-edges (``chain`` (b,) from :func:`fan_chains`, ``edges``
    (b, 2)) are plane loops lying in the plane of another such chain (to ``tol``, world
    units): the outer and inner rim of a wall open along a flat rim. Fans closing both
    would coincide (of opposite orientations).

    Returns
    -------
    (nc,) bool
    """
    nc = int(chain.max()) + 1 if len(chain) else 0
    out = np.zeros(nc, bool)
    if nc < 2:
        return out
    pts = np.asarray(vertices, np.float64)
    u = edges[:, 0]
    cnt = np.bincount(chain, minlength=nc)
    centre = np.stack([np.bincount(chain, weights=pts[u, k], minlength=nc)
                       for k in range(3)], axis=1) / cnt[:, None]
    vec = np.stack([np.bincount(chain, weights=x, minlength=nc)
                    for x in np.cross(pts[edges[:, 1]] - centre[chain],
                                      pts[u] - centre[chain]).T], axis=1)
    n = vec / np.maximum(np.linalg.norm(vec, axis=1, keepdims=True), 1e-300)
    off = np.abs(np.einsum("ij,ij->i", pts[u] - centre[chain], n[chain]))
    flat = np.zeros(nc)
    np.maximum.at(flat, chain, off)
    plane = np.flatnonzero((flat <= tol) & (cnt >= 3))
    if len(plane) < 2 or len(plane) > 1500:
        return out
    c, nn = centre[plane], n[plane]
    parallel = np.abs(nn @ nn.T) >= 1.0 - 1e-6
    dist = np.abs(np.einsum("jk,ik->ij", c, nn) - np.einsum("ik,ik->i", c, nn)[:, None])
    same = parallel & (dist <= tol)
    np.fill_diagonal(same, False)
    out[plane[same.any(axis=1)]] = True
    return out


def fans(vertices, edges, dome: float = 0.01, chains=None) -> np.ndarray:
    """One fan triangle (apex, v, u) per half-edge u -> v of ``edges`` (b, 2), the apex
    being that of its chain (:func:`fan_chains`; ``chains``: its result, when known).

    Returns
    -------
    (b, 3, 3) float64
    """
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if not len(e):
        return np.zeros((0, 3, 3))
    ci, apex = fan_chains(vertices, e, dome) if chains is None else chains
    pts = np.asarray(vertices, np.float64)
    return np.stack([apex[ci], pts[e[:, 1]], pts[e[:, 0]]], axis=1)


class CappedWinding:
    """Generalised winding number of a face set F from Embree rays.

    With C the :func:`fans` closing the :func:`unbalanced_edges` of F, F and C together are
    a closed, consistently oriented surface, so ``w_F(p) = W(p) - w_C(p)``: ``W`` is the
    signed count of the crossings of F and C by one ray from ``p`` (an integer, from Embree
    casts), ``w_C`` the winding number of the few caps (libigl, on the caps only). No
    hierarchy is built over F: the cost is an Embree scene (shared with the tracer when
    given) and a few casts per point.

    Parameters
    ----------
    vertices : (nv, 3) float
    faces : (nf, 3) int
        F.
    scene : embreex EmbreeScene, optional
        A scene whose primitive ids index ``counted`` (default: a new scene of F).
    counted : (n_scene,) bool, optional
        Which scene primitives belong to F (default: all).
    step : float
        Re-cast offset (world units).
    max_hits : int
    cap_edges : (b, 2) int64, optional
        :func:`unbalanced_edges` of F, when already known.
    """

    def __init__(self, vertices, faces, scene=None, counted=None, step=1e-6, max_hits=256,
                 cap_edges=None):
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        self.cap_edges = unbalanced_edges(faces, len(vertices)) if cap_edges is None \
            else cap_edges
        # the chains of the caps (opening_samples takes them from here)
        self.chains = fan_chains(vertices, self.cap_edges) if len(self.cap_edges) else None
        self.caps = fans(vertices, self.cap_edges, chains=self.chains)
        self.scene = scene if scene is not None else embree_scene(vertices, faces)
        self.counted = counted
        self._vertices, self._box = vertices, None  # (on_lines: the box of F and its caps)
        self.step = float(step)
        self.max_hits = int(max_hits)
        self._cap_scene = self._cap_field = None
        if len(self.caps):
            cv = self.caps.reshape(-1, 3)
            cf = np.arange(len(cv)).reshape(-1, 3)
            self._cap_scene = embree_scene(cv, cf)
            self._cap_field = WindingField(cv, cf)

    def crossings(self, org, dirs, prims: bool = False):
        """Signed crossings (``ray, t, sign``; +1 = leaving) of F and its caps by rays from
        ``org`` along unit ``dirs`` ((n, 3) or (1, 3)), sorted along each ray; with
        ``prims``, also the scene primitive crossed (-1: a cap)."""
        from ._crossings import collect_crossings

        org32 = np.ascontiguousarray(org, dtype=np.float32)
        d32 = np.ascontiguousarray(dirs, dtype=np.float32)
        ray, t, prim, enter = collect_crossings(self.scene, org32, d32, self.step,
                                                self.max_hits)
        if self.counted is not None:
            keep = self.counted[prim]
            ray, t, prim, enter = ray[keep], t[keep], prim[keep], enter[keep]
        if self._cap_scene is not None:
            cr, ct, _, ce = collect_crossings(self._cap_scene, org32, d32, self.step,
                                              self.max_hits)
            ray, t, enter = (np.concatenate([ray, cr]), np.concatenate([t, ct]),
                             np.concatenate([enter, ce]))
            prim = np.concatenate([prim, np.full(len(cr), -1, np.int64)])
        o = np.lexsort((t, ray))
        if prims:
            return ray[o], t[o], np.where(enter[o], -1, 1), prim[o]
        return ray[o], t[o], np.where(enter[o], -1, 1)

    def at_rays(self, org, dirs, ray, s, events=None) -> np.ndarray:
        """w_F at the points ``org[ray] + s * dirs[ray]``; ``events`` are the crossings of
        the rays (:meth:`crossings`), computed when not given."""
        org = np.asarray(org, dtype=np.float64)
        d = np.asarray(dirs, dtype=np.float64)
        s = np.asarray(s, dtype=np.float64)
        er, et, es = self.crossings(org, d) if events is None else events
        # W at s = the sum of the signs of the crossings beyond s on the same ray
        span = float(max(et.max(initial=0.0), s.max(initial=0.0))) + 1.0
        suffix = np.concatenate([np.cumsum(es[::-1])[::-1], [0]])
        ray_end = np.searchsorted(er, np.arange(len(org)), side="right")
        pos = np.searchsorted(er * span + et, ray * span + s, side="right")
        W = suffix[pos] - suffix[ray_end[ray]]
        if self._cap_field is None:
            return W.astype(np.float64)
        dd = d if len(d) == 1 else d[ray]
        return W - self._cap_field(org[ray] + dd * s[:, None])

    def __call__(self, points, seed: int = 0) -> np.ndarray:
        """w_F at (k, 3) ``points`` (one ray each, in random directions)."""
        return self.many([points], seed)[0]

    def many(self, point_sets, seed: int = 0) -> list:
        """``[self(p, seed) for p in point_sets]``, the rays of all sets cast together:
        one pass of re-casts instead of one per set (each ray's crossings do not depend
        on the others, and each set gets the directions and the arithmetic of its own
        call, so the values are the same)."""
        sets = [np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in point_sets]
        dirs = []
        for p in sets:
            d = np.random.default_rng(seed).normal(size=p.shape)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            dirs.append(d)
        if len(sets) == 1:
            k = len(sets[0])
            return [self.at_rays(sets[0], dirs[0], np.arange(k), np.zeros(k))]
        er, et, es = self.crossings(np.concatenate(sets), np.concatenate(dirs))
        first = np.cumsum([0] + [len(p) for p in sets])
        cut = np.searchsorted(er, first)
        return [self.at_rays(p, d, np.arange(len(p)), np.zeros(len(p)),
                             events=(er[cut[i]:cut[i + 1]] - first[i], et[cut[i]:cut[i + 1]],
                                     es[cut[i]:cut[i + 1]]))
                for i, (p, d) in enumerate(zip(sets, dirs))]

    def on_lines(self, points, seed: int = 0, tries: int = 3, reject=None):
        """w_F at (k, 3) ``points`` from whole lines through them, checked.

        Each point gets a line in a random direction, cast from beyond the bounding box
        of F and its caps; w_F at the point is the signed count of the crossings beyond
        it, minus the caps' winding number. The crossings of a whole line with the closed
        surface F + caps sum to 0, unless one was missed or doubled (a ray returns only
        one of two coincident faces, a crossing within a re-cast step of another,
        ``max_hits`` reached): a point whose line does not sum to 0, or one of whose
        crossings ``reject`` flags (``reject(org, dirs, t, prim)`` on the crossings of F:
        (c, 3) float32 line starts and directions, (c,) parameters and scene primitives,
        returns (c,) bool; e.g. a face with a coincident face of the other orientation,
        where a missed pair would go unseen), is tried again along another line, up to
        ``tries`` lines.

        Returns
        -------
        w : (k,) float64
            Where ``ok``.
        ok : (k,) bool
            A line summed to 0 (elsewhere ``w`` is 0: the caller decides those points).
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        k = len(points)
        w, ok = np.zeros(k), np.zeros(k, bool)
        if not k:
            return w, ok
        if self._box is None:
            lo, hi = column_bounds(self._vertices)
            if len(self.caps):
                clo, chi = column_bounds(self.caps.reshape(-1, 3))
                lo, hi = np.minimum(lo, clo), np.maximum(hi, chi)
            self._box = (0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo)))
        centre, radius = self._box
        rng = np.random.default_rng(seed)
        todo = np.arange(k)
        for _ in range(tries):
            d = rng.normal(size=(len(todo), 3))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            p = points[todo]
            back = np.linalg.norm(p - centre, axis=1) + radius * 1.01 + 10 * self.step
            org = p - back[:, None] * d
            er, et, es, ep = self.crossings(org, d, prims=True)
            total = np.bincount(er, weights=es, minlength=len(todo))
            beyond = np.bincount(er, weights=es * (et > back[er]), minlength=len(todo))
            good = total == 0
            if reject is not None:
                c = np.flatnonzero((ep >= 0) & good[er])
                if len(c):
                    r = er[c]
                    bad = reject(org[r].astype(np.float32), d[r].astype(np.float32),
                                 et[c].astype(np.float32), ep[c])
                    good[r[bad]] = False
            w[todo[good]] = beyond[good]
            ok[todo[good]] = True
            todo = todo[~good]
            if not len(todo):
                break
        if self._cap_field is not None and ok.any():
            w[ok] -= self._cap_field(points[ok])
        return w, ok
