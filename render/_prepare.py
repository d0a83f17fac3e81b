"""Mesh preparation for the Embree thickness tracer (private to :mod:`render.raycast`).

Turns an arbitrary triangle mesh into the arrays the tracer casts against, and decides
for every face which inside rule applies:

* vertices are merged by position (UV-seam splits do not break topology),
* faces with a repeated vertex and duplicated faces (same three vertices, whatever their
  order) are dropped; zero-area slivers are kept for the topology but not cast against,
* faces are grouped into connected bodies (faces sharing a vertex),
* a body that is closed once its "fins" (a face together with its reverse: zero volume,
  typical of decimated scans) are removed loses them,
* a body whose every undirected edge is used as often in one direction as in the other
  (a closed, consistently oriented surface, possibly non-manifold) is **solid**; every
  unbalanced body is re-wound first (patches across manifold edges made consistent, then
  patches meeting at non-manifold edges flipped to balance them), a body with small holes
  (boundary loops shorter than ``fill_holes`` x the body's size) has them filled with a
  fan; closed bodies with negative volume are flipped unless they lie inside another
  solid (then they are cavities, e.g. the inner wall of a shell),
* the bodies still open are judged by the generalised winding number of all open bodies
  together (:mod:`render._inside`): closed in intent (``WSOLID``: they count as solids,
  inside out ones are flipped), or a **shell** (clearly, or uncertain): each crossing
  counts a nominal thickness.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Dict

import numpy as np

from ._inside import (MIN_FACES, MAX_JUDGED, SOLID_W, UNCERTAIN, SHELL_W, W_IN,
                      CappedWinding, closing_fans, judge_open_bodies)

log = logging.getLogger(__name__)

SOLID = 0
SHELL = 1
WSOLID = 2  # solid by winding number: open, but closed in intent

# at most this many bodies get the per-body (python-loop) repairs; the rest stay as found
_MAX_REPAIR_BODIES = 2000


@dataclass
class Prepared:
    """Arrays for the Embree scene and per-face classification.

    Attributes
    ----------
    vertices : (nv, 3) float32
    faces : (nf, 3) int32
    kind : (nf,) int8
        ``SOLID`` (0: closed body), ``SHELL`` (1) or ``WSOLID`` (2: open body judged solid
        by its winding number, see :mod:`render._inside`).
    body : (nf,) int32
        Connected body of each face.
    scale : float
        Length of the bounding-box diagonal.
    bounds : (2, 3) float64
    info : dict
        Counts describing what was found and repaired.
    openings : (b, 2) int64
        Boundary edges of the bodies solid by winding number (their holes).
    """

    vertices: np.ndarray
    faces: np.ndarray
    kind: np.ndarray
    body: np.ndarray
    scale: float
    bounds: np.ndarray
    info: Dict[str, int] = field(default_factory=dict)
    openings: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))


def _name(mesh) -> str:
    meta = getattr(mesh, "metadata", None) or {}
    for key in ("file_path", "file_name", "name"):
        if meta.get(key):
            return f"mesh {meta[key]!r}"
    return "mesh"


def check_mesh(mesh):
    """Validate a mesh at entry; returns ``(vertices float64 (n,3), faces int64 (m,3))``."""
    name = _name(mesh)
    try:
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces)
    except AttributeError:
        raise TypeError(f"expected a trimesh.Trimesh with vertices and faces, got "
                         f"{type(mesh).__name__}") from None
    if vertices.size == 0 or faces.size == 0:
        raise ValueError(f"{name} is empty ({len(vertices)} vertices, {len(faces)} faces)")
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"{name}: vertices must be (n, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"{name}: faces must be (m, 3) triangles, got {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"{name}: faces must be integer indices, got {faces.dtype}")
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise ValueError(f"{name} has {int(bad.sum())} vertices with NaN or inf coordinates")
    faces = faces.astype(np.int64)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"{name}: face indices out of range [0, {len(vertices)})")
    return vertices, faces


_MUL = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9], dtype=np.uint64)


def _all_distinct(key) -> bool:
    """Whether the 1-d integer ``key`` has no repeated value (one sort, no permutation)."""
    s = np.sort(key)
    return bool((s[1:] != s[:-1]).all())


def _groups(key, stable=True):
    """Group equal values of a 1-d integer ``key``: ``(order, new)`` with ``order`` a
    sort permutation (stable by default) and ``new`` (n,) bool marking the first element
    of each run of equal keys in sorted order (with a stable sort ``order[new]`` is the
    first index of each group)."""
    order = np.argsort(key, kind="stable" if stable else None)
    srt = key[order]
    new = np.empty(len(key), dtype=bool)
    new[:1] = True
    np.not_equal(srt[1:], srt[:-1], out=new[1:])
    return order, new


def _inverse(order, new):
    """Group number (in sorted key order) of every element, from :func:`_groups`."""
    inverse = np.empty(len(order), dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    return inverse


def _row_key(a):
    """One int64 key per row of a non-negative integer (n, k <= 3) array that orders the
    rows lexicographically, or None when the values do not fit in 63 bits."""
    n, k = a.shape
    if not n or k > 3 or a.min() < 0:
        return None
    base = int(a.max()) + 1
    if base ** k >= 2 ** 63:
        return None
    key = a[:, 0].astype(np.int64)
    for j in range(1, k):
        key = key * base + a[:, j]
    return key


def _unique_rows(a):
    """Unique rows of an integer array: ``(first index of each group, inverse)``.

    Groups are numbered in lexicographic order of the rows. Rows that fit one int64 key
    (:func:`_row_key`) are grouped with a single sort of that key, the same result as a
    lexsort of the columns, several times faster.
    """
    a = np.asarray(a)
    key = _row_key(a)
    if key is not None:
        order, new = _groups(key)
        return order[new], _inverse(order, new)
    order = np.lexsort(a.T[::-1])
    srt = a[order]
    new = np.ones(len(a), dtype=bool)
    new[1:] = (srt[1:] != srt[:-1]).any(axis=1)
    return order[new], _inverse(order, new)


def _merge_by_position(vertices, faces):
    """Merge vertices with identical positions (to ~1e-9 of the scale).

    Quantised positions are compared through a 64-bit hash: one sort of the hashes shows
    whether any two vertices may coincide (usually not: the input comes back unchanged).
    Otherwise they are grouped by hash, and if two different positions share a hash
    (checked) by a lexsort of the three columns, so the result is exact either way.
    Vertices keep the order of their first occurrence.
    """
    scale = float(np.linalg.norm(vertices.max(0) - vertices.min(0))) or 1.0
    q = np.ascontiguousarray(np.round(vertices / (scale * 1e-9)).astype(np.int64))
    u = q.view(np.uint64)  # two's complement; the arithmetic below wraps modulo 2**64
    h = ((u[:, 0] * _MUL[0] + u[:, 1]) * _MUL[1] + u[:, 2]) * _MUL[2]
    if _all_distinct(h):
        return vertices, faces  # distinct hashes: no two vertices share a position
    order, new = _groups(h)
    srt = np.take(q, order, axis=0)
    same = ~new[1:]
    if (srt[1:][same] != srt[:-1][same]).any():  # a hash collision: group exactly
        first, inverse = _unique_rows(q)
    else:
        first, inverse = order[new], _inverse(order, new)
    # keep the vertex order of first occurrence (stable, reproducible)
    rank = np.argsort(first, kind="stable")
    remap = np.empty(len(first), dtype=np.int64)
    remap[rank] = np.arange(len(first))
    return vertices[first[rank]], remap[inverse][faces]


def _corners(vertices, faces):
    """Coordinates of the faces' corners, column by column: ``c[i][k]`` (m,) is
    coordinate k of corner i (contiguous arrays: much faster arithmetic than on the
    columns of (m, 3) arrays)."""
    vt = np.ascontiguousarray(vertices.T)
    ft = np.ascontiguousarray(faces.T)
    return [[vt[k].take(ft[i]) for k in range(3)] for i in range(3)]


def _cross(a, b):
    """Cross product of vectors given as three (m,) coordinate arrays, as a list of three
    (m,) arrays: the same operations, hence the same bits, as ``np.cross``."""
    return [a[j] * b[k] - a[k] * b[j] for j, k in ((1, 2), (2, 0), (0, 1))]


def _norm(x):
    """Length of vectors given as three (m,) coordinate arrays (the same bits as
    ``np.linalg.norm(..., axis=1)``: squares summed in order)."""
    return np.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])


def _drop_bad_faces(vertices, faces, scale):
    """Drop faces with a repeated vertex and duplicated faces (same three vertices in any
    order; the first one is kept).

    Returns
    -------
    faces : (m, 3) int64
    flat : (m,) bool
        Zero-area faces with three distinct vertices (collinear slivers). They are kept for
        the topology (removing them would open holes in a closed surface) but left out of
        the Embree scene (they can never be hit).
    cancel : (m,) bool
        Faces that came with their reverse (same vertices, opposite orientation, equal
        numbers of each).
    n_repeated, n_duplicate : int
    """
    f = faces
    f0, f1, f2 = np.ascontiguousarray(f.T)
    repeated = (f0 == f1) | (f1 == f2) | (f0 == f2)
    if repeated.any():
        f = f[~repeated]
        f0, f1, f2 = np.ascontiguousarray(f.T)
    lo = np.minimum(np.minimum(f0, f1), f2)
    hi = np.maximum(np.maximum(f0, f1), f2)
    srt = np.stack([lo, f0 + f1 + f2 - lo - hi, hi], axis=1)  # the rows, sorted
    key = _row_key(srt)
    n_dup = 0
    cancel = np.zeros(len(f), dtype=bool)
    if key is None or not _all_distinct(key):
        first, inverse = _unique_rows(srt)
        n_dup = int(len(f) - len(first))
        # orientation of each face relative to its sorted vertices (+1 even, -1 odd)
        inversions = ((f[:, 0] > f[:, 1]).astype(np.int8) + (f[:, 0] > f[:, 2])
                      + (f[:, 1] > f[:, 2]))
        sign = 1 - 2 * (inversions % 2).astype(np.int64)
        net = np.bincount(inverse, weights=sign, minlength=len(first))
        count = np.bincount(inverse, minlength=len(first))
        order = np.argsort(first, kind="stable")
        first = first[order]
        # a face and its reverse cancel (a zero-volume fin, e.g. from decimation, or a
        # double-sided sheet): flagged, so that a body can drop them if that closes it
        cancel = ((net == 0) & (count > 1))[order]
        f = f[first]
    a, b, c = _corners(vertices, f)
    area2 = _norm(_cross([b[k] - a[k] for k in range(3)], [c[k] - a[k] for k in range(3)]))
    flat = area2 <= (1e-12 * scale * scale)
    return f, flat, cancel, int(repeated.sum()), n_dup


def _components(faces, nv):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    # vertex-vertex adjacency through face edges (two edges per face connect all three)
    g = coo_matrix((np.ones(2 * len(faces), dtype=np.int8),
                    (faces[:, :2].ravel(), faces[:, 1:].ravel())), shape=(nv, nv))
    n, labels = connected_components(g, directed=False)
    body = labels[faces[:, 0]]
    # number the bodies 0.. in label order (labels of unused vertices are skipped)
    used = np.zeros(n, dtype=np.int64)
    used[body] = 1
    return (np.cumsum(used) - 1)[body]


def _directed_edges(faces):
    """Directed edges of the faces, 3 per face in order (0->1, 1->2, 2->0): (3m,) each."""
    src = np.ascontiguousarray(faces).reshape(-1)
    dst = np.empty((len(faces), 3), dtype=faces.dtype)
    dst[:, :2] = faces[:, 1:]
    dst[:, 2] = faces[:, 0]
    return src, dst.reshape(-1)


def _edge_groups(src, dst, nv):
    """Undirected edges of the directed edges ``src -> dst`` ((k,) each): the edge of
    each directed edge (``inv``, edges numbered in order of ``min * nv + max``), and per
    edge its balance (uses min -> max minus uses max -> min), its use count and one of
    its directed edges."""
    key = np.minimum(src * nv + dst, dst * nv + src)
    sign = np.where(src < dst, 1, -1)
    order, new = _groups(key, stable=False)
    inv = _inverse(order, new)
    nu = int(np.count_nonzero(new))
    net = np.bincount(inv, weights=sign, minlength=nu)
    use = np.bincount(inv, minlength=nu)
    return inv, net, use, order[new]


def edge_net(faces, nv):
    """Undirected edges ``a < b`` of ``faces`` ((e,) each, ordered by ``a * nv + b``) and
    their balance ``net`` (e,) int64: uses a -> b minus uses b -> a (0 on every edge of a
    closed, consistently oriented surface)."""
    src, dst = _directed_edges(np.asarray(faces, dtype=np.int64))
    _, net, _, first = _edge_groups(src, dst, nv)
    s, d = src[first], dst[first]
    return np.minimum(s, d), np.maximum(s, d), net.astype(np.int64)


def _edge_balance(faces, nv):
    """Per face: whether all its edges are balanced (as many uses u->v as v->u) and
    whether all are manifold (used by at most two faces), and which edges are boundary
    edges (used once).

    A closed, consistently wound manifold surface (the usual case) is recognised with two
    plain sorts: its directed edges are all distinct and equal, as a multiset, to their
    reverses.
    """
    src, dst = _directed_edges(np.asarray(faces, dtype=np.int64))
    fwd, rev = src * nv + dst, dst * nv + src
    sf = np.sort(fwd)
    if (sf[1:] != sf[:-1]).all() and np.array_equal(sf, np.sort(rev)):
        m = len(faces)
        return np.ones(m, bool), np.ones(m, bool), np.zeros((m, 3), bool)
    inv, net, use, _ = _edge_groups(src, dst, nv)
    balanced_edge = net[inv] == 0
    manifold_edge = use[inv] <= 2
    boundary_edge = use[inv] == 1
    return (balanced_edge.reshape(-1, 3).all(1), manifold_edge.reshape(-1, 3).all(1),
            boundary_edge.reshape(-1, 3))


def _fix_winding(vertices, faces):
    """Consistent winding of a manifold body by breadth-first propagation (trimesh)."""
    import trimesh

    sub = trimesh.Trimesh(vertices, faces, process=False)
    trimesh.repair.fix_winding(sub)
    return np.asarray(sub.faces, dtype=np.int64)


def _orient_patches(vertices, faces):
    """Consistent winding of a body, manifold or not.

    Faces are joined into *patches* across edges used by exactly two faces; inside a patch
    the winding is made consistent (a two-colouring of the face graph on its double
    cover, vectorised), keeping the orientation of the majority of its faces. When the
    body has several patches, a patch that is closed by itself (two boxes sharing an edge)
    gets positive volume; the other patches that meet at non-manifold edges (three or
    more faces) are flipped, the largest kept, when that balances more of the edges they
    share. Non-orientable patches (a Moebius strip) are left as found.

    Returns
    -------
    faces : (m, 3) int64
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m, nv = len(faces), len(vertices)
    d = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    lo = np.minimum(d[:, 0], d[:, 1])
    key = lo * nv + np.maximum(d[:, 0], d[:, 1])
    uniq, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    first = np.searchsorted(inv[order], np.arange(len(uniq)))
    two = np.flatnonzero(cnt == 2)
    h1, h2 = order[first[two]], order[first[two] + 1]
    f1, f2 = h1 // 3, h2 // 3
    same = (d[h1, 0] < d[h1, 1]) == (d[h2, 0] < d[h2, 1])  # same direction: one must flip
    a = np.concatenate([f1, f1 + m])
    b = np.concatenate([np.where(same, f2 + m, f2), np.where(same, f2, f2 + m)])
    g = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(2 * m, 2 * m))
    _, lab = connected_components(g, directed=False)
    lp, lm = lab[:m], lab[m:]
    orientable = lp != lm
    patch = np.minimum(lp, lm)
    flip = orientable & (lp > lm)
    # keep the majority orientation of each patch
    nflip = np.bincount(patch, weights=flip, minlength=2 * m)
    nall = np.bincount(patch, weights=orientable, minlength=2 * m)
    flip ^= orientable & (nflip > nall / 2)[patch]
    out = faces.copy()
    out[flip] = out[flip][:, ::-1]
    multi = np.flatnonzero(cnt > 2)
    if len(multi) == 0:
        return out
    # patches closed by themselves: positive volume
    d = out[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    inv = np.searchsorted(uniq, np.minimum(d[:, 0], d[:, 1]) * nv + np.maximum(d[:, 0], d[:, 1]))
    hpatch = patch[np.arange(3 * m) // 3]
    pe, pe_inv = np.unique(hpatch * len(uniq) + inv, return_inverse=True)
    pnet = np.bincount(pe_inv.reshape(-1), weights=np.where(d[:, 0] < d[:, 1], 1, -1),
                       minlength=len(pe))
    open_patch = np.unique(pe[pnet != 0] // len(uniq))
    _, pidx = np.unique(patch, return_inverse=True)
    vol = _signed_volumes(vertices, out, pidx.reshape(-1), int(pidx.max()) + 1)
    closed_neg = np.flatnonzero(vol < 0)
    closed_neg = closed_neg[~np.isin(np.unique(patch)[closed_neg], open_patch)]
    if len(closed_neg) and int(pidx.max()) > 0:
        sel = np.isin(pidx.reshape(-1), closed_neg) & orientable
        out[sel] = out[sel][:, ::-1]
    # balance non-manifold edges patch by patch (greedy, largest patch first kept)
    d = out[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    inv = np.searchsorted(uniq, np.minimum(d[:, 0], d[:, 1]) * nv + np.maximum(d[:, 0], d[:, 1]))
    sign = np.where(d[:, 0] < d[:, 1], 1, -1)
    on = np.isin(inv, multi) & orientable[np.arange(3 * m) // 3]
    hp = patch[np.arange(3 * m) // 3][on]
    pid, hp = np.unique(hp, return_inverse=True)
    if len(pid) < 2 or len(pid) > 5000:
        return out
    eid = np.searchsorted(multi, inv[on])
    c = coo_matrix((sign[on], (hp, eid)), shape=(len(pid), len(multi))).tocsr()
    net = np.asarray(c.sum(axis=0)).reshape(-1)
    size = np.bincount(patch, minlength=2 * m)[pid]
    flipped = np.zeros(len(pid), bool)
    for j in np.argsort(-size, kind="stable")[1:]:
        row = c.getrow(j)
        e, v = row.indices, row.data
        if np.abs(net[e] - 2 * v).sum() < np.abs(net[e]).sum():
            net[e] -= 2 * v
            flipped[j] = True
    if flipped.any():
        sel = np.isin(patch, pid[flipped]) & orientable
        out[sel] = out[sel][:, ::-1]
    return out


def _fill_small_holes(vertices, faces, boundary, max_perimeter):
    """Fan-fill boundary loops shorter than ``max_perimeter``.

    Returns ``(new_vertices (k,3), new_faces (j,3) with indices >= len(vertices) for the
    new vertices, n_filled, n_left)``; ``None`` when the boundary is not a set of simple
    loops.
    """
    fe = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)[boundary.reshape(-1)]
    nxt = {}
    for u, v in fe:
        if u in nxt:
            return None  # two boundary edges leave one vertex: ambiguous
        nxt[u] = v
    seen = set()
    new_v, new_f, filled, left = [], [], 0, 0
    base = len(vertices)
    for start in list(nxt):
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        cur = nxt[start]
        while cur != start:
            if cur in seen or cur not in nxt:
                return None
            seen.add(cur)
            loop.append(cur)
            cur = nxt[cur]
        pts = vertices[loop]
        perimeter = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1).sum()
        if perimeter >= max_perimeter:
            left += 1
            continue
        filled += 1
        if len(loop) == 3:
            # the hole is one triangle: close it with the reversed boundary edges
            new_f.append([loop[0], loop[2], loop[1]])
            continue
        c = base + len(new_v)
        new_v.append(pts.mean(axis=0))
        for a, b in zip(loop, loop[1:] + loop[:1]):
            new_f.append([c, b, a])  # boundary edge a->b is used reversed
    return (np.array(new_v, dtype=np.float64).reshape(-1, 3),
            np.array(new_f, dtype=np.int64).reshape(-1, 3), filled, left)


def _signed_volumes(vertices, faces, body, nbodies):
    a, b, c = _corners(vertices, faces)
    # einsum sums the three products in its own order: kept for the same bits as before
    vol6 = np.einsum("ij,ij->i", np.stack(a, axis=1), np.stack(_cross(b, c), axis=1))
    return np.bincount(body, weights=vol6, minlength=nbodies) / 6.0


def prepare(mesh, fill_holes: float = 0.25) -> Prepared:
    """Check, merge, clean and classify ``mesh``; see the module docstring."""
    name = _name(mesh)
    vertices, faces = check_mesh(mesh)
    n_in = len(faces)
    vertices, faces = _merge_by_position(vertices, faces)
    bounds = np.array([vertices.min(0), vertices.max(0)])
    scale = float(np.linalg.norm(bounds[1] - bounds[0]))
    if not scale > 0:
        raise ValueError(f"{name} has zero size (all vertices coincide)")
    faces, flat, cancel, n_repeated, n_duplicate = _drop_bad_faces(vertices, faces, scale)
    if len(faces) == 0 or flat.all():
        raise ValueError(f"{name}: all {n_in} faces are degenerate (zero area)")
    n_degenerate = n_repeated + int(flat.sum())
    body = _components(faces, len(vertices))
    nb = int(body.max()) + 1
    balanced, manifold, boundary = _edge_balance(faces, len(vertices))
    body_balanced = np.bincount(body, weights=~balanced, minlength=nb) == 0
    body_manifold = np.bincount(body, weights=~manifold, minlength=nb) == 0
    info = dict(faces_in=n_in, degenerate_dropped=n_degenerate, duplicates_dropped=n_duplicate,
                bodies=nb, rewound=0, holes_filled=0, flipped=0, cavities=0, fins_dropped=0)

    # --- per-body repairs for the bodies that are not balanced
    # balanced but non-manifold bodies (closed parts touching at an edge) may hold a
    # closed part that is inside out: orient those too
    todo = np.flatnonzero(~body_balanced | ~body_manifold)
    if len(todo) > _MAX_REPAIR_BODIES:
        log.warning("%s: %d unbalanced bodies; repairing the %d largest only", name, len(todo),
                    _MAX_REPAIR_BODIES)
        sizes = np.bincount(body, minlength=nb)[todo]
        todo = todo[np.argsort(-sizes, kind="stable")[:_MAX_REPAIR_BODIES]]
    extra_v = []
    open_edges = {}  # boundary edges of the bodies left open
    nv_total = len(vertices)
    if len(todo):
        order = np.argsort(body, kind="stable")
        starts = np.searchsorted(body[order], np.arange(nb + 1))
        faces = faces.copy()
        new_faces, new_body = [], []
        for b in todo:
            fidx = order[starts[b]:starts[b + 1]]
            f = faces[fidx]
            c = cancel[fidx]
            if c.any() and not c.all() and _edge_balance(f[~c], len(vertices))[0].all():
                # the body is closed once its face/reverse-face fins are removed
                flat[fidx[c]] = True
                info["fins_dropped"] += int(c.sum())
                body_balanced[b] = True
                continue
            # manifold: trimesh's breadth-first re-winding (faster); otherwise by patches
            f2 = _fix_winding(vertices, f) if body_manifold[b] else _orient_patches(vertices, f)
            if not np.array_equal(f2, f):
                info["rewound"] += 1
            f = f2
            faces[fidx] = f
            if body_balanced[b]:
                continue
            bal, _, bnd = _edge_balance(f, len(vertices))
            open_edges[b] = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)[bnd.reshape(-1)]
            if bal.all() or fill_holes <= 0 or not bnd.any():
                body_balanced[b] = bal.all()
                continue
            fv = vertices[np.unique(f)]
            size = float(np.linalg.norm(fv.max(0) - fv.min(0)))
            filled = _fill_small_holes(vertices, f, bnd, fill_holes * size)
            if filled is None or filled[2] == 0:
                continue
            nv_new, nf_new, n_filled, n_left = filled
            if n_left:
                continue  # a big opening stays open: the winding number judges the body
            nf_new = nf_new.copy()
            nf_new[nf_new >= len(vertices)] += nv_total - len(vertices)
            # accept the fill only if it makes the body a balanced closed surface
            bal2, _, _ = _edge_balance(np.concatenate([f, nf_new]), nv_total + len(nv_new))
            if not bal2.all():
                continue
            body_balanced[b] = True
            extra_v.append(nv_new)
            nv_total += len(nv_new)
            new_faces.append(nf_new)
            new_body.append(np.full(len(nf_new), b))
            info["holes_filled"] += n_filled
        if new_faces:
            faces = np.concatenate([faces] + new_faces)
            body = np.concatenate([body] + new_body)
            vertices = np.concatenate([vertices] + extra_v)
    if len(faces) > len(flat):
        flat = np.concatenate([flat, np.zeros(len(faces) - len(flat), bool)])

    # --- closed bodies with zero volume (a double-sided sheet) are not solids
    vol = _signed_volumes(vertices, faces, body, nb)
    closed = body_balanced & (np.abs(vol) > 1e-12 * scale ** 3)
    # --- open bodies: judged by the winding number of all open bodies together
    verdict = np.zeros(nb, np.int8)  # 0: closed solid or not judged
    vertices, faces, body, flat, verdict, filled = _judge_open(vertices, faces, body, flat,
                                                               closed, verdict, info)
    wsolid = (verdict == SOLID_W) & ~filled

    # --- orientation of closed bodies: negative volume = inverted, unless it is a cavity
    # (the bodies closed by filling their openings were oriented by the winding number)
    faces = _orient_closed(vertices, faces, body, closed, wsolid | filled, vol, scale, info)
    closed = closed | filled
    # zero-area slivers took part in the topology; the scene does without them
    if flat.any():
        faces, body = faces[~flat], body[~flat]
    solid_body = closed | wsolid
    kind = np.where(closed[body], SOLID, np.where(wsolid[body], WSOLID, SHELL)).astype(np.int8)
    info["solid_bodies"] = int(solid_body.sum())
    info["shell_bodies"] = int(nb - solid_body.sum())
    info["closed_bodies"] = int((closed & ~filled).sum())
    info["winding_solid_bodies"] = int((verdict == SOLID_W).sum())
    info["winding_filled_bodies"] = int(filled.sum())
    info["uncertain_bodies"] = int((verdict == UNCERTAIN).sum())
    info["winding_shell_bodies"] = int((verdict == SHELL_W).sum())
    info["untested_bodies"] = int(nb - (closed & ~filled).sum() - (verdict > 0).sum())
    info["shell_faces"] = int((kind == SHELL).sum())
    info["faces"] = int(len(faces))
    ws = [open_edges[b] for b in np.flatnonzero(wsolid) if b in open_edges]
    openings = np.concatenate(ws) if ws else np.zeros((0, 2), np.int64)
    return Prepared(vertices=vertices.astype(np.float32), faces=faces.astype(np.int32),
                    kind=kind, body=body.astype(np.int32), scale=scale, bounds=bounds,
                    info=info, openings=openings)


def _judge_open(vertices, faces, body, flat, closed, verdict, info):
    """Winding-number verdicts for the open bodies (see :mod:`render._inside`); flips the
    bodies found inside out and closes the openings of those judged solid with fans where
    a fan fits (:func:`render._inside.closing_fans`). Returns ``(vertices, faces, body,
    flat, verdict (nb,) int8, filled (nb,) bool)``, the fans appended."""
    nb = len(verdict)
    open_ = ~closed
    nfaces = np.bincount(body, weights=~flat, minlength=nb)
    cand = np.flatnonzero(open_ & (nfaces >= MIN_FACES))
    info["winding_flipped"] = 0
    filled = np.zeros(nb, bool)
    if not len(cand):
        return vertices, faces, body, flat, verdict, filled
    if len(cand) > MAX_JUDGED:
        tri = vertices[faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                                    axis=1)
        barea = np.bincount(body, weights=area, minlength=nb)[cand]
        cand = np.sort(cand[np.argsort(-barea, kind="stable")[:MAX_JUDGED]])
    keep = ~flat
    j = judge_open_bodies(vertices, faces[keep], body[keep], cand)
    verdict[j.bodies] = j.verdict
    flip = j.bodies[j.flip & (j.verdict == SOLID_W)]
    if len(flip):
        faces = faces.copy()
        m = np.isin(body, flip)
        faces[m] = faces[m][:, ::-1]
        info["winding_flipped"] = int(len(flip))
    # openings of the solid bodies closed by fans (render._inside.closing_fans)
    apex, ff, fb = closing_fans(vertices, faces, body, j.bodies[j.verdict == SOLID_W], j.field)
    if len(ff):
        vertices = np.concatenate([vertices, apex])
        faces = np.concatenate([faces, ff])
        body = np.concatenate([body, fb])
        flat = np.concatenate([flat, np.zeros(len(ff), bool)])
        filled[np.unique(fb)] = True
    return vertices, faces, body, flat, verdict, filled


def _orient_closed(vertices, faces, body, closed, wsolid, vol, scale, info):
    """Flip closed bodies of negative volume, unless they are cavities: a closed body is a
    cavity when the winding number of the other solids exceeds 3/4 at nearly all (90 %) of
    up to 16 of its vertices (the inner wall of a hollow ball). An inverted hull of a convex
    decomposition has vertices on the outer surface (w <= 1/2 there) and is flipped."""
    nb = len(closed)
    neg = np.flatnonzero(closed & (vol < -1e-12 * scale ** 3))
    if not len(neg):
        return faces
    pos_faces = np.flatnonzero((closed & (vol > 0) | wsolid)[body])
    cavity = np.zeros(len(neg), bool)
    if len(pos_faces):
        order = np.argsort(body, kind="stable")
        starts = np.searchsorted(body[order], np.arange(nb + 1))
        pts, owner = [], []
        for i, b in enumerate(neg):
            vb = np.unique(faces[order[starts[b]:starts[b + 1]]])
            pick = vb[np.linspace(0, len(vb) - 1, min(16, len(vb))).astype(np.int64)]
            pts.append(vertices[pick])
            owner.append(np.full(len(pick), i))
        w = CappedWinding(vertices, faces[pos_faces], step=1e-6 * scale)(np.concatenate(pts))
        owner = np.concatenate(owner)
        share = np.bincount(owner, weights=w > W_IN, minlength=len(neg)) / np.bincount(
            owner, minlength=len(neg))
        cavity = share >= 0.9
    flip = neg[~cavity]
    info["cavities"] = int(cavity.sum())
    info["flipped"] = int(len(flip))
    if len(flip):
        faces = faces.copy()
        m = np.isin(body, flip)
        faces[m] = faces[m][:, ::-1]
    return faces
