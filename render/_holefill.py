"""Triangulations of boundary loops that continue the surface around them (private to
:mod:`render`).

A fan closes an opening well where the surface around it is continued by one point
(:func:`render._inside.fill_apex`: a hole in a sphere, in a cone, across the edge of a
box). A hole wider than the part it is cut in is thick has a boundary loop that wraps
around the part's edge: along one side of a knife blade, across its edge, back along the
other side. No point continues both sides; the fan to the loop's centroid cuts a wedge out
of the blade (``holes_r5/011_032_knife`` of the corpus draw of seed 4: -7.1 %).
:func:`continued_triangulation` closes such a loop by a triangulation of its own vertices
(the dynamic programme over sub-polygons of Barequet and Sharir 1995, as in Liepa 2003,
"Filling holes in meshes") whose triangles along the loop lie, as nearly as they can, in
the planes of the faces they meet: the two sides are closed flat, each in its own plane,
and the edge across (-0.3 % on that knife). Liepa's weight, the largest dihedral angle
anywhere in the fill, rounds a square edge off instead (a slab 1 x 0.3 x 0.03 with one
hole of radius 0.05 around its edge: -1.1 %, the fan -0.5 %, this weight 0.0 %; the
narrower slab 1 x 0.1 x 0.03 of ``tests/test_inside_rule.py``, two such holes: the fan
-3.6 %, -1.8 % with one, this weight 0.0 %).

A chain that passes more than once through a vertex (two holes touching at a vertex, a
hole whose boundary touches itself around a fragment left in it) is split there into
simple loops (:func:`chain_loops`, by the faces around the vertex), each triangulated on
its own: left
whole it kept the fan to its centroid, which for a hole across the inner corner of a cup
(floor and inner wall) lies in the cup's hollow and fills a wedge of it
(``holes_r10/011_cup48`` of the corpus draw of seed 23: +3.4 %; -0.05 % split).

Cost: the programme takes about 0.09 ms x n + 0.017 us x n^3 of process CPU time for a
loop of n half-edges (0.025 s at 100, 0.15 s at 200, measured at load 6 on 2 cores);
loops of more than ``MAX_LOOP`` half-edges keep their fan, and the loops of one mesh are
triangulated in chain order while the summed :func:`loop_cost` stays within
``LOOP_BUDGET`` (about 0.3 s; the others keep their fan).
"""

from __future__ import annotations

import numpy as np

WRAPPED = 0.2  # off-plane distance (x mean radius) above which a loop whose faces' planes
# miss one point is triangulated (a slice of a thin part: 0.3-1.2; a jagged cut across a
# bumpy sphere: 0.03-0.08, a hole in a can: 0.09, closed by their fan)
MAX_LOOP = 200  # loops of more half-edges keep their fan (the programme costs about
# 0.09 ms x n + 0.017 us x n^3 of process CPU time: 0.15 s at 200, 0.025 s at 100)
LOOP_WORK = 5000  # the programme's cost per loop in units of the O(n^3) term: n^3 +
# LOOP_WORK x n (the n steps' fixed cost; 0.017 us each)
LOOP_BUDGET = 1.8e7  # loops of a mesh triangulated, in chain order, while their summed
# cost stays within this (0.27-0.36 s: 2 loops of 200, 12 of 100, 352 of 10); the others
# keep their fan


def loop_order(u, v):
    """The vertices of one closed chain of half-edges ``u -> v`` (each (b,) int64) in
    order, or None when the chain is not one simple loop (a vertex used twice: two holes
    touching at a vertex).

    Returns
    -------
    q : (b,) int64
        Vertices, ``q[j] -> q[j + 1]`` (and ``q[-1] -> q[0]``) being half-edges.
    order : (b,) int64
        Index into ``u`` of the half-edge leaving ``q[j]``.
    """
    b = len(u)
    if b < 3 or len(np.unique(u)) != b or len(np.unique(v)) != b:
        return None
    su = np.argsort(u)
    pos = np.searchsorted(u[su], v)
    pos = np.minimum(pos, b - 1)
    nxt = su[pos]
    if not np.array_equal(u[nxt], v):
        return None  # a half-edge ends where none starts
    order = np.empty(b, np.int64)
    j = 0
    for t in range(b):
        order[t] = j
        j = nxt[j]
        if j == 0 and t < b - 1:
            return None  # more than one loop
    return u[order], order


def chain_loops(u, v, faces=None, vertices=None):
    """The simple loops of one closed chain of half-edges ``u -> v`` (each (b,) int64):
    the chain itself when it is one simple loop (:func:`loop_order`); when it passes
    more than once through a vertex (holes touching at a vertex, or a hole whose boundary
    touches itself: its faces around that vertex are several pieces, joined to each
    other by no edge at it), the loops it falls into there; None when it cannot be split
    so (faces not given, or vertices where a vertex is passed three times or more; a
    half-edge ending where none starts; a piece that does not end in the chain).

    At a vertex ``x`` passed m times, the faces around ``x`` (``faces``, oriented as the
    half-edges) form m pieces, each from a half-edge ``x -> c`` leaving it to one
    ``d -> x`` entering it, with gaps of the hole between them; the half-edge entering
    ``x`` from one piece goes on along the one leaving it into the next piece around
    ``x``, which bounds the same gap (:func:`_pairs_at`; pairing a piece's own would walk
    around it). With two pieces the next is the other one; with more, the next
    counter-clockwise about the faces' mean normal at ``x`` (``vertices``).

    Parameters
    ----------
    u, v : (b,) int64
    faces : (m, 3) int64, optional
        Faces holding the chain's half-edges and every other face at the vertices it
        passes more than once (more are allowed).
    vertices : (nv, 3) float64, optional
        Needed where a vertex is passed three times or more.

    Returns
    -------
    list of (q, order), or None
        Per loop, its vertices ``q`` (k,) int64 in order and ``order`` (k,) int64, the
        index into ``u`` of the half-edge leaving ``q[j]`` (as :func:`loop_order`).
    """
    simple = loop_order(u, v)
    if simple is not None:
        return [simple]
    b = len(u)
    if faces is None or b < 3:
        return None
    su, sv = np.argsort(u, kind="stable"), np.argsort(v, kind="stable")
    if not np.array_equal(u[su], v[sv]):
        return None  # the chain does not enter each vertex as often as it leaves it
    xs, first, count = np.unique(u[su], return_index=True, return_counts=True)
    if count.max() > 2 and vertices is None:
        return None
    nxt = np.empty(b, np.int64)
    nxt[sv] = su  # the j-th half-edge entering a vertex goes on along the j-th leaving it
    f = np.asarray(faces, np.int64)
    for x, k, n in zip(xs[count > 1], first[count > 1], count[count > 1]):
        pairs = _pairs_at(int(x), su[k:k + n], sv[k:k + n], u, v, f, vertices)
        if pairs is None:
            return None
        nxt[pairs[:, 0]] = pairs[:, 1]
    loops, seen = [], np.zeros(b, bool)
    for s in range(b):
        if seen[s]:
            continue
        order = [s]
        seen[s] = True
        j = int(nxt[s])
        while j != s:
            if seen[j]:
                return None
            seen[j] = True
            order.append(j)
            j = int(nxt[j])
        order = np.array(order, np.int64)
        q = u[order]
        if len(order) < 3 or len(np.unique(q)) != len(q):
            return None
        loops.append((q, order))
    return loops


def _pairs_at(x, outs, ins, u, v, faces, vertices):
    """Which half-edge goes on along which at a vertex ``x`` that the chain ``u -> v``
    passes m > 1 times (``outs``, ``ins``: (m,) indices of the half-edges leaving and
    entering it): (m, 2) int64 rows (entering, leaving), or None (see
    :func:`chain_loops`)."""
    at = faces[(faces == x).any(axis=1)]
    r = np.argmax(at == x, axis=1)
    rows = np.arange(len(at))
    c, d = at[rows, (r + 1) % 3], at[rows, (r + 2) % 3]  # faces (x, c, d)
    if len(np.unique(c)) != len(c):
        return None  # two faces leave x along one edge (non-manifold there)
    step = dict(zip(c.tolist(), d.tolist()))
    m = len(outs)
    own = np.empty(m, np.int64)  # the half-edge entering x that ends each piece
    for i, o in enumerate(outs):
        # across the edges x -> d until the half-edge d -> x holds no face beyond
        e, end = int(v[o]), None
        for _ in range(len(at)):
            dd = step.get(e)
            if dd is None:
                return None
            if dd not in step:
                end = dd
                break
            e = dd
        hit = np.flatnonzero(u[ins] == end)
        if len(hit) != 1:
            return None
        own[i] = ins[hit[0]]
    if len(np.unique(own)) != m:
        return None
    if m == 2:
        return np.array([[own[0], outs[1]], [own[1], outs[0]]], np.int64)
    # the pieces' order counter-clockwise about the mean normal of the faces at x: each
    # piece runs from the direction of its leaving half-edge to that of its entering one
    p = np.asarray(vertices, np.float64)
    nrm = np.cross(p[c] - p[x], p[d] - p[x]).sum(axis=0)
    size = np.linalg.norm(nrm)
    if size == 0:
        return None
    nrm /= size
    e1 = np.cross(nrm, [1.0, 0.0, 0.0] if abs(nrm[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(nrm, e1)

    def angle(y):
        w = p[y] - p[x]
        return np.arctan2(w @ e2, w @ e1)

    start, end = angle(v[outs]), angle(u[own])
    turn = np.mod(start[None, :] - end[:, None], 2 * np.pi)  # from piece i's end to j's start
    turn[np.arange(m), np.arange(m)] = np.inf
    nxt = np.argmin(turn, axis=1)
    if len(np.unique(nxt)) != m:
        return None
    return np.stack([own, outs[nxt]], axis=1).astype(np.int64)


def _unit_normals(a, b, c):
    """Unit normals (..., 3) of triangles a, b, c (zero for degenerate ones) and their
    areas (...)."""
    n = np.cross(b - a, c - a)
    s = np.linalg.norm(n, axis=-1)
    return n / np.maximum(s, 1e-300)[..., None], 0.5 * s


def continued_triangulation(points, normals):
    """Triangulate a closed loop by its own vertices so that the fill continues the
    faces along the loop: least sum, over the loop's half-edges, of the dihedral angle
    between the fill triangle on it and the face it bounds (x the half-edge's length; to
    1e-6 of the loop's length), then least area.

    Parameters
    ----------
    points : (n, 3) float64
        Loop vertices; ``points[j] -> points[j + 1]`` (and ``points[-1] -> points[0]``)
        are half-edges of faces of the surface.
    normals : (n, 3) float64
        Unit normal of the face holding half-edge ``j``.

    Returns
    -------
    (n - 2, 3) int64 or None
        Triangles as indices into ``points``, oriented to close the surface (each holds
        the reverse of the loop's half-edges); None when ``n < 3`` (no loop: the caller
        keeps its fan).
    """
    p = np.asarray(points, np.float64)
    n = len(p)
    if n < 3:
        return None
    length = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)
    tol = 1e-6 * max(float(length.sum()), 1e-300)
    cost = np.full((n, n), np.inf)
    area = np.full((n, n), np.inf)
    best = np.full((n, n), -1, np.int64)
    i1 = np.arange(n - 1)
    cost[i1, i1 + 1] = 0.0
    area[i1, i1 + 1] = 0.0

    def turn(t, j):  # dihedral angle x length at the loop's half-edge j
        cos = np.einsum("...k,...k->...", t, normals[j])
        return np.arccos(np.clip(cos, -1.0, 1.0)) * length[j]

    for d in range(2, n):
        i = np.arange(n - d)[:, None]           # (r, 1)
        k = i + d
        m = i + np.arange(1, d)[None, :]        # (r, d - 1)
        # triangle (k, m, i): holds m -> i, i -> k and k -> m
        t, a = _unit_normals(p[k], p[m], p[i])
        c = cost[i, m] + cost[m, k]
        first, last = m == i + 1, k == m + 1
        c[first] += turn(t[first], np.broadcast_to(i, m.shape)[first])
        c[last] += turn(t[last], m[last])
        if d == n - 1:  # the chord (0, n - 1) is the loop's half-edge n-1 -> 0
            c += turn(t, n - 1)
        s = area[i, m] + area[m, k] + a
        low = c.min(axis=1, keepdims=True)
        pick = np.argmin(np.where(c <= low + tol, s, np.inf), axis=1)
        r = np.arange(n - d)
        cost[r, r + d] = c[r, pick]
        area[r, r + d] = s[r, pick]
        best[r, r + d] = m[r, pick]
    out = np.empty((n - 2, 3), np.int64)
    stack, o = [(0, n - 1)], 0
    while stack:
        i, k = stack.pop()
        if k - i < 2:
            continue
        m = int(best[i, k])
        out[o] = (k, m, i)
        o += 1
        stack += [(i, m), (m, k)]
    return out


def loop_cost(n):
    """Cost of :func:`continued_triangulation` of loops of ``n`` half-edges (int or
    array), in units of its O(n^3) term (``n^3 + LOOP_WORK x n``; ``LOOP_BUDGET`` bounds
    its sum over a mesh)."""
    n = np.asarray(n, np.float64)
    return n ** 3 + LOOP_WORK * n


def loop_triangulations(vertices, edges, held, chain, chains, budget=None, faces=None):
    """:func:`continued_triangulation` of each of the chains ``chains`` of half-edges
    of at most ``MAX_LOOP`` half-edges that is one simple loop or, given ``faces``, falls
    into simple loops at the vertices it passes more than once (:func:`chain_loops`; each loop
    triangulated on its own), in the order of ``chains``, while the summed
    :func:`loop_cost` of the loops triangulated stays within ``budget`` (a chain that
    would exceed it is skipped; later, smaller ones may still fit).

    Parameters
    ----------
    vertices : (nv, 3) float64
    edges : (b, 2) int64
        Half-edges u -> v (unbalanced: on the boundary of the surface).
    held : (b, 3) int64
        The face holding each half-edge.
    chain : (b,) int64
        Chain of each half-edge (non-negative).
    chains : (j,) int64
        Chains to triangulate.
    budget : float, optional
        Bound on the summed :func:`loop_cost` (default ``LOOP_BUDGET``).
    faces : (m, 3) int64, optional
        The faces of the surface (those at the vertices a chain passes more than once are
        used); without them such chains are not triangulated.

    Returns
    -------
    tri : (t, 3) int64
        Triangles (vertex indices) closing the chains done.
    tri_chain : (t,) int64
        Chain of each triangle.
    done : (j,) bool
        Chains closed by ``tri`` (the others: not simple loops, too long, or beyond the
        budget).
    over : int
        Chains left to their fan by the budget alone.
    """
    pts = np.asarray(vertices, np.float64)
    chains = np.asarray(chains, np.int64)
    chain = np.asarray(chain, np.int64)
    done = np.zeros(len(chains), bool)
    tris, owner = [], []
    # the half-edges grouped by chain once (each group in increasing index order)
    order = np.argsort(chain, kind="stable")
    start = np.searchsorted(chain[order], np.arange(int(chain.max(initial=-1)) + 2))
    budget = LOOP_BUDGET if budget is None else float(budget)
    spent, over = 0.0, 0
    around = None if faces is None else _faces_at_repeats(edges, chain, chains, faces)
    for t, c in enumerate(chains):
        if c + 1 >= len(start):
            continue
        sel = order[start[c]:start[c + 1]]
        if len(sel) > MAX_LOOP:
            continue
        loops = chain_loops(edges[sel, 0], edges[sel, 1], around, pts)
        if loops is None:
            continue
        cost = float(sum(loop_cost(len(q)) for q, _ in loops))
        if spent + cost > budget:
            over += 1
            continue
        spent += cost
        fills = []
        for q, order_ in loops:
            f = held[sel[order_]]
            normals = _unit_normals(pts[f[:, 0]], pts[f[:, 1]], pts[f[:, 2]])[0]
            fill = continued_triangulation(pts[q], normals)
            if fill is None:
                break
            fills.append(q[fill])
        else:
            tris += fills
            owner += [np.full(len(x), c, np.int64) for x in fills]
            done[t] = True
    if not tris:
        return np.zeros((0, 3), np.int64), np.zeros(0, np.int64), done, over
    return np.concatenate(tris), np.concatenate(owner), done, over


def _faces_at_repeats(edges, chain, chains, faces):
    """The faces of ``faces`` (m, 3) at the vertices from which two or more half-edges
    of ``edges`` (b, 2) in ``chains`` start (where :func:`chain_loops` splits a chain),
    (k, 3) int64 (none: empty)."""
    u = edges[np.isin(chain, chains), 0]
    vals, count = np.unique(u, return_counts=True)
    rep = vals[count > 1]
    f = np.asarray(faces, np.int64)
    if not len(rep):
        return f[:0]
    return f[np.isin(f, rep).any(axis=1)]
