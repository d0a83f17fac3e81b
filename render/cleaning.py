"""Mesh cleaning: one implementation of each job, for the tracer and the mesh loader.

* :func:`merge_by_position` -- merge vertices with the same position (to ~1e-9 of the
  bounding-box diagonal), whatever their UVs or normals;
* :func:`repeated_vertex_faces` and :func:`duplicate_face_groups` /
  :func:`duplicate_faces` -- faces with a repeated vertex, faces with the same three
  vertices as another (in any order);
* :func:`edge_uses`, :func:`edge_balance` and :func:`edge_state` -- how often each edge is
  used, in which directions (open, non-manifold, consistently wound);
* :func:`components` -- faces grouped into bodies connected through shared vertices;
* :func:`used_vertices` -- the vertices a face set uses, the faces renumbered into them.

Kept hand-written where trimesh's helpers are slower on 1M-face meshes (same results;
numbers in :func:`unique_rows` and :func:`components`).

:mod:`render._prepare` cleans every mesh the tracer gets with these; ``thickgen.meshes``
builds its trace mesh and its quality statistics with the same functions, so the
statistics describe the topology the tracer sees. Everything is vectorised (sorts, no
Python loops over faces) and deterministic.
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

__all__ = ["merge_by_position", "repeated_vertex_faces", "duplicate_face_groups",
           "duplicate_faces", "directed_edges", "edge_uses", "edge_balance", "edge_state",
           "components", "graph_labels", "unique_rows", "rows_distinct", "corner_columns",
           "cross_columns", "norm_columns", "used_vertices"]

_MUL = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9], dtype=np.uint64)


# --------------------------------------------------------------------------- grouping
def column_bounds(vertices):
    """``(min (3,), max (3,))`` of (n, 3) ``vertices``, column by column (the same values
    as ``min(0)`` / ``max(0)``, several times faster)."""
    cols = [vertices[:, k] for k in range(3)]
    return np.array([c.min() for c in cols]), np.array([c.max() for c in cols])


def radius_about(vertices, centre) -> float:
    """Largest distance of the (n, 3) ``vertices`` from ``centre`` (3,), column by column
    (the same float64 operations, in the same order, as on the rows:
    ``sqrt(((v - centre) ** 2).sum(axis=1).max())``)."""
    d2 = None
    for k in range(3):
        d = vertices[:, k].astype(np.float64) - centre[k]
        d2 = d * d if d2 is None else d2 + d * d
    return float(np.sqrt(d2.max()))


def _rows_any(mask):
    """``mask.any(axis=1)`` of an (n, 3) bool array, column by column (~13x faster:
    numpy reduces a short last axis one row at a time, ~12 ms on 890k rows)."""
    return mask[:, 0] | mask[:, 1] | mask[:, 2]


def _rows_all(mask):
    """``mask.all(axis=1)`` of an (n, 3) bool array, column by column (see
    :func:`_rows_any`)."""
    return mask[:, 0] & mask[:, 1] & mask[:, 2]


def _all_distinct(key) -> bool:
    """Whether the 1-d integer ``key`` has no repeated value (one sort, no permutation)."""
    s = np.sort(key)
    return bool((s[1:] != s[:-1]).all())


def _row_hash(q) -> np.ndarray:
    """(n,) uint64 hash (wrapping) of the rows of an (n, 3) int64 array ``q``."""
    u = q.view(np.uint64)  # two's complement; the arithmetic below wraps modulo 2**64
    return ((u[:, 0] * _MUL[0] + u[:, 1]) * _MUL[1] + u[:, 2]) * _MUL[2]


def rows_distinct(q) -> bool:
    """Whether the rows of the (n, 3) int64 array ``q`` have distinct hashes (one sort):
    True proves the rows pairwise distinct; False means two rows are equal or, rarely,
    share a hash."""
    return _all_distinct(_row_hash(np.asarray(q, dtype=np.int64)))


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


def unique_rows(a) -> Tuple[np.ndarray, np.ndarray]:
    """Unique rows of an integer array.

    Groups are numbered in lexicographic order of the rows. Rows that fit one int64 key
    are grouped with a single sort of that key (the same result as a lexsort of the
    columns, several times faster). Kept instead of ``trimesh.grouping.unique_rows``
    (same groups): on face rows with vertex indices >= 2**21 trimesh falls back to a
    void-dtype sort, about 3x slower on 1.3M rows.

    Parameters
    ----------
    a : (n, k) int

    Returns
    -------
    first : (g,) int64
        Index of the first row of each group.
    inverse : (n,) int64
        Group of each row.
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


_LOOKUP_BLOCK = 1 << 16  # _in_sorted: keys per block of the table look-up


def _in_sorted(key, values):
    """Whether each of ``key`` (n,) int64 is in ``values`` (k,) int64, sorted: a table
    of the values' low bits first (a few ms for a million keys, where a search of every
    key among the values costs ~45 ms and np.isin's sort more), then a search for the
    keys it lets through only. Exact (a shared low-bit pattern only lets a key through).

    The table has at least 32 x as many slots as there are values and 1/8 as many as
    keys (12 to 24 bits): a search costs ~60 ns per key let through, a table slot ~1 ns
    (one core, the open 890k-face sphere's calls: 2.7M keys among 1,374 values 12.7 -> 7.2 ms,
    445k among 445k 14.8 -> 8.7 ms, 891k among 60k 23.0 -> 18.9 ms)."""
    bits = min(24, max(12, max(32 * len(values), len(key) // 8).bit_length()))
    low = np.int64((1 << bits) - 1)
    table = np.zeros(1 << bits, bool)
    table[values & low] = True
    # the table looked up block by block (cache-sized low-bit temporaries, not one of
    # 8 bytes per key: 6.4 -> 4.3 ms for 2.7M keys)
    hit = np.empty(len(key), bool)
    for i in range(0, len(key), _LOOKUP_BLOCK):
        np.take(table, key[i:i + _LOOKUP_BLOCK] & low, out=hit[i:i + _LOOKUP_BLOCK])
    cand = np.flatnonzero(hit)
    out = np.zeros(len(key), bool)
    if len(cand) and len(values):
        kc = key[cand]
        out[cand] = values[np.minimum(np.searchsorted(values, kc), len(values) - 1)] == kc
    return out


# --------------------------------------------------------------------------- vertices
def merge_by_position(vertices, faces):
    """Merge vertices with identical positions (to ~1e-9 of the scale).

    Quantised positions are compared through a 64-bit hash: one sort of the hashes shows
    whether any two vertices may coincide (usually not: the input comes back unchanged).
    Otherwise they are grouped by hash, and if two different positions share a hash
    (checked) by a lexsort of the three columns, so the result is exact either way.
    Vertices keep the order of their first occurrence; unreferenced vertices are kept.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Returns
    -------
    vertices : (k, 3) float64
        The first vertex of each position (the input array itself when nothing merges).
    faces : (m, 3) int64
        Re-indexed (the input array itself when nothing merges).
    """
    return _merge_by_position(vertices, faces)[:2]


def _merge_by_position(vertices, faces):
    """:func:`merge_by_position`, and the :func:`column_bounds` of the vertices returned
    when they are the input (computed for the scale), else None (a merged vertex keeps
    the first position of its group: the bounds may move by the merge tolerance)."""
    lo, hi = column_bounds(vertices)
    scale = float(np.linalg.norm(hi - lo)) or 1.0
    q = np.ascontiguousarray(np.round(vertices / (scale * 1e-9)).astype(np.int64))
    h = _row_hash(q)
    if _all_distinct(h):
        return vertices, faces, (lo, hi)  # distinct hashes: no two positions coincide
    order, new = _groups(h)
    srt = np.take(q, order, axis=0)
    same = ~new[1:]
    if (srt[1:][same] != srt[:-1][same]).any():  # a hash collision: group exactly
        first, inverse = unique_rows(q)
    else:
        first, inverse = order[new], _inverse(order, new)
    # keep the vertex order of first occurrence (stable, reproducible)
    rank = np.argsort(first, kind="stable")
    remap = np.empty(len(first), dtype=np.int64)
    remap[rank] = np.arange(len(first))
    return vertices[first[rank]], remap[inverse][faces], None


# --------------------------------------------------------------------------- faces
def repeated_vertex_faces(faces) -> np.ndarray:
    """(m,) bool: faces that use one vertex twice (index-degenerate)."""
    return _repeated_vertex(*np.ascontiguousarray(np.asarray(faces).T))


def _repeated_vertex(f0, f1, f2):
    """:func:`repeated_vertex_faces` of the faces' columns."""
    return (f0 == f1) | (f1 == f2) | (f0 == f2)


def duplicate_face_groups(faces) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """Faces grouped by their vertex set (same three vertices in any order).

    Parameters
    ----------
    faces : (m, 3) int64

    Returns
    -------
    None when no two faces share their vertex set (the usual case, found with one sort),
    else ``(first, inverse)`` as :func:`unique_rows` of the faces' sorted rows: ``first``
    (g,) the first face of each group, ``inverse`` (m,) the group of each face.
    """
    return _duplicate_groups(*np.ascontiguousarray(np.asarray(faces).T))


def _duplicate_groups(f0, f1, f2):
    """:func:`duplicate_face_groups` of the faces' columns ((m,) int64 each)."""
    lo = np.minimum(np.minimum(f0, f1), f2)
    hi = np.maximum(np.maximum(f0, f1), f2)
    mid = f0 + f1 + f2 - lo - hi
    # :func:`_row_key` of the sorted rows (lo, mid, hi), from the columns
    if len(lo) and lo.min() >= 0:
        base = int(hi.max()) + 1
        if base ** 3 < 2 ** 63 and _all_distinct((lo * base + mid) * base + hi):
            return None
    return unique_rows(np.stack([lo, mid, hi], axis=1))  # the rows, sorted


def duplicate_faces(faces) -> np.ndarray:
    """(m,) bool: faces whose vertex set repeats an earlier face's (either winding)."""
    groups = duplicate_face_groups(faces)
    dup = np.zeros(len(faces), dtype=bool)
    if groups is not None:
        dup[:] = True
        dup[groups[0]] = False
    return dup


def used_vertices(vertices, faces):
    """The vertices that ``faces`` use and the faces renumbered into them: the same
    triangles in the same order, without a copy of every vertex of the mesh.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int

    Returns
    -------
    vertices : (k, 3)
        ``vertices`` of the k distinct indices of ``faces``, in index order.
    faces : (m, 3) int64
    """
    faces = np.asarray(faces)
    used, inv = np.unique(faces.reshape(-1), return_inverse=True)
    return np.asarray(vertices)[used], inv.reshape(faces.shape)


# --------------------------------------------------------------------------- edges
def directed_edges(faces):
    """Directed edges of the faces, 3 per face in order (0->1, 1->2, 2->0): (3m,) each."""
    src = np.ascontiguousarray(faces).reshape(-1)
    dst = np.empty((len(faces), 3), dtype=faces.dtype)
    dst[:, :2] = faces[:, 1:]
    dst[:, 2] = faces[:, 0]
    return src, dst.reshape(-1)


def _edge_keys(faces, nv):
    """Directed edge codes ``src * nv + dst``, forward and reversed, and ``src``/``dst``."""
    src, dst = directed_edges(np.asarray(faces, dtype=np.int64))
    return src * nv + dst, dst * nv + src, src, dst


def _edge_groups(fwd, rev, src, dst):
    """Undirected edges of the directed edges (:func:`_edge_keys`): the edge of each
    directed edge (``inv``, edges numbered in order of ``min * nv + max``), and per edge its
    balance ``net`` (uses min -> max minus uses max -> min), its use count and one of its
    directed edges."""
    sign = np.where(src < dst, 1, -1)
    order, new = _groups(np.minimum(fwd, rev), stable=False)
    inv = _inverse(order, new)
    nu = int(np.count_nonzero(new))
    net = np.bincount(inv, weights=sign, minlength=nu)
    use = np.bincount(inv, minlength=nu)
    return inv, net, use, order[new]


def edge_net(faces, nv):
    """Undirected edges ``a < b`` of ``faces`` ((e,) each, ordered by ``a * nv + b``) and
    their balance ``net`` (e,) int64: uses a -> b minus uses b -> a (0 on every edge of a
    closed, consistently oriented surface)."""
    fwd, rev, src, dst = _edge_keys(faces, nv)
    _, net, _, first = _edge_groups(fwd, rev, src, dst)
    return _net_edges(src, dst, net, first)


def edge_uses(faces, nv: int) -> Tuple[np.ndarray, bool]:
    """How often each undirected edge is used, and whether winding is consistent.

    Parameters
    ----------
    faces : (m, 3) int
    nv : int
        Number of vertices.

    Returns
    -------
    uses : (e,) int64
        Faces using each distinct undirected edge (1: open, > 2: non-manifold).
    consistent : bool
        No directed edge is used twice (every shared edge is traversed in opposite
        directions by its faces).
    """
    fwd, rev, _, _ = _edge_keys(faces, nv)
    order, new = _groups(np.minimum(fwd, rev), stable=False)
    starts = np.flatnonzero(new)
    return np.diff(np.r_[starts, len(fwd)]), _all_distinct(fwd)


def edge_balance(faces, nv):
    """Per face: whether all its edges are balanced (as many uses u->v as v->u) and
    whether all are manifold (used by at most two faces), and which edges are boundary
    edges (used once).

    A closed, consistently wound manifold surface (the usual case) is recognised with two
    plain sorts: its directed edges are all distinct and equal, as a multiset, to their
    reverses.

    Returns
    -------
    balanced, manifold : (m,) bool
    boundary : (m, 3) bool
        Per face edge (0->1, 1->2, 2->0).
    """
    return edge_state(faces, nv)[:3]


def edge_state(faces, nv):
    """:func:`edge_balance` and, per face, whether one of its edges is used by exactly two
    faces in the same direction (``conflict`` (m,) bool): a body without such a face is
    consistently wound in trimesh's sense (``Trimesh.is_winding_consistent``, which looks
    at the edges used exactly twice only), and :func:`edge_net`'s ``(a, b, net)`` (None when
    every edge is balanced: the two-sort case)."""
    src, dst = directed_edges(np.asarray(faces, dtype=np.int64))
    m = len(faces)
    if m and not (src == dst).any() and (int(nv) ** 2).bit_length() < 62:
        # one plain sort of the undirected codes tagged with the direction: the directed
        # edges are distinct when the tagged codes are; then (no loop a -> a) the surface
        # is closed when every undirected code is held twice (once each way). The codes
        # min(src, dst) * nv + max(src, dst) are min(fwd, rev) of _edge_keys, built in
        # place (no forward and reversed code arrays: 3 x 8 bytes per edge less touched;
        # the array of the maxima takes the tagged codes)
        tagged = np.maximum(src, dst)
        und = np.minimum(src, dst)
        und *= nv
        und += tagged
        np.left_shift(und, 1, out=tagged)
        tagged |= src > dst
        tagged.sort()
        if (tagged[1:] != tagged[:-1]).all():
            tagged >>= 1
            if len(tagged) % 2 == 0 and (tagged[0::2] == tagged[1::2]).all():
                return (np.ones(m, bool), np.ones(m, bool), np.zeros((m, 3), bool),
                        np.zeros(m, bool), None)
            codes = [und, tagged]  # (handed over: _open_state frees them once used)
            del und, tagged
            return _open_state(src, dst, nv, codes)
        del und, tagged
        return _shared_state(src * nv + dst, dst * nv + src, src, dst)
    fwd, rev = src * nv + dst, dst * nv + src
    sf = np.sort(fwd)
    if (sf[1:] != sf[:-1]).all():
        # the reversed codes are the same set only if their (wrapping int64) sums of
        # squares agree (their plain sums always do: every vertex of a face starts one of
        # its edges and ends one): an open surface skips that sort
        if np.dot(fwd, fwd) == np.dot(rev, rev) and np.array_equal(sf, np.sort(rev)):
            return (np.ones(m, bool), np.ones(m, bool), np.zeros((m, 3), bool),
                    np.zeros(m, bool), None)
        codes = [np.minimum(fwd, rev), None]
        del sf, fwd, rev
        return _open_state(src, dst, nv, codes)
    return _shared_state(fwd, rev, src, dst)


def _shared_state(fwd, rev, src, dst):
    """:func:`edge_state` of faces with a directed edge used twice or more."""
    inv, net, use, first = _edge_groups(fwd, rev, src, dst)
    net_e, use_e = net[inv].reshape(-1, 3), use[inv].reshape(-1, 3)
    balanced_edge = net_e == 0
    return (_rows_all(balanced_edge), _rows_all(use_e <= 2), use_e == 1,
            _rows_any((use_e == 2) & ~balanced_edge), _net_edges(src, dst, net, first))


def _open_state(src, dst, nv, codes):
    """:func:`edge_state` of faces whose directed edges ``src -> dst`` are all distinct but
    not all matched by their reverse (a consistently wound open surface): every edge is
    used once (boundary) or twice in opposite directions, so none is non-manifold or a
    conflict; no grouping of the edges is needed. ``codes``: a list ``[und, su]``, the
    undirected codes ``min * nv + max`` of the directed edges and the same sorted (None
    when not known), emptied here so that each is freed once used."""
    m = len(src) // 3
    und, su = codes
    codes.clear()
    # undirected codes min * nv + max, sorted: with distinct directed edges, a code held
    # once is a boundary edge (its reverse is not used) and one held twice an edge used in
    # both directions; a search among the few boundary codes (not of every reverse code
    # among all edges, ~4x the cost of this sort)
    if su is None:
        su = np.sort(und)
    first = np.ones(len(su), bool)
    np.not_equal(su[1:], su[:-1], out=first[1:])
    once = first.copy()
    once[:-1] &= first[1:]
    single = su[once]
    loop = src == dst  # (a repeated vertex) its own reverse: used, not a boundary
    boundary = _in_sorted(und, single)  # (a low-bit table first: ~4x less than a search)
    del und
    if loop.any():
        boundary &= ~loop
    # undirected edges a < b in order of a * nv + b (each code once, loops a -> a left
    # out): each edge used a -> b (net 0 when its reverse is used too, else +1), and the
    # boundary edges used b -> a only (net -1); the codes of those few directed edges from
    # their ends (src * nv + dst forward, dst * nv + src reversed)
    lo = src < dst
    ahead = np.flatnonzero(boundary & lo)
    back = np.flatnonzero(boundary & ~lo)
    key = su[first]
    del su, first
    if loop.any():
        key = key[key // nv != key % nv]
    net = np.zeros(len(key), np.int64)
    net[np.searchsorted(key, src[ahead] * nv + dst[ahead])] = 1
    net[np.searchsorted(key, dst[back] * nv + src[back])] = -1
    b3 = boundary.reshape(-1, 3)
    return (~_rows_any(b3), np.ones(m, bool), b3, np.zeros(m, bool),
            (key // nv, key % nv, net))


def _net_edges(src, dst, net, first):
    """:func:`edge_net`'s ``(a, b, net)`` from :func:`_edge_groups`."""
    s, d = src[first], dst[first]
    return np.minimum(s, d), np.maximum(s, d), net.astype(np.int64)


# --------------------------------------------------------------------------- bodies
def components(faces, nv: int) -> np.ndarray:
    """Connected body of each face (faces sharing a vertex are connected).

    Parameters
    ----------
    faces : (m, 3) int64
    nv : int
        Number of vertices.

    Returns
    -------
    body : (m,) int64
        Bodies numbered 0.. in order of their lowest vertex index.

    Notes
    -----
    ``trimesh.graph.connected_component_labels`` gives the same labels but is about 18 %
    slower on 1.3M faces (0.41 s vs 0.35 s: it copies the edges into an (n, 2) int64 array
    first), so the graph is labelled here directly (:func:`graph_labels`).
    """
    # vertex-vertex adjacency through face edges (two edges per face connect all three)
    # (int32 node numbers where they fit: the sparse matrix of a large graph takes them
    # as they are, where int64 ones are copied to int32)
    idx = np.int32 if nv < 2 ** 31 else np.int64
    labels = graph_labels(faces[:, :2].astype(idx).ravel(), faces[:, 1:].astype(idx).ravel(),
                          nv)
    body = labels[faces[:, 0]]
    # number the bodies 0.. in label order (labels of unused vertices are skipped)
    used = np.zeros(int(labels.max()) + 1 if len(labels) else 0, dtype=np.int64)
    used[body] = 1
    return (np.cumsum(used) - 1)[body]


_UNION_FIND_EDGES = 32768  # graph_labels: up to this many edges by union-find rounds


def graph_labels(a, b, n: int) -> np.ndarray:
    """Connected components of the undirected graph of ``n`` nodes with edges
    ``a[i] -- b[i]`` ((e,) int each).

    Returns
    -------
    (n,) int64
        Component of each node, numbered in order of the component's lowest node (an
        isolated node is a component of its own): the labels of scipy's
        ``connected_components(directed=False)``, which numbers them so.

    Notes
    -----
    Up to ``_UNION_FIND_EDGES`` edges by rounds of union-find (each round hooks the larger
    of the two roots of every edge that joins two trees onto the smaller, so a root is its
    tree's lowest node, then pointer jumping; edges inside one tree are dropped; every
    tree with an edge out merges, so at most log2(n) rounds): on a graph of a few
    thousand edges scipy's graph validation and sparse conversions cost more than the
    labelling (~0.25 ms of a 2k-face mesh's ~0.3 ms). Larger graphs go to scipy (faster
    there: 5.0 against 7.5 ms on 100k faces).
    """
    if np.size(a) > _UNION_FIND_EDGES:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        # (scipy keeps int32 indices as given, and copies others to int32 where n fits)
        idx = np.int32 if n < 2 ** 31 else np.int64
        a = np.asarray(a, dtype=idx).reshape(-1)
        b = np.asarray(b, dtype=idx).reshape(-1)
        g = coo_matrix((np.ones(len(a), dtype=np.int8), (a, b)), shape=(n, n))
        return connected_components(g, directed=False)[1].astype(np.int64)
    a = np.asarray(a, dtype=np.int64).reshape(-1)
    b = np.asarray(b, dtype=np.int64).reshape(-1)
    parent = np.arange(n, dtype=np.int64)
    while len(a):
        pa, pb = parent[a], parent[b]  # roots: parent is fully compressed here
        join = np.flatnonzero(pa != pb)
        if not len(join):
            break
        a, b, pa, pb = a[join], b[join], pa[join], pb[join]
        np.minimum.at(parent, np.maximum(pa, pb), np.minimum(pa, pb))
        while True:
            up = parent[parent]
            if np.array_equal(up, parent):
                break
            parent = up
    root = parent == np.arange(n)
    return (np.cumsum(root) - 1)[parent]


# face arithmetic column by column (shared by the preparation, the judgement and the
# contact planes)
_BLOCK = 16384  # faces per block of _by_blocks


def corner_columns(vertices, faces):
    """Coordinates of the faces' corners, column by column: ``c[i][k]`` (m,) is
    coordinate k of corner i (contiguous arrays: much faster arithmetic than on the
    columns of (m, 3) arrays)."""
    vt = np.ascontiguousarray(vertices.T)
    ft = np.ascontiguousarray(faces.T)
    return [[vt[k].take(ft[i]) for k in range(3)] for i in range(3)]


def cross_columns(a, b):
    """Cross product of vectors given as three (m,) coordinate arrays, as a list of three
    (m,) arrays: the same operations, hence the same bits, as ``np.cross``."""
    return [a[j] * b[k] - a[k] * b[j] for j, k in ((1, 2), (2, 0), (0, 1))]


def norm_columns(x):
    """Length of vectors given as three (m,) coordinate arrays (the same bits as
    ``np.linalg.norm(..., axis=1)``: squares summed in order)."""
    return np.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])


def _by_blocks(vertices, faces, fn, n_out: int = 0, ft=None):
    """``fn(*corners)`` (an elementwise function of :func:`corner_columns`' columns, one float64
    value per face) block by block: the same values as on whole columns, with the
    temporaries kept in the CPU cache (about twice as fast on large meshes). With
    ``n_out`` > 0, ``fn`` returns a tuple of that many such values and so does this: one
    pass (one transpose, one gather of the corners) for several per-face values. ``ft``:
    the faces transposed, (3, m) contiguous rows, when at hand."""
    vt = np.ascontiguousarray(vertices.T)
    ft = np.ascontiguousarray(faces.T) if ft is None else ft
    out = [np.empty(len(faces)) for _ in range(max(n_out, 1))]
    for i in range(0, len(faces), _BLOCK):
        fi = ft[:, i:i + _BLOCK]
        r = fn(*([vt[k].take(fi[j]) for k in range(3)] for j in range(3)))
        for o, x in zip(out, r if n_out else (r,)):
            o[i:i + _BLOCK] = x
    return tuple(out) if n_out else out[0]


def _ranges(starts, counts):
    """Concatenated ``arange(s, s + c)`` for each start and count (int64)."""
    first = np.cumsum(counts) - counts
    return np.repeat(starts - first, counts) + np.arange(int(counts.sum()))
