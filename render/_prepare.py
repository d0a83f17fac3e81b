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

The cleaning steps (merge, repeated and duplicate faces, edge balance, bodies) are those of
:mod:`render.cleaning`, shared with the mesh loader (``thickgen.meshes``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Dict, Optional

import numpy as np

from ._embree import ExtendableScene
from .cleaning import (_by_blocks, cross_columns, _duplicate_groups, _merge_by_position,
                       _repeated_vertex, _rows_any, column_bounds, components, edge_balance,
                       edge_state, graph_labels)
from ._bridges import rim_bridges
from ._inside import (MIN_FACES, MAX_JUDGED, SOLID_W, UNCERTAIN, SHELL_W, W_IN,
                      CappedWinding, closing_fans, half_edges, judge_open_bodies)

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
    judged : render._embree.ExtendableScene or None
        The Embree scene the inside judgement cast into, when it holds exactly ``faces``
        (every body open and judged, none re-wound; the fans closing openings added to it
        since): the tracer casts into it rather than building a second BVH of the same
        triangles (taken once; not pickled).
    """

    vertices: np.ndarray
    faces: np.ndarray
    kind: np.ndarray
    body: np.ndarray
    scale: float
    bounds: np.ndarray
    info: Dict[str, int] = field(default_factory=dict)
    openings: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    judged: Optional[object] = field(default=None, repr=False, compare=False)

    def __getstate__(self):
        return {**self.__dict__, "judged": None}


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
    if not np.isfinite(vertices).all():
        bad = ~np.isfinite(vertices).all(axis=1)
        raise ValueError(f"{name} has {int(bad.sum())} vertices with NaN or inf coordinates")
    faces = faces.astype(np.int64)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"{name}: face indices out of range [0, {len(vertices)})")
    return vertices, faces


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
    vol6, length : (m,) float64
        :func:`_volume6` and :func:`render._inside._cross_length` of each face
        (computed in the same pass as the areas: the judgement of open bodies samples
        faces by ``length``).
    """
    f = faces
    cols = np.ascontiguousarray(f.T)  # (one transposed copy for both tests)
    repeated = _repeated_vertex(*cols)
    if repeated.any():
        f = f[~repeated]
        cols = cols[:, ~repeated]
    n_dup = 0
    cancel = np.zeros(len(f), dtype=bool)
    groups = _duplicate_groups(*cols)
    if groups is not None:
        first, inverse = groups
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
        cols = cols[:, first]
    area2, vol6, length = _by_blocks(vertices, f, _area_volume6, n_out=3, ft=cols)
    flat = area2 <= (1e-12 * scale * scale)
    return f, flat, cancel, int(repeated.sum()), n_dup, vol6, length


def _rewind(vertices, faces, manifold, conflict):
    """Consistently wound faces of one body: ``faces`` itself when nothing changes.

    Every body is re-wound by patches (:func:`_orient_patches`), which keeps the
    orientation of the majority of each patch's faces, except a manifold body in which no
    edge is used twice in one direction (``conflict`` False): it is consistent as found.
    (trimesh's breadth-first ``fix_winding``, used here for manifold bodies until the sixth
    round, keeps the orientation of whichever face it starts from: with a share of the faces
    flipped, the inner wall of a hollow ball came out facing outwards about as often as
    not, and the hollow was filled.)"""
    if manifold and not conflict:
        return faces
    f2 = _orient_patches(vertices, faces)
    return faces if np.array_equal(f2, faces) else f2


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
    nv = len(vertices)
    out, patch, orientable, uniq, cnt = _wind_patches(faces, nv)
    multi = np.flatnonzero(cnt > 2)
    if len(multi) == 0:
        return out
    out = _orient_closed_patches(vertices, out, patch, orientable, uniq)
    return _balance_patches(out, patch, orientable, uniq, multi, nv)


def _edge_index(faces, uniq, nv):
    """Half-edges of ``faces`` (3m, 2) and the index of each in the sorted undirected edge
    codes ``uniq``."""
    d = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    return d, np.searchsorted(uniq, np.minimum(d[:, 0], d[:, 1]) * nv
                              + np.maximum(d[:, 0], d[:, 1]))


def _wind_patches(faces, nv):
    """Consistent winding inside each patch (faces joined across edges used by exactly
    two faces), the majority orientation of each patch kept.

    Returns
    -------
    out : (m, 3) int64
        The re-wound faces.
    patch : (m,) int64
        Patch label of each face.
    orientable : (m,) bool
    uniq : (e,) int64
        Sorted undirected edge codes ``lo * nv + hi``.
    cnt : (e,) int64
        Faces using each edge.
    """
    m = len(faces)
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
    lab = graph_labels(a, b, 2 * m)  # (scipy's labels: numbered by lowest node)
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
    return out, patch, orientable, uniq, cnt


def _orient_closed_patches(vertices, out, patch, orientable, uniq):
    """Patches closed by themselves get positive volume (when the body has several)."""
    m, nv = len(out), len(vertices)
    d, inv = _edge_index(out, uniq, nv)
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
    return out


def _balance_patches(out, patch, orientable, uniq, multi, nv):
    """Balance the non-manifold edges (``multi``: indices into ``uniq``) patch by patch:
    greedy, the largest patch kept, a patch flipped when that balances more of its
    non-manifold edges."""
    from scipy.sparse import coo_matrix

    m = len(out)
    d, inv = _edge_index(out, uniq, nv)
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


def _marked_edges(faces, mark):
    """The half-edges (0->1, 1->2, 2->0 of each face, in face order) of ``faces`` (m, 3)
    where ``mark`` (m, 3) bool is set, (k, 2); only the faces with a mark are gathered."""
    rows = np.flatnonzero(_rows_any(mark))
    return faces[rows][:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)[mark[rows].reshape(-1)]


def _fill_small_holes(vertices, fe, max_perimeter):
    """Fan-fill boundary loops (of the boundary half-edges ``fe`` (k, 2), as
    :func:`_marked_edges` gives them) shorter than ``max_perimeter``.

    Returns ``(new_vertices (k,3), new_faces (j,3) with indices >= len(vertices) for the
    new vertices, n_filled, n_left)``; ``None`` when the boundary is not a set of simple
    loops.
    """
    nxt = {}
    for u, v in fe.tolist():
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
    return _volume6_sums(vertices, faces, body, nbodies) / 6.0


def _volume6_sums(vertices, faces, body, nbodies, per_face=None):
    """Per body, 6 x its signed volume: the (nbodies,) sums of :func:`_volume6` over its
    faces in face order. ``per_face``: ``(faces0, vol6)``, :func:`_volume6` of each of
    ``faces0``, used when ``faces`` is ``faces0``."""
    if per_face is not None and per_face[0] is faces:
        return np.bincount(body, weights=per_face[1], minlength=nbodies)
    return np.bincount(body, weights=_by_blocks(vertices, faces, _volume6),
                       minlength=nbodies)


def _volume6_sums_continued(vertices, faces, body, nbodies, known):
    """:func:`_volume6_sums` of ``faces`` whose first ``len(faces0)`` rows are still
    ``faces0`` (``known``: ``(faces0, sums0)``, its sums; rows appended since: fans, hole
    fills): only the appended rows are computed, added on in order to each body's sum
    (``np.bincount`` adds the weights one after the other, so the sums are the same bits
    as those of all rows); the full sum when the first rows changed."""
    faces0, sums0 = known
    n0 = len(faces0)
    if len(faces) >= n0 and np.array_equal(faces[:n0], faces0):
        tail = _by_blocks(vertices, faces[n0:], _volume6)
        return np.bincount(np.concatenate([np.arange(len(sums0)), body[n0:]]),
                           weights=np.concatenate([sums0, tail]), minlength=nbodies)
    return _volume6_sums(vertices, faces, body, nbodies)


def _volume6(a, b, c):
    """6 x the signed volume of the tetrahedra (origin, a, b, c), from corner columns;
    summed in the order of the np.einsum("ij,ij->i") this replaces, (0 + 2) + 1: the same
    bits."""
    x = cross_columns(b, c)
    return (a[0] * x[0] + a[2] * x[2]) + a[1] * x[1]


def _area_volume6(a, b, c):
    """Twice the area of the triangles (a, b, c) (``render.cleaning.norm_columns`` of the cross
    product), :func:`_volume6` and :func:`render._inside._cross_length`, from corner
    columns: one cross product for both lengths, whose squares are summed in their own
    orders ((0 + 1) + 2 and (0 + 2) + 1: their bits)."""
    x = cross_columns([b[k] - a[k] for k in range(3)], [c[k] - a[k] for k in range(3)])
    s0, s1, s2 = x[0] * x[0], x[1] * x[1], x[2] * x[2]
    return np.sqrt(s0 + s1 + s2), _volume6(a, b, c), np.sqrt((s0 + s2) + s1)


def prepare(mesh, fill_holes: float = 0.25) -> Prepared:
    """Check, merge, clean and classify ``mesh``; see the module docstring."""
    name = _name(mesh)
    vertices, faces, flat, cancel, bounds, scale, info, vol6f, length = _clean(mesh, name)
    nv_clean = len(vertices)
    per_face = (faces, vol6f)  # (the faces as cleaned and their _volume6)
    body = components(faces, len(vertices))
    nb = int(body.max()) + 1
    balanced, manifold, boundary, conflict, net0 = edge_state(faces, len(vertices))
    found = (faces, net0)  # the faces and edge counts as found
    body_balanced = np.bincount(body, weights=~balanced, minlength=nb) == 0
    body_manifold = np.bincount(body, weights=~manifold, minlength=nb) == 0
    info.update(bodies=nb, rewound=0, holes_filled=0, flipped=0, cavities=0, fins_dropped=0)
    vertices, faces, body, flat, open_edges = _repair_bodies(
        vertices, faces, body, flat, cancel, body_balanced, body_manifold,
        (balanced, boundary, conflict), fill_holes, info, name)

    # --- closed bodies with zero volume (a double-sided sheet) are not solids
    vol6 = _volume6_sums(vertices, faces, body, nb, per_face=per_face)
    vol = vol6 / 6.0
    closed = body_balanced & (np.abs(vol) > 1e-12 * scale ** 3)
    known = (faces, vol6)  # (the judgement only appends rows when it flips none)
    # --- open bodies: judged by the winding number of all open bodies together
    verdict = np.zeros(nb, np.int8)  # 0: closed solid or not judged
    # (the bounds of the vertices as cleaned hold while no hole fill has added any)
    vertices, faces, body, flat, verdict, filled, judged = _judge_open(
        vertices, faces, body, flat, closed, verdict, info, found, closed & (vol > 0), scale,
        (bounds[0], bounds[1]) if len(vertices) == nv_clean else None,
        length if faces is per_face[0] else None)
    wsolid = (verdict == SOLID_W) & ~filled

    # --- orientation of closed bodies: negative volume = inverted, unless it is a cavity
    # (the bodies closed by filling their openings were oriented by the winding number:
    # never flipped, but a cavity among them is one as a closed body's is)
    if filled.any():
        vol = np.where(filled, _volume6_sums_continued(vertices, faces, body, nb, known) / 6.0,
                       vol)
    faces, to_w = _orient_closed(vertices, faces, body, closed, wsolid, filled, vol, scale,
                                 info)
    closed = (closed | filled) & ~to_w
    wsolid = wsolid | to_w
    # zero-area slivers took part in the topology; the scene does without them
    if flat.any():
        faces, body = faces[~flat], body[~flat]
    kind = np.where(closed[body], SOLID, np.where(wsolid[body], WSOLID, SHELL)).astype(np.int8)
    _count_kinds(info, closed, wsolid, filled, verdict, kind)
    info["faces"] = int(len(faces))
    ws = [open_edges[b] for b in np.flatnonzero(wsolid & ~filled) if b in open_edges]
    openings = np.concatenate(ws) if ws else np.zeros((0, 2), np.int64)
    return Prepared(vertices=vertices.astype(np.float32), faces=faces.astype(np.int32),
                    kind=kind, body=body.astype(np.int32), scale=scale, bounds=bounds,
                    info=info, openings=openings, judged=_judged_scene(judged, vertices, faces))


def _judged_scene(judged, vertices, faces):
    """The judgement's scene (``judged``: ``(scene, the faces it holds)`` or None) made to
    hold exactly ``faces``: as it is when they are its faces, extended by the faces
    appended since (the closing fans, :meth:`render._embree.ExtendableScene.extend`:
    their BVH alone is built, not a second one of every face); None (freed now) when
    faces were re-wound or dropped since."""
    if judged is None:
        return None
    scene, held = judged
    n = len(held)
    if len(faces) < n or not np.array_equal(faces[:n], held):
        return None
    if len(faces) > n:
        if not scene.extend(vertices, faces[n:]):
            return None
        # committed here, as the judgement's casts committed it before: a tracer casting
        # from several threads never commits it concurrently
        ray = np.zeros((1, 3), np.float32)
        scene.run(ray, ray + np.float32(1))
    return scene


def _clean(mesh, name):
    """Checked, position-merged vertices and the faces left after dropping repeated-vertex
    and duplicated faces (:func:`_drop_bad_faces`); raises ValueError for a mesh with no
    size or no face of non-zero area.

    Returns
    -------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    flat, cancel : (m,) bool
    bounds : (2, 3) float64
    scale : float
    info : dict
        ``faces_in``, ``degenerate_dropped``, ``duplicates_dropped``.
    vol6, length : (m,) float64
        :func:`_volume6` and :func:`render._inside._cross_length` of each face.
    """
    vertices, faces = check_mesh(mesh)
    n_in = len(faces)
    vertices, faces, bounds = _merge_by_position(vertices, faces)
    bounds = np.array(column_bounds(vertices) if bounds is None else bounds)
    scale = float(np.linalg.norm(bounds[1] - bounds[0]))
    if not scale > 0:
        raise ValueError(f"{name} has zero size (all vertices coincide)")
    faces, flat, cancel, n_repeated, n_duplicate, vol6, length = _drop_bad_faces(
        vertices, faces, scale)
    if len(faces) == 0 or flat.all():
        raise ValueError(f"{name}: all {n_in} faces are degenerate (zero area)")
    info = dict(faces_in=n_in, degenerate_dropped=n_repeated + int(flat.sum()),
                duplicates_dropped=n_duplicate)
    return vertices, faces, flat, cancel, bounds, scale, info, vol6, length


def _bodies_to_repair(body, nb, body_balanced, body_manifold, name):
    """Bodies that get the per-body repairs: the unbalanced ones, and the balanced but
    non-manifold ones (closed parts touching at an edge may hold a closed part that is
    inside out); at most ``_MAX_REPAIR_BODIES``, the largest."""
    todo = np.flatnonzero(~body_balanced | ~body_manifold)
    if len(todo) > _MAX_REPAIR_BODIES:
        log.warning("%s: %d unbalanced bodies; repairing the %d largest only", name, len(todo),
                    _MAX_REPAIR_BODIES)
        sizes = np.bincount(body, minlength=nb)[todo]
        todo = todo[np.argsort(-sizes, kind="stable")[:_MAX_REPAIR_BODIES]]
    return todo


def _repair_bodies(vertices, faces, body, flat, cancel, body_balanced, body_manifold, state,
                   fill_holes, info, name):
    """Per-body repairs of the bodies that are not balanced (see the module docstring):
    fins dropped (marked ``flat``) when that closes a body, bodies re-wound, small holes
    filled. Updates ``flat``, ``body_balanced`` and ``info`` in place. ``state`` is
    ``(balanced, boundary, conflict)`` of :func:`render.cleaning.edge_state` on ``faces``
    (an edge belongs to one body: a body left as it is keeps its rows).

    Returns
    -------
    vertices, faces, body, flat
        With the fill vertices and faces appended.
    open_edges : dict
        Body -> (k, 2) boundary edges of the bodies left open.
    """
    nb = len(body_balanced)
    todo = _bodies_to_repair(body, nb, body_balanced, body_manifold, name)
    open_edges = {}
    if not len(todo):
        return vertices, faces, body, flat, open_edges
    nv = len(vertices)
    nv_total = nv
    # (bodies numbered in face order, one body always: the stable sort is the identity,
    # and a body's rows are a slice: views, no copies of its faces and marks)
    in_order = nb == 1 or bool((body[1:] >= body[:-1]).all())
    order = None if in_order else np.argsort(body, kind="stable")
    starts = np.searchsorted(body if in_order else body[order], np.arange(nb + 1))
    copied = False  # faces are copied before the first re-wound body is written
    extra_v, new_faces, new_body = [], [], []
    for b in todo:
        fidx = slice(starts[b], starts[b + 1]) if in_order else order[starts[b]:starts[b + 1]]
        f = faces[fidx]
        c = cancel[fidx]
        if c.any() and not c.all() and edge_balance(f[~c], nv)[0].all():
            # the body is closed once its face/reverse-face fins are removed
            rows = np.arange(starts[b], starts[b + 1]) if in_order else fidx
            flat[rows[c]] = True
            info["fins_dropped"] += int(c.sum())
            body_balanced[b] = True
            continue
        f2 = _rewind(vertices, f, body_manifold[b], state[2][fidx].any())
        if f2 is f:  # as found: the rows of the whole mesh hold
            if body_balanced[b]:
                continue
            bal, bnd = state[0][fidx], state[1][fidx]
        else:
            info["rewound"] += 1
            f = f2
            if not copied:
                faces, copied = faces.copy(), True
            faces[fidx] = f
            if body_balanced[b]:
                continue
            bal, _, bnd = edge_balance(f, nv)
        open_edges[b] = _marked_edges(f, bnd)
        if bal.all() or fill_holes <= 0 or not bnd.any():
            body_balanced[b] = bal.all()
            continue
        fill = _fill_body_holes(vertices, f, open_edges[b], fill_holes, nv_total)
        if fill is None:
            continue
        nv_new, nf_new, n_filled = fill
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
        flat = np.concatenate([flat, np.zeros(len(faces) - len(flat), bool)])
    return vertices, faces, body, flat, open_edges


def _fill_body_holes(vertices, f, fe, fill_holes, nv_total):
    """Fill the holes of one open body (faces ``f`` of ``vertices``, boundary half-edges
    ``fe`` (k, 2) of :func:`_marked_edges`) when all are shorter than ``fill_holes`` x the
    body's size and the filled body is a balanced closed surface.

    Returns ``(new vertices (j, 3), new faces with new vertices numbered from nv_total,
    holes filled)``, or None when the body stays as found.
    """
    nv = len(vertices)
    fv = vertices[np.flatnonzero(np.bincount(f.reshape(-1)))]  # = np.unique(f), faster
    lo, hi = column_bounds(fv)
    size = float(np.linalg.norm(hi - lo))
    filled = _fill_small_holes(vertices, fe, fill_holes * size)
    if filled is None or filled[2] == 0:
        return None
    nv_new, nf_new, n_filled, n_left = filled
    if n_left:
        return None  # a big opening stays open: the winding number judges the body
    nf_new = nf_new.copy()
    nf_new[nf_new >= nv] += nv_total - nv
    # accept the fill only if it makes the body a balanced closed surface
    bal2, _, _ = edge_balance(np.concatenate([f, nf_new]), nv_total + len(nv_new))
    if not bal2.all():
        return None
    return nv_new, nf_new, n_filled


def _count_kinds(info, closed, wsolid, filled, verdict, kind):
    """Body and face counts per kind into ``info`` (``filled``: bodies closed by fans,
    counted as winding-number solids, not as closed)."""
    nb = len(closed)
    solid_body = closed | wsolid
    info["solid_bodies"] = int(solid_body.sum())
    info["shell_bodies"] = int(nb - solid_body.sum())
    info["closed_bodies"] = int((closed & ~filled).sum())
    info["winding_solid_bodies"] = int((verdict == SOLID_W).sum())
    info["winding_filled_bodies"] = int(filled.sum())
    info["uncertain_bodies"] = int((verdict == UNCERTAIN).sum())
    info["winding_shell_bodies"] = int((verdict == SHELL_W).sum())
    info["untested_bodies"] = int(nb - (closed & ~filled).sum() - (verdict > 0).sum())
    info["shell_faces"] = int((kind == SHELL).sum())


def _known_cap_edges(faces, body, flat, cand, found):
    """:func:`render._inside.unbalanced_edges` of the faces of the bodies ``cand`` from the
    edge counts of the whole mesh as found (``found``: its faces and
    :func:`render.cleaning.edge_state`'s counts), when those faces are still as found
    (not re-wound, no zero-area face, nothing appended); else None. An edge belongs to
    the body of its vertices, and the counts are ordered by ``(a, b)`` whatever the
    number of vertices, so the subset is what ``unbalanced_edges`` returns."""
    faces0, net0 = found
    if net0 is None:
        return None
    n0 = len(faces0)
    member = np.isin(body, cand)
    if member[n0:].any() or flat[member].any():
        return None
    a, b, net = net0
    if member.all():  # one judged body, the usual case: no subsets to take
        same = faces is faces0 or np.array_equal(faces, faces0)
        return half_edges(a, b, net) if same else None
    mine = member[:n0]
    f0 = faces0[mine]
    if not np.array_equal(faces[:n0][mine], f0):
        return None
    in_cand = np.zeros(int(faces0.max()) + 1, bool)
    in_cand[f0.reshape(-1)] = True
    sel = in_cand[a]
    return half_edges(a[sel], b[sel], net[sel])


def _judge_open(vertices, faces, body, flat, closed, verdict, info, found, enclosing, scale,
                bounds=None, length=None):
    """Winding-number verdicts for the open bodies (see :mod:`render._inside`); flips the
    bodies found inside out and closes the openings of those judged solid with fans where
    a fan fits (:func:`render._inside.closing_fans`). ``found``: see
    :func:`_known_cap_edges`; ``enclosing``: (nb,) bool, the closed bodies of positive
    volume; ``scale``: the mesh's diagonal; ``bounds``: the
    :func:`render.cleaning.column_bounds` of ``vertices`` when known; ``length``: the
    :func:`render._inside._cross_length` of each face when known. Returns
    ``(vertices, faces, body, flat, verdict (nb,) int8, filled (nb,) bool, judged)``,
    the fans appended; ``judged``: ``(scene, faces)``, the
    judgement's :class:`render._embree.ExtendableScene` and the faces it holds when those
    are all the faces left once the zero-area ones are dropped, else None."""
    nb = len(verdict)
    open_ = ~closed
    nfaces = np.bincount(body, weights=~flat, minlength=nb)
    cand = np.flatnonzero(open_ & (nfaces >= MIN_FACES))
    info["winding_flipped"] = 0
    filled = np.zeros(nb, bool)
    if not len(cand):
        return vertices, faces, body, flat, verdict, filled, None
    if len(cand) > MAX_JUDGED:
        tri = vertices[faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                                    axis=1)
        barea = np.bincount(body, weights=area, minlength=nb)[cand]
        cand = np.sort(cand[np.argsort(-barea, kind="stable")[:MAX_JUDGED]])
    # the faces cast against (no copy when none has zero area)
    fk, bk = (faces, body) if not flat.any() else (faces[~flat], body[~flat])
    j = judge_open_bodies(vertices, fk, bk, cand,
                          cap_edges=_known_cap_edges(faces, body, flat, cand, found),
                          bounds=bounds,
                          area=None if length is None else length if fk is faces
                          else length[~flat])
    verdict[j.bodies] = j.verdict
    # rims of different bodies bounding one wall (a tube open at both rims): bridged by
    # strips where the winding number says so (render._bridges.rim_bridges)
    bridged = np.zeros(0, np.int64)
    if len(cand) >= 2 and j.field is not None and len(j.field.cap_edges):
        sf, sb, bridged = rim_bridges(vertices, fk, bk, j.field)
        if len(bridged):
            verdict[bridged] = SOLID_W
            filled[bridged] = True
            faces = np.concatenate([faces, sf])
            body = np.concatenate([body, sb])
            flat = np.concatenate([flat, np.zeros(len(sf), bool)])
    scene = None if j.field is None else j.field.scene
    judged = (scene, fk) if isinstance(scene, ExtendableScene) and \
        np.isin(bk, cand).all() else None
    flip = j.bodies[j.flip & (j.verdict == SOLID_W) & ~np.isin(j.bodies, bridged)]
    if len(flip):
        faces = faces.copy()
        m = np.isin(body, flip)
        faces[m] = faces[m][:, ::-1]
        info["winding_flipped"] = int(len(flip))
    # openings of the solid bodies closed by fans (render._inside.closing_fans); their
    # boundary is the field's when the field was built on exactly their faces
    solid = j.bodies[(j.verdict == SOLID_W) & ~np.isin(j.bodies, bridged)]
    same = (j.field is not None and len(solid) == len(j.bodies) and not len(flip)
            and not flat[np.isin(body, solid)].any())
    apex, ff, fb = closing_fans(vertices, faces, body, solid, j.field,
                                j.field.cap_edges if same else None, bounds)
    if len(ff):
        vertices = np.concatenate([vertices, apex])
        faces = np.concatenate([faces, ff])
        body = np.concatenate([body, fb])
        flat = np.concatenate([flat, np.zeros(len(ff), bool)])
        filled[np.unique(fb)] = True
        # a body inside out by its own winding number (the inner wall of a hollow ball,
        # holed, judged without the closed outer wall) is a cavity when it lies inside
        # the closed solids (``enclosing``): flipped back, with its fans, it is counted
        # as one (_orient_closed)
        back = flip[filled[flip]]
        if len(back) and enclosing.any():
            back = back[_inside_share(vertices, faces, _body_samples(vertices, faces, body, back),
                                      enclosing[body], scale) >= 0.9]
            if len(back):
                m = np.isin(body, back)
                faces[m] = faces[m][:, ::-1]
                info["winding_flipped"] -= int(len(back))
    return vertices, faces, body, flat, verdict, filled, judged


def _orient_closed(vertices, faces, body, closed, wsolid, filled, vol, scale, info):
    """Flip closed bodies of negative volume, unless they are cavities: a closed body is a
    cavity when the winding number of the other solids exceeds 3/4 at nearly all (90 %) of
    up to 16 of its vertices (the inner wall of a hollow ball). An inverted hull of a convex
    decomposition has vertices on the outer surface (w <= 1/2 there) and is flipped.
    ``filled``: bodies closed by fans (:func:`_judge_open`), oriented by the winding
    number: tested as cavities too when closed by themselves, never flipped.

    A cavity inside a body solid by winding number only (``wsolid``: open, e.g. the outer
    wall of a hollow ball with holes), not inside the closed ones, cannot be counted by
    the crossing counter of the closed solids (clamped at 0, it would count from the
    cavity's far wall on); it is judged with the winding number instead (it joins
    ``WSOLID``, where it cancels the enclosing body's *w*).

    A closed body of negative volume inside no solid is an inverted wall (a whole mesh,
    or a part, turned inside out): flipped, it takes the closed bodies inside it along
    (:func:`_nested_in`), so that orientations relative to it hold: the inner wall of an
    inverted hollow ball (outwards, positive) becomes its cavity again, a ball inside that
    cavity a solid.

    Returns ``(faces, to_w (nb,) bool)``: the faces, flipped ones reversed, and the
    cavities to judge by the winding number."""
    nb = len(closed)
    to_w = np.zeros(nb, bool)
    solid = closed | filled
    neg = np.flatnonzero(solid & (vol < -1e-12 * scale ** 3))
    # a body closed only together with another (rim_bridges' strips) has no volume alone
    neg = neg[[not filled[b] or edge_balance(faces[body == b], len(vertices))[0].all()
               for b in neg]] if filled[neg].any() else neg
    if not len(neg):
        return faces, to_w
    pos = solid & (vol > 0)
    samples = _body_samples(vertices, faces, body, neg)  # (taken once for both tests)
    cavity = _inside_share(vertices, faces, samples, (pos | wsolid)[body], scale) >= 0.9
    if cavity.any() and wsolid.any():
        in_closed = _inside_share(vertices, faces, [samples[i] for i in np.flatnonzero(cavity)],
                                  pos[body], scale) >= 0.9
        to_w[neg[cavity][~in_closed]] = True
    flip = neg[~cavity & ~filled[neg]]
    n_cavities = int(cavity.sum())
    if len(flip):
        faces = faces.copy()
        m = np.isin(body, flip)
        faces[m] = faces[m][:, ::-1]
        inner = _nested_in(vertices, faces, body, flip, solid & ~filled, vol, m, scale)
        if len(inner):
            # inside an inverted wall, bodies keep their orientation relative to it (the
            # winding number's |w| is unchanged): turned with it, the ones that faced
            # outwards are its cavities, the ones that faced inwards solids inside it
            n_cavities += int((vol[inner] > 0).sum()) - int(np.isin(inner, neg[cavity]).sum())
            to_w[inner] = False
            g = np.isin(body, inner)
            faces[g] = faces[g][:, ::-1]
            flip = np.concatenate([flip, inner])
    info["cavities"] = n_cavities
    info["flipped"] = int(len(flip))
    return faces, to_w


def _nested_in(vertices, faces, body, turned, candidates, vol, mask, scale):
    """The closed bodies among ``candidates`` ((nb,) bool; not those of ``turned``) that lie
    inside the bodies ``turned`` (inverted walls just flipped, ``mask`` (nf,) bool their
    faces in ``faces``): the winding number of those faces exceeds ``W_IN`` at 90 % of
    their vertices (:func:`_inside_share`). (k,) int64 body indices."""
    others = np.flatnonzero(candidates & (vol != 0))
    others = others[~np.isin(others, turned)]
    if not len(others):
        return others
    return others[_inside_share(vertices, faces, _body_samples(vertices, faces, body, others),
                                mask, scale) >= 0.9]


def _body_samples(vertices, faces, body, bodies):
    """Up to 16 vertices of each body of ``bodies`` (evenly spaced among its vertices in
    index order): a list of (k_i, 3) arrays, one per body, for :func:`_inside_share`."""
    order = np.argsort(body, kind="stable")
    starts = np.searchsorted(body[order], np.arange(int(body.max()) + 2))
    pts = []
    for b in bodies:
        vb = np.unique(faces[order[starts[b]:starts[b + 1]]])
        pts.append(vertices[vb[np.linspace(0, len(vb) - 1, min(16, len(vb))).astype(np.int64)]])
    return pts


def _inside_share(vertices, faces, samples, mask, scale):
    """Per body, the share of its sample vertices (``samples``: :func:`_body_samples`, one
    array per body) where the winding number of the faces ``mask`` ((nf,) bool;
    :class:`render._inside.CappedWinding`) exceeds ``W_IN``; 0 where ``mask`` holds no
    face. (len(samples),) float."""
    fidx = np.flatnonzero(mask)
    k = len(samples)
    if not len(fidx) or not k:
        return np.zeros(k)
    owner = np.concatenate([np.full(len(p), i) for i, p in enumerate(samples)])
    w = CappedWinding(vertices, faces[fidx], step=1e-6 * scale)(np.concatenate(samples))
    return np.bincount(owner, weights=w > W_IN, minlength=k) / np.bincount(owner, minlength=k)
