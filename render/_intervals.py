"""The re-cast loops of the thickness tracer (private to :mod:`render.raycast`).

embreex casts one closest hit per ray and has no ``tnear``: every crossing is found by
re-casting the live rays from just past the previous hit. The loops keep compact arrays of
the live rays only (a ray leaves them at its first miss), advance float32 origins in place
and do the interval bookkeeping with a winding counter clamped at zero, vectorised over
the live rays. A hit on the same triangle as the ray's previous hit is skipped (a line
crosses a triangle once; grazing rays can be returned the same face again).
"""

from __future__ import annotations

import functools
import logging

import numpy as np

from ._crossings import _advance, _dot
from ._embree import embree_scene
from ._prepare import SOLID, Prepared
from ._stacked import coincident_count
from .cleaning import _in_sorted, _ranges, _rows_all, used_vertices
from .camera import Camera

log = logging.getLogger(__name__)


def _ray_box(origins, directions, lo, hi):
    """Slab test. Returns (t_enter, t_exit) float64 (n,); t_enter > t_exit = miss."""
    d = directions.astype(np.float64)
    d = np.where(d == 0.0, 1e-300, d)  # no nan: +-huge parameters for parallel slabs
    inv = 1.0 / d
    t1 = (lo - origins) * inv
    t2 = (hi - origins) * inv
    a = np.minimum(t1, t2)
    b = np.maximum(t1, t2)
    t_enter = np.maximum(np.maximum(a[:, 0], a[:, 1]), a[:, 2])
    t_exit = np.minimum(np.minimum(b[:, 0], b[:, 1]), b[:, 2])
    return np.maximum(t_enter, 0.0), t_exit


@functools.lru_cache(maxsize=32)
def _tile_order(nr: int, nc: int, tile: int = 8):
    """Row and column indices of an (nr, nc) block visited tile by tile (tile x tile
    pixels, row-major inside each tile): neighbouring rays traverse the same BVH nodes,
    which makes Embree's casts 5-10 % faster than plain row-major order.

    Cached (a tracer sees the same few block sizes again and again): the arrays are
    read-only."""
    r, c = _tile_order_uncached(nr, nc, tile)
    r.flags.writeable = False
    c.flags.writeable = False
    return r, c


def _tile_order_uncached(nr: int, nc: int, tile: int):
    pr, pc = -(-nr // tile) * tile, -(-nc // tile) * tile
    shape = (pr // tile, tile, pc // tile, tile)
    r = np.broadcast_to(np.arange(pr).reshape(shape[0], tile, 1, 1), shape)
    c = np.broadcast_to(np.arange(pc).reshape(1, 1, shape[2], tile), shape)
    r = r.transpose(0, 2, 1, 3).ravel()
    c = c.transpose(0, 2, 1, 3).ravel()
    if pr == nr and pc == nc:
        return r.copy(), c.copy()
    keep = (r < nr) & (c < nc)
    return r[keep], c[keep]


def _camera_rays(camera: Camera, bounds, pad, sphere=None):
    """Unit rays of the pixels whose rays can reach the mesh's bounding box (and, when
    ``sphere`` = (centre (3,), radius) is given, its bounding sphere: a ray that passes
    farther than radius + ``pad`` from the centre cannot hit anything and is not cast).

    Returns
    -------
    ids : (k,) int64
        Row-major pixel indices (visited in tiles, see :func:`_tile_order`).
    start : (k, 3) float32
        Ray points advanced to just before the box (parameter ``t0``).
    dirs : (k, 3) float32 or (1, 3) float64
        Unit world directions ((1, 3) for orthographic cameras).
    t0 : (k,) float64 or float
    cos : (k,) float64 or float
        Cosine between each ray and the viewing axis (depth = t * cos).
    """
    h, w = camera.height, camera.width
    lo, hi = bounds[0] - pad, bounds[1] + pad
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    pix, depth = camera.project(corners)
    rot = np.asarray(camera.pose[:3, :3])
    pos = np.asarray(camera.pose[:3, 3])
    zmin, zmax = float(depth.min()), float(depth.max())
    if zmax <= 0:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((1, 3)), 0.0, 1.0
    r0, r1, c0, c1 = 0, h, 0, w
    if camera.is_orthographic or zmin > 0:
        c0 = int(np.clip(np.floor(pix[:, 0].min() - 0.5), 0, w))
        c1 = int(np.clip(np.ceil(pix[:, 0].max() + 0.5), 0, w))
        r0 = int(np.clip(np.floor(pix[:, 1].min() - 0.5), 0, h))
        r1 = int(np.clip(np.ceil(pix[:, 1].max() + 0.5), 0, h))
    if c1 <= c0 or r1 <= r0:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((1, 3)), 0.0, 1.0
    hx, hy = camera._half_extent()
    rows, cols = _tile_order(r1 - r0, c1 - c0)  # local to the block, read-only
    # image-plane coordinates per column / row of the block
    xs = ((np.arange(c0, c1) + 0.5) * (2.0 / w) - 1.0) * hx
    ys = (1.0 - (np.arange(r0, r1) + 0.5) * (2.0 / h)) * hy
    if sphere is not None:
        near = _near_sphere(camera, xs, ys, sphere, pad)
        if near is not None and not near.all():
            sel = np.flatnonzero(near.ravel()[rows * (c1 - c0) + cols])
            if not len(sel):
                return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((1, 3)), 0.0, 1.0
            rows, cols = rows[sel], cols[sel]
    xg, yg = xs[cols], ys[rows]
    rows = rows + r0
    cols = cols + c0
    ids = rows * w + cols
    fwd = -rot[:, 2]
    t0 = max(zmin - pad, 0.0)
    if camera.is_orthographic:
        base = pos + fwd * t0
        start = np.empty((len(ids), 3), np.float32)
        for k in range(3):
            start[:, k] = xg * rot[k, 0] + yg * rot[k, 1] + base[k]
        return ids, start, fwd[None, :], t0, 1.0
    # perspective: unit directions; t >= depth along a unit ray, so start at zmin
    inv = 1.0 / np.sqrt(xg * xg + yg * yg + 1.0)
    dirs = np.empty((len(ids), 3), np.float32)
    start = np.empty((len(ids), 3), np.float32)
    for k in range(3):
        dk = (xg * rot[k, 0] + yg * rot[k, 1] - rot[k, 2]) * inv
        dirs[:, k] = dk
        start[:, k] = dk * t0 + pos[k]
    return ids, start, dirs, t0, inv


def _near_sphere(camera: Camera, xs, ys, sphere, pad):
    """(len(ys), len(xs)) bool: whether the ray through image-plane point (x, y) passes
    within radius + ``pad`` of the sphere's centre (``sphere`` = (centre (3,), radius));
    None when every ray may hit (a perspective camera inside the sphere)."""
    rot = np.asarray(camera.pose[:3, :3])
    pos = np.asarray(camera.pose[:3, 3])
    # camera-frame position of the centre; the ray of (x, y) misses the sphere when
    # its distance to the centre exceeds the radius (conservative by `pad`)
    cc = rot.T @ (np.asarray(sphere[0], dtype=np.float64) - pos)
    r2 = (float(sphere[1]) + pad) ** 2
    if camera.is_orthographic:
        return (xs[None, :] - cc[0]) ** 2 + (ys[:, None] - cc[1]) ** 2 <= r2
    # unit direction u = (x, y, -1) / |.|: distance^2 = |c|^2 - (c . u)^2 where
    # the centre is in front (c . u > 0); a camera inside the sphere keeps all rays
    c2 = float(cc @ cc)
    if c2 <= r2:
        return None
    cu = (xs[None, :] * cc[0] - cc[2]) + ys[:, None] * cc[1]
    return (cu > 0) & (cu * cu >= (c2 - r2) * ((xs * xs)[None, :] + (ys * ys + 1.0)[:, None]))


def _csr(rows, values, n):
    """CSR of (row, value) pairs: ``(indptr (n + 1,), values ordered by row)``."""
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(rows, minlength=n), out=indptr[1:])
    return indptr, values[np.argsort(rows, kind="stable")]


def hull_signs(p: Prepared, tol: float = 1e-7, parallel: float = 1e-9) -> np.ndarray:
    """Which faces lie on the convex hull of the mesh, and which side faces out.

    A face lies on the hull when its three corners lie on the plane of a hull facet
    (within ``tol`` x scale; the facet planes are supporting planes of the mesh) and its
    normal is that plane's normal (``1 - |cos| <= parallel``); the sign says which side of
    the face is outside. The facets tried for a face are those of its corners: the hull
    facets at a hull vertex; for a coplanar point the facet qhull reports it with and
    those of its nearest hull vertex. One qhull call and O(faces) array work, no ray
    casting. Faces that fail the test (a corner off
    the hull, float32 noise above the tolerances) are left at 0 and are simply re-cast
    past as usual.

    Returns
    -------
    (nf,) int8
        +1 (normal points out of the hull), -1 (reversed normal does), 0 (not on the hull).
    """
    out = np.zeros(len(p.faces), np.int8)
    v = np.asarray(p.vertices, dtype=np.float64)
    try:
        from scipy.spatial import ConvexHull

        hull = ConvexHull(v, qhull_options="Qc")  # Qc: also list the coplanar points
    except (RuntimeError, ValueError):  # a flat or degenerate point set has no hull
        log.debug("no convex hull", exc_info=True)
        return out
    simp = np.asarray(hull.simplices, dtype=np.int64)
    if len(simp) < 4:
        return out
    eq = np.asarray(hull.equations, dtype=np.float64)  # outward unit normal, offset
    cop = np.asarray(hull.coplanar, dtype=np.int64).reshape(-1, 3)
    # (point, facet) pairs: the facets of every hull vertex; for the points qhull kept as
    # coplanar the facet they are coplanar with and the facets of their nearest vertex
    # (a point on an edge of a flat facet may be reported with the neighbouring one)
    pt = simp.reshape(-1)
    fc = np.repeat(np.arange(len(simp)), 3)
    indptr, facet_of = _csr(pt, fc, len(v))
    near = cop[:, 2]
    k = indptr[near + 1] - indptr[near]
    pt = np.concatenate([pt, cop[:, 0], np.repeat(cop[:, 0], k)])
    fc = np.concatenate([fc, cop[:, 1], facet_of[_ranges(indptr[near], k)]])
    indptr, facet_of = _csr(pt, fc, len(v))
    deg = np.diff(indptr)
    f = np.asarray(p.faces, dtype=np.int64)
    fi = np.flatnonzero(_rows_all(deg[f] > 0))  # all three corners on the hull
    if not len(fi):
        return out
    # candidate (face, facet) pairs: the facets of each of the three corners
    reps, facets = [], []
    for j in range(3):
        corner = f[fi, j]
        reps.append(np.repeat(np.arange(len(fi)), deg[corner]))
        facets.append(facet_of[_ranges(indptr[corner], deg[corner])])
    rep, facet = np.concatenate(reps), np.concatenate(facets)
    fv = v[f[fi]]  # (k, 3, 3)
    n = np.cross(fv[:, 1] - fv[:, 0], fv[:, 2] - fv[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    e = eq[facet]
    cos = np.einsum("ij,ij->i", n[rep], e[:, :3])
    dist = np.abs(np.einsum("ikj,ij->ik", fv[rep], e[:, :3]) + e[:, 3:]).max(axis=1)
    inplane = dist <= tol * p.scale
    sign = np.where(inplane & (cos >= 1 - parallel), 1,
                    np.where(inplane & (cos <= parallel - 1), -1, 0)).astype(np.int8)
    # a face is on the hull if any of its candidate facets says so (+1 preferred)
    best = np.zeros(len(fi), np.int8)
    np.minimum.at(best, rep[sign < 0], -1)
    np.maximum.at(best, rep[sign > 0], 1)
    out[fi] = best
    return out


def _convexity(v, f, connected: bool = False):
    """trimesh's ``is_watertight and is_winding_consistent and is_convex`` of the mesh
    (v float64 (n, 3), f int64 (m, 3)), computed with sorts of integer edge keys; None
    when the answer is within rounding of trimesh's threshold (then ask trimesh).
    ``connected``: the faces are known to form one connected set (not checked again).

    trimesh: closed (every edge in exactly two faces), consistently wound, one connected
    vertex set (unused vertices count as bodies), and for every pair of faces sharing an
    edge (both with area > 1e-12) the unshared vertex of the second lies less than
    1e-5 x scale above the first's plane. Both orders of every pair are evaluated, so a
    clear answer here is trimesh's answer whichever order it takes.
    """
    from .cleaning import corner_columns, cross_columns, norm_columns

    nv = len(v)
    vt = np.ascontiguousarray(v.T)  # columns: much faster reductions and gathers
    # trimesh's mesh.scale (all vertices used)
    lo, hi = np.array([x.min() for x in vt]), np.array([x.max() for x in vt])
    scale = float(np.linalg.norm(hi - lo))
    # quick certificates of non-convexity first
    if _above_sampled_planes(v, f, 1e-3 * scale):
        return False
    if np.bincount(f.reshape(-1), minlength=nv).min() == 0:
        return False  # an unused vertex is a body of its own for trimesh
    thr = 1e-5 * scale
    margin = 1e-9 * scale
    c = corner_columns(v, f)
    nrm = cross_columns([c[1][k] - c[0][k] for k in range(3)],
                        [c[2][k] - c[0][k] for k in range(3)])
    area = norm_columns(nrm) / 2.0
    unit = [x / np.maximum(2.0 * area, 1e-300) for x in nrm]

    def above(face, base, other):  # height of vertex `other` over the plane of `face`
        return sum((vt[k].take(other) - vt[k].take(base)) * unit[k].take(face)
                   for k in range(3))

    if _concave_neighbours(f, area, above, thr + margin):
        return False
    return _edge_verdict(f, nv, area, above, thr, margin, connected)


def _above_sampled_planes(v, f, height) -> bool:
    """Certificate of non-convexity: a vertex more than ``height`` above the plane of one
    of 16 faces spread over the mesh (neither convex for trimesh, except a finely
    tessellated dented mesh, which its local edge test can call convex although it is
    not: the general loop is right for it too)."""
    tri = v[f[np.unique(np.linspace(0, len(f) - 1, 16).astype(np.int64))]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1)
    keep = length > 2e-12
    if not keep.any():
        return False
    n = n[keep] / length[keep, None]
    off = np.einsum("ij,ij->i", tri[keep, 0], n)
    # every 64th vertex first, by a margin far above the rounding of a dot product (a
    # non-convex mesh nearly always has such a vertex, and then all vertices would
    # answer the same); then all of them
    sub = v[::64]
    margin = 1e-6 * height + 1e-12 * float(np.abs(sub).max(initial=0.0))
    if ((sub @ n.T).max(axis=0) - off).max() > height + margin:
        return True
    # max over vertices, then minus the offset: the same bits as the max of the
    # differences (rounding is monotonic)
    return bool(((v @ n.T).max(axis=0) - off).max() > height)


def _concave_neighbours(f, area, above, limit) -> bool:
    """Certificate of non-convexity: faces stored one after the other usually share an
    edge (strips, fans); one such pair concave both ways by more than ``limit`` settles it
    (trimesh also answers False when the mesh is not closed, so closedness need not be
    known for this)."""
    a = np.ascontiguousarray(f[:-1].T)
    b = np.ascontiguousarray(f[1:].T)
    in_a = [(b[j] == a[0]) | (b[j] == a[1]) | (b[j] == a[2]) for j in range(3)]
    in_b = [(a[j] == b[0]) | (a[j] == b[1]) | (a[j] == b[2]) for j in range(3)]
    pair = np.flatnonzero((in_a[0].astype(np.int8) + in_a[1] + in_a[2] == 2)
                          & (area[:-1] > 1e-12) & (area[1:] > 1e-12))
    if not len(pair):
        return False
    # the vertex of one face that the other lacks, and a shared one
    ob = np.where(~in_a[0][pair], b[0][pair], np.where(~in_a[1][pair], b[1][pair],
                                                       b[2][pair]))
    oa = np.where(~in_b[0][pair], a[0][pair], np.where(~in_b[1][pair], a[1][pair],
                                                       a[2][pair]))
    shared = np.where(in_b[0][pair], a[0][pair], a[1][pair])
    return bool((np.minimum(above(pair, shared, ob), above(pair + 1, shared, oa))
                 > limit).any())


def _edge_verdict(f, nv, area, above, thr, margin, connected):
    """The edge test of :func:`_convexity` once the certificates are passed: closed,
    consistently wound, connected, and every pair of faces across an edge convex."""
    from .cleaning import components as _components, directed_edges as _directed_edges

    src, dst = _directed_edges(f)
    if (src == dst).any():
        return False  # a face with a repeated vertex (prepare drops them)
    # closed and consistently wound: every undirected edge used exactly twice, once in
    # each direction (the directed edges are distinct and their reverses are the same set)
    und = np.minimum(src, dst) * nv + np.maximum(src, dst)
    order = np.argsort(und)
    su = und[order]
    if len(su) % 2 or not (su[0::2] == su[1::2]).all() or \
            not (su[1:-1:2] != su[2::2]).all():
        return False  # not watertight
    h1, h2 = order[0::2], order[1::2]
    up = src[h1] < dst[h1]
    if (up == (src[h2] < dst[h2])).any():
        return False  # not consistently wound
    if not connected and _components(f, nv).max() != 0:
        return False
    e = np.where(up, h1, h2)  # one directed edge per undirected edge ...
    r = np.where(up, h2, h1)  # ... and its reverse
    fa, fb = e // 3, r // 3
    # the vertex of a face opposite its edge j (j -> j+1) is corner j+2
    flat = f.reshape(-1)
    oa = flat.take(fa * 3 + (e % 3 + 2) % 3)
    ob = flat.take(fb * 3 + (r % 3 + 2) % 3)
    ok = (area.take(fa) > 1e-12) & (area.take(fb) > 1e-12)
    if not ok.any():
        return False
    e, fa, fb, oa, ob = e[ok], fa[ok], fb[ok], oa[ok], ob[ok]
    base = src.take(e)
    p_ab, p_ba = above(fa, base, ob), above(fb, base, oa)
    # (max and min over all pairs: the same verdict in any pair order)
    if np.maximum(p_ab, p_ba).max() < thr - margin:
        return True
    if np.minimum(p_ab, p_ba).max() > thr + margin:
        return False
    return None


def _is_convex_solid(p: Prepared) -> bool:
    """Whether the prepared mesh is a single closed solid whose every edge is convex
    (trimesh's test, answered by :func:`_convexity` unless it is a close call)."""
    if p.info.get("bodies") != 1 or p.info.get("solid_bodies") != 1 or len(p.faces) < 4:
        return False
    if (np.asarray(p.kind) != SOLID).any():
        return False  # e.g. a body solid by winding number: open, so not watertight
    v = p.vertices.astype(np.float64)
    f = p.faces.astype(np.int64)
    # prepare found one body; with no face dropped or added since, these faces are it
    info = p.info
    same_faces = not (info.get("degenerate_dropped", 1) or info.get("fins_dropped", 1)
                      or info.get("holes_filled", 1))
    verdict = _convexity(v, f, connected=same_faces)
    if verdict is None:
        import trimesh

        m = trimesh.Trimesh(v, p.faces, process=False)
        try:
            verdict = bool(m.is_watertight and m.is_winding_consistent and m.is_convex)
        except Exception:  # trimesh's adjacency code on an odd mesh: take the general path
            log.debug("convexity test failed", exc_info=True)
            return False
    return bool(verdict) and _sphere_topology(f)


def _sphere_topology(f) -> bool:
    """Whether a closed surface (every edge in exactly two faces) whose every edge is
    convex has the topology of a sphere: V - E + F = 2 over the vertices used, with
    E = 3F / 2. Convex edges alone also hold for convex bodies that touch at a vertex
    (V - E + F = 3 for two), where one backward cast would count the gap between them as
    material. (Checking the convex hull's volume as well costs a qhull run, over a second
    per 100k vertices: more than the shortcut saves.)"""
    used = int(np.count_nonzero(np.bincount(np.asarray(f).reshape(-1))))
    return 2 * used - len(f) == 4


def _cast_convex(scene, org, dirs, t0, step, length):
    """Two casts per ray for a single convex solid: forwards to the entry, backwards from
    ``length`` past it to the exit.

    Returns the same tuple as :func:`_cast` for all rays, and the indices of the rays whose
    two hits are not an entry followed by an exit (they must go through :func:`_cast`).
    """
    n = len(org)
    shared = dirs.shape[0] == 1
    o_thick, o_first, o_last = np.zeros(n), np.zeros(n), np.zeros(n)
    o_hits = np.zeros(n, np.int32)
    o_bad = np.zeros(n, np.int8)
    o_in = np.zeros(n, bool)
    res = scene.run(org, dirs, output=1)
    hit = np.flatnonzero(res["primID"] >= 0)
    if not len(hit):
        return (o_thick, o_first, o_last, o_hits, o_bad, o_in), hit
    d = dirs if shared else np.take(dirs, hit, axis=0)
    tf = res["tfar"][hit]
    ng = np.take(res["Ng"], hit, axis=0)
    enter = _dot(ng, d) < 0
    far = np.float32(length)
    back_org = np.take(org, hit, axis=0)
    _advance(back_org, d, tf + far)
    rb = scene.run(back_org, -d, output=1)
    pb = rb["primID"]
    tb = rb["tfar"].astype(np.float64)
    exit_ = _dot(rb["Ng"], d) > 0
    span = float(far) - tb  # from the entry to the exit
    # a line crosses a triangle once: the same triangle from both sides is a graze
    ok = enter & (pb >= 0) & exit_ & (span > step) & (pb != res["primID"][hit])
    t1 = t0[hit] + tf
    good = hit[ok]
    o_first[good] = t1[ok]
    o_last[good] = t1[ok] + span[ok]
    o_thick[good] = span[ok]
    o_hits[good] = 2
    return (o_thick, o_first, o_last, o_hits, o_bad, o_in), hit[~ok]


# bits of the ray code of :func:`_cast` (bit 0: unresolved)
CLAMPED = 2  # an exit of a solid was clamped
FIRST_EXIT = 8  # its first crossing was an exit of a solid (it may start inside)


def _bad_code(w, flag, net, hit):
    """Ray code of finished rays (see :func:`_cast`)."""
    bad = (w != 0) | (flag != 0) | (net < 0) | hit
    return bad.astype(np.int8) | (flag & np.int8(CLAMPED | FIRST_EXIT))


# multipliers of the int64 plane hash of :func:`contact_faces` (wrapping arithmetic)
_PLANE_HASH = (np.int64(0x9E3779B97F4A7C15 - (1 << 64)), np.int64(0x7F4A7C159E3779B9),
               np.int64(0x3C6EF372FE94F82B), np.int64(0x1B873593))


def contact_faces(vertices, faces, solid, tol_normal: float = 1e-3,
                  tol_offset: float = 1e-4, keys=None):
    """Solid faces in a plane that holds solid faces of both orientations: where closed
    parts touch face to face (coincident opposite faces, triangulated differently). A ray
    crossing there is returned only one of the coincident faces, so its counter cannot see
    the second part. Planes are compared after rounding the unit normal to ``tol_normal``
    and the offset to ``tol_offset`` x the mesh size, on two grids shifted by half a cell
    (a plane split by one grid's rounding is whole on the other). A false contact face
    only costs one short cast per crossing (:func:`_paired` checks the coincidence).

    About 0.2 us per face: the normals column by column, and per grid one sort of the
    plane keys of each orientation (a key in both is a contact plane).

    Parameters
    ----------
    vertices : (nv, 3) float
    faces : (nf, 3) int
    solid : (nf,) bool
    keys : tuple, optional
        :func:`plane_keys` of the same arguments (computed here when None).

    Returns
    -------
    (nf,) int8 or None (no contact face)
        +1 / -1: a contact face and the sign of its normal's canonical orientation (the
        first component of the normal that does not round to 0 positive); 0 for the
        others.
    """
    if keys is None:
        keys = plane_keys(vertices, faces, solid, tol_normal, tol_offset)
    if keys is None:
        return None
    idx, sign, *keys = keys
    pos = sign > 0
    on = None
    for key in keys:
        kp, kn = np.sort(key[pos]), key[~pos]
        if not len(kp) or not len(kn):
            return None  # one orientation only
        both = np.unique(kn[_in_sorted(kn, kp)])  # planes with faces of both orientations
        if len(both):
            hit = _in_sorted(key, both)
            on = hit if on is None else on | hit
    if on is None:
        return None
    out = np.zeros(len(faces), np.int8)
    out[idx[on]] = sign[on]
    return out


_BLOCK = 16384  # faces per block of :func:`_plane_keys`


def plane_keys(vertices, faces, solid, tol_normal: float = 1e-3, tol_offset: float = 1e-4):
    """The rounded planes of the solid faces, as :func:`contact_faces` and
    :func:`render._stacked.stacked_faces` compare them.

    Returns
    -------
    tuple or None (fewer than 2 solid faces)
        ``(idx (k,) int64, sign (k,), key (k,) int64, key (k,) int64)``: the solid faces
        with a normal, the sign of their normal's canonical orientation and their plane
        keys on the two grids (:func:`_plane_keys`).
    """
    idx = np.flatnonzero(solid)
    if len(idx) < 2:
        return None
    vt = np.ascontiguousarray(np.asarray(vertices).T, dtype=np.float64)
    f = np.asarray(faces)
    ft = np.ascontiguousarray((f if len(idx) == len(f) else f[idx]).T)
    size = float(max(x.max() - x.min() for x in vt)) or 1.0
    # face by face arithmetic in blocks that stay in the CPU cache (2x faster here)
    parts = [_plane_keys(vt, ft[:, i:i + _BLOCK], tol_normal, tol_offset * size)
             for i in range(0, len(idx), _BLOCK)]
    ok, sign, key0, key1 = (np.concatenate(x) for x in zip(*parts))
    return idx[ok], sign, key0, key1


def _plane_keys(vt, ft, tol_normal, tol_offset):
    """Plane keys of the faces ``ft`` (3, m) of vertices ``vt`` (3, nv) float64 for
    :func:`contact_faces`.

    Returns ``(ok (m,) bool, sign (k,), key (k,), key (k,))`` for the k faces with a
    normal (``ok``): the sign of the canonical orientation and one int64 hash of the
    rounded plane (wrapping; a collision only adds contact faces) per grid (shifted by
    0 and by half a cell)."""
    from .cleaning import cross_columns, norm_columns

    c0, c1, c2 = ([vt[k].take(ft[i]) for k in range(3)] for i in range(3))
    nrm = cross_columns([c1[k] - c0[k] for k in range(3)], [c2[k] - c0[k] for k in range(3)])
    length = norm_columns(nrm)
    ok = length > 0
    if not ok.all():
        length, nrm, c0 = length[ok], [x[ok] for x in nrm], [x[ok] for x in c0]
    nrm = [x / length for x in nrm]
    # canonical orientation: the first component that does not round to 0 is positive
    # (np.round(x) != 0 exactly when |x| > 0.5: halves round to even); the first one
    # nearly always
    sign = np.where(nrm[0] > 0, 1, -1)
    rest = np.flatnonzero(~(np.abs(nrm[0] / tol_normal) > 0.5))
    for k in (1, 2):
        x = nrm[k][rest]
        nz = np.abs(x / tol_normal) > 0.5
        sign[rest[nz]] = np.where(x[nz] > 0, 1, -1)
        rest = rest[~nz]
    sign[rest] = 1
    cn = [x * sign / tol_normal for x in nrm]  # canonical normal, in cells
    # the offset n . v0, summed in np.einsum's order ((x0 + x2) + x1: the same bits)
    dot = [nrm[k] * c0[k] for k in range(3)]
    cd = ((dot[0] + dot[2]) + dot[1]) * sign / tol_offset
    keys = []
    with np.errstate(over="ignore"):
        for shift in (0.0, 0.5):
            key = np.floor(cd + shift).astype(np.int64) * _PLANE_HASH[3]
            for k in range(3):
                key += np.floor(cn[k] + shift).astype(np.int64) * _PLANE_HASH[k]
            keys.append(key)
    return ok, sign, keys[0], keys[1]


def contact_scenes(vertices, faces, csign, robust: bool = True):
    """``(csign, scene of the +1 contact faces, scene of the -1 ones)`` for :func:`_cast`
    (a scene is None when it has no face; primitive ids are not used). Each scene holds
    the vertices of its faces only (the same triangles, in the same order, so the same
    BVH and hits: not a copy of every vertex of the mesh, ~4.6 ms per scene at 890k)."""
    out = [csign]
    for s in (1, -1):
        f = np.asarray(faces)[csign == s]
        if len(f):
            out.append(embree_scene(*used_vertices(vertices, f), robust))
        else:
            out.append(None)
    return tuple(out)


def _paired(contact, cs, org, dirs, tf, e):
    """Which contact crossings (signs ``cs`` (c,), ray starts ``org`` (c, 3), hits at
    ``tf``) have a coincident contact face of the other orientation (within ``2 e``): a
    crossing from one part into another that touches it, exit and entry at once."""
    _, pos_scene, neg_scene = contact
    back = (tf - np.float32(e)).astype(np.float32)
    p = org.copy()
    _advance(p, dirs, back)
    out = np.zeros(len(cs), bool)
    for s, scene in ((1, neg_scene), (-1, pos_scene)):
        sel = np.flatnonzero(cs == s)
        if len(sel) and scene is not None:
            d = dirs if dirs.shape[0] == 1 else np.take(dirs, sel, axis=0)
            r = scene.run(np.ascontiguousarray(p[sel]), d, output=1)
            out[sel] = (r["primID"] >= 0) & (r["tfar"] < np.float32(2 * e))
    return out


class _Live:
    """The live rays of :func:`_cast`: compact per-ray arrays (a ray leaves them when it
    misses or leaves the convex hull) and the result arrays they are finished into.

    ``idx`` maps live positions to result rows (None until the first cast: all rays, in
    order). The counter state (``thick``, ``tlast``, ``w``, ``net``, ``flag``, ``nh``,
    ``lastp``) exists from the first crossing on.
    """

    STATE = ("thick", "tlast", "w", "net", "flag", "nh", "lastp")

    def __init__(self, org, dirs, t0):
        n = len(org)
        self.out = (np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, np.int32),
                    np.zeros(n, np.int8), np.zeros(n, bool))
        self.org, self.dirs = org, dirs
        self.shared = dirs.shape[0] == 1
        self.tb = np.broadcast_to(np.asarray(t0, dtype=np.float64), (n,))
        self.idx = None
        for name in self.STATE:
            setattr(self, name, None)

    def finish(self, sel, hit):
        """Write the results of the live rays at positions ``sel`` (None: all of them);
        ``hit``: they still hit something (cut at ``max_hits``: unresolved)."""
        o_thick, _, o_last, o_hits, o_bad, o_in = self.out
        if sel is None:
            ids, thick, tlast, nh, w, flag, net = (self.idx, self.thick, self.tlast, self.nh,
                                                   self.w, self.flag, self.net)
        else:
            ids = self.idx[sel]
            thick, tlast, nh, w, flag, net = (self.thick[sel], self.tlast[sel], self.nh[sel],
                                              self.w[sel], self.flag[sel], self.net[sel])
        o_thick[ids], o_last[ids], o_hits[ids] = thick, tlast, nh
        o_in[ids] = net < 0
        o_bad[ids] = _bad_code(w, flag, net, hit)

    def drop_misses(self, hit, first):
        """Finish the rays that missed (after the first cast: before it, a miss has no
        crossing and keeps zero results) and keep the others. Returns the positions kept
        (int, increasing), or None when every ray hit."""
        nhit = int(np.count_nonzero(hit))
        if nhit == len(hit):
            if self.idx is None:
                self.idx = np.arange(len(hit))
            return None
        if not first:
            # integer positions: much faster gathers than a boolean mask
            self.finish(np.flatnonzero(~hit), False)
        keep = np.flatnonzero(hit)
        if nhit:
            self.keep(keep)
        return keep

    def advance(self, t, adv, prim):
        """Move the live rays ``adv`` (float32) past their crossing at ``t`` (of face
        ``prim``)."""
        self.tlast = t
        tb = adv.astype(np.float64)
        tb += self.tb
        self.tb = tb
        self.lastp = prim
        _advance(self.org, self.dirs, adv)

    def keep(self, keep):
        """Keep only the live rays at positions ``keep`` (int, increasing)."""
        self.idx = keep if self.idx is None else self.idx[keep]
        # np.take: several times faster than fancy indexing on (n, 3) arrays
        self.org = np.take(self.org, keep, axis=0)
        self.tb = self.tb[keep]
        if not self.shared:
            self.dirs = np.take(self.dirs, keep, axis=0)
        if self.thick is not None:
            for name in self.STATE:
                setattr(self, name, getattr(self, name)[keep])


def _cast(scene, solid_face, org, dirs, t0, step, shell, max_hits, hull_sign=None,
          contact=None, stacked=None):
    """The re-cast loop over compact arrays of live rays.

    Parameters
    ----------
    scene : embreex EmbreeScene
    solid_face : (nf,) bool or None
        Which faces belong to solid bodies (None: all of them).
    org : (n, 3) float32
        Ray start points (already advanced towards the mesh); modified in place.
    dirs : (n, 3) or (1, 3) float32
        Unit directions.
    t0 : (n,) float64 or float
        Ray parameter of ``org`` along the original ray.
    step, shell : float
        Re-cast offset and nominal shell thickness, world units.
    hull_sign : (nf,) int8 or None
        +1 / -1 for faces on the mesh's convex hull whose normal / reversed normal points
        out of the hull, 0 for the others. A ray that crosses such a face outwards has left
        the hull for good: it is finished without another cast.
    contact : tuple or None
        :func:`contact_scenes`: a crossing of a contact face with a coincident contact
        face of the other orientation is an exit and an entry at once (two parts touching
        face to face; Embree returns only one of the two): the counter is left as it is.
    stacked : render._stacked.Stacked or None
        A crossing of a stacked face moves the counter by the number of coincident faces
        of its orientation there (:func:`render._stacked.coincident_count`; overlapping
        parts sharing a face plane).

    Returns
    -------
    thickness, first, last : (n,) float64
    hits : (n,) int32
    unresolved : (n,) int8
        Ray code: bit 0 unresolved; bit 1 (``CLAMPED``, with bit 0) an exit of a solid was
        clamped (the counter was already 0: a missed entry, such as the coincident entry
        of a second part touching the first face to face); bit 3 (``FIRST_EXIT``, with
        bit 0) its first crossing was an exit of a solid.
    origin_inside : (n,) bool
    """
    live = _Live(org, dirs, t0)
    step32 = np.float32(step)
    d0 = dirs[0].astype(np.float64)
    for it in range(max_hits + 1):
        res = scene.run(live.org, live.dirs, output=1)
        prim, tf, ng = res["primID"], res["tfar"], res["Ng"]
        hit = prim >= 0
        if it == max_hits:
            live.finish(None, hit)
            break
        keep = live.drop_misses(hit, it == 0)
        if keep is not None:
            if not len(keep):
                break
            prim, tf, ng = prim[keep], tf[keep], np.take(ng, keep, axis=0)
        t = tf.astype(np.float64)
        t += live.tb
        adv = tf + step32
        dup = None
        if it > 0:
            # a line crosses a triangle once: the same triangle again is a grazing ray
            # stuck in float32 at its plane; skip it (no event) and step further
            dup = prim == live.lastp
            if dup.any():
                t = np.where(dup, live.tlast, t)
                adv = adv + np.where(dup, np.float32(15 * step), np.float32(0))
            else:
                dup = None
        if live.shared:
            dot = ng @ d0  # float64 (ng is upcast); only its sign is used
        else:
            d = live.dirs
            dot = ng[:, 0] * d[:, 0] + ng[:, 1] * d[:, 1] + ng[:, 2] * d[:, 2]
        k = None if stacked is None else coincident_count(stacked, prim, live.org,
                                                          live.dirs, tf, step)
        if it == 0:
            _first_crossing(live, prim, t, dot < 0, solid_face, shell, k)
        else:
            _next_crossing(live, prim, t, tf, dot < 0, dup, solid_face, shell, contact, step,
                           k)
        live.advance(t, adv, prim)
        if hull_sign is not None and not _hull_exit(live, hull_sign, prim, dot, dup):
            break
    return live.out


def _first_crossing(live, prim, t, enter, solid_face, shell, k=None):
    """Counter state after each live ray's first crossing (at ``t``): the ray was outside
    (counter 0) until there; ``k`` (or None: 1) coincident faces crossed at once."""
    live.out[1][live.idx] = t
    live.thick = np.zeros(len(t))
    live.nh = np.ones(len(t), np.int32)
    if solid_face is None:
        live.w = enter.astype(np.int32)
        live.net = live.w * 2 - 1
        live.flag = (~enter).astype(np.int8) * np.int8(FIRST_EXIT)
    else:
        solid = solid_face[prim]
        live.w = (enter & solid).astype(np.int32)
        live.net = np.where(solid, live.w * 2 - 1, 0).astype(np.int32)
        live.flag = ((solid & ~enter).astype(np.int8) * np.int8(FIRST_EXIT)) | \
            (~solid).astype(np.int8)
        live.thick[~solid] = shell
    if k is not None:
        live.w *= k
        live.net *= k


def _next_crossing(live, prim, t, tf, enter, dup, solid_face, shell, contact, step, k=None):
    """Counter update at a later crossing: material since the last one while inside, +1
    entering / -1 leaving a solid (clamped at 0, flagged; ± ``k`` where ``k`` coincident
    faces of one orientation are crossed at once), one shell thickness per shell
    crossing outside solids, nothing for a skipped repeat (``dup``, or None) or a paired
    contact crossing (one face fewer of ``k``)."""
    thick, flag, w = live.thick, live.flag, live.w
    inside = w > 0
    np.add(thick, t - live.tlast, out=thick, where=inside)
    if solid_face is None:
        delta = enter.astype(np.int32) * 2 - 1
        if dup is not None:
            delta[dup] = 0
    else:
        solid = solid_face[prim]
        delta = np.where(solid, enter.astype(np.int32) * 2 - 1, 0).astype(np.int32)
        sh = ~solid
        if dup is not None:
            sh &= ~dup
            delta[dup] = 0
        if sh.any():
            flag ^= sh.astype(np.int8)  # bit 0: odd number of shell crossings
            np.add(thick, shell, out=thick, where=sh & ~inside)
    if k is not None:
        delta *= k
    if contact is not None:
        cs = contact[0][prim]
        ci = np.flatnonzero(cs)
        if len(ci):
            d = live.dirs if live.shared else np.take(live.dirs, ci, axis=0)
            pair = _paired(contact, cs[ci], np.take(live.org, ci, axis=0), d, tf[ci],
                           8 * step)
            cp = ci[pair]
            delta[cp] -= np.sign(delta[cp])
    live.nh += 1 if dup is None else (~dup).astype(np.int32)
    live.net += delta
    w += delta
    neg = w < 0
    if neg.any():
        flag |= neg.astype(np.int8) * 2  # bit 1: an exit was clamped
        np.maximum(w, 0, out=w)


def _hull_exit(live, hull_sign, prim, dot, dup) -> bool:
    """Finish the live rays that just left the convex hull through one of its faces
    (nothing more can be hit; not on a skipped repeat ``dup``). Returns whether any live
    ray is left."""
    leave = (hull_sign[prim] * dot) > 0
    if dup is not None:
        leave &= ~dup
    if leave.any():
        live.finish(np.flatnonzero(leave), False)
        keep = np.flatnonzero(~leave)
        if not len(keep):
            return False
        live.keep(keep)
    return True
