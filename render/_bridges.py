"""Rims of different open bodies bridged by strips (private to :mod:`render._prepare`).

A thick wall modelled with thickness and open along its rims (a tube open at both ends:
an outer and an inner wall, two open bodies) leaves flat boundary loops that pair up across
bodies: coplanar, nested, opposite. :func:`rim_bridges` zips each such pair with a strip
where the winding number of the open bodies (:class:`render._inside.WindingField`) calls the
wall below the strip material and the hollow below the inner loop empty; the walls and
their strips then form closed solids (``winding_filled_bodies``). Moved out of
:mod:`render._inside`, whose judgement it uses, unchanged.
"""

from __future__ import annotations

import numpy as np

from ._holefill import loop_order
from ._inside import FLAT_RIM, W_OUT, WindingField, chain_planes, unbalanced_edges


BRIDGE_CLEAR = 0.75  # share of a strip's samples where w of the open bodies must agree
MAX_RIMS = 64        # flat boundary loops considered for bridging per model


def rim_bridges(vertices, faces, body, field, seed: int = 0):
    """Strips bridging the rims of different open bodies that together bound a wall open
    along flat rims (a thick-walled tube with both rim annuli missing: an outer and an
    inner open cylinder, two bodies whose fans alone would coincide).

    Two boundary loops pair up when they are flat (to ``FLAT_RIM`` x their mean radius),
    in one plane, of opposite orientation (their fans face opposite ways), of different
    bodies and nested (the strip triangulated between them, :func:`_zipper`, turns one
    way). The strip is kept only where the winding number of the open bodies says so,
    whatever their shapes: at points below the strip (into the wall, 2 to 50 % of the
    outer body's size away from the rim plane) that the bridged surface calls material,
    ``w > 1/2`` (the open bodies' own winding number calls them inside) for at least
    ``BRIDGE_CLEAR`` of them, and at as many points below the inner loop's fan (the
    hollow) that it calls outside, ``|w| < W_OUT`` for as many. In a tube's wall ``w`` is
    about 1 minus the solid angle of the two missing annuli (0.6-0.95 for the tubes of
    the corpus); two nested open cylinders far apart, whose gap is not a wall in intent,
    leave ``w`` at 0.15-0.3 in the gap: they stay shells. A body is bridged only when
    every one of its boundary loops is, so that it and its partners become closed.

    Parameters
    ----------
    vertices : (nv, 3) float64
    faces : (nf, 3) int64
        The faces of ``field``.
    body : (nf,) int64
    field : CappedWinding
        Winding number of the open bodies judged together.
    seed : int

    Returns
    -------
    strip_faces : (t, 3) int64
    strip_body : (t,) int64
        The outer loop's body.
    bridged : (m,) int64
        Bodies closed by the strips, sorted.
    """
    none = (np.zeros((0, 3), np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64))
    e = field.cap_edges
    if field.chains is None or len(e) < 6:
        return none
    pts = np.asarray(vertices, np.float64)
    ci = field.chains[0]
    nc = int(ci.max()) + 1
    vbody = np.full(len(pts), -1, np.int64)
    vbody[faces.reshape(-1)] = np.repeat(body, 3)
    eb = vbody[e[:, 0]]
    lo_b = np.full(nc, np.iinfo(np.int64).max)
    hi_b = np.full(nc, -1)
    np.minimum.at(lo_b, ci, eb)
    np.maximum.at(hi_b, ci, eb)
    cb = np.where(lo_b == hi_b, hi_b, -1)  # the body of each chain (-1: several)
    if len(np.unique(cb[cb >= 0])) < 2:
        return none
    cnt, centre, n, radius, off = chain_planes(pts, e, ci, nc)
    rim = np.flatnonzero((cb >= 0) & (cnt >= 3) & (off <= FLAT_RIM * radius))
    if len(rim) < 2 or len(rim) > MAX_RIMS:
        return none
    # pairs (outer i, inner j): opposite normals, one plane, different bodies, j smaller
    ni, cr, rr = n[rim], centre[rim], radius[rim]
    anti = (ni @ ni.T) <= -(1.0 - 1e-3)
    plane = np.abs(np.einsum("jk,ik->ij", cr, ni) - np.einsum("ik,ik->i", cr, ni)[:, None])
    ok = anti & (plane <= FLAT_RIM * rr[:, None]) & (cb[rim][:, None] != cb[rim][None, :]) \
        & (rr[:, None] > rr[None, :])
    pairs = []
    for jj in np.flatnonzero(ok.any(axis=0)):
        cand = np.flatnonzero(ok[:, jj])
        pairs.append((int(rim[cand[np.argmin(rr[cand])]]), int(rim[jj])))
    outer_use = np.bincount([p[0] for p in pairs], minlength=nc) if pairs else None
    pairs = [p for p in pairs if outer_use[p[0]] == 1]
    strips = {}
    for i, j in pairs:
        tri = _zipper(pts, _loop(e[ci == i]), _loop(e[ci == j]), n[i])
        if tri is not None:
            strips[(i, j)] = tri
    # a body is bridged when all its chains are, with partners that are too
    strips = _complete(strips, cb)
    if not strips:
        return none
    keys = list(strips)
    keep = _bridge_clear(field, pts, keys, strips, centre, n, cb, vbody, faces, body,
                         np.random.default_rng(seed))
    strips = {p: strips[p] for p, k in zip(keys, keep) if k}
    strips = _complete(strips, cb)
    if not strips:
        return none
    sf = np.concatenate(list(strips.values()))
    sb = np.concatenate([np.full(len(t), cb[i]) for (i, _), t in strips.items()])
    bridged = np.unique(np.concatenate([[cb[i], cb[j]] for i, j in strips]))
    # the bridged bodies and their strips must be closed
    mine = np.concatenate([faces[np.isin(body, bridged)], sf])
    if len(unbalanced_edges(mine, len(pts))):
        return none
    return sf, sb, bridged


def _complete(strips, cb):
    """The pairs of ``strips`` ({(outer chain, inner chain): triangles}) left once every
    pair touching a body with an unbridged chain (``cb``: body of each chain) is dropped,
    repeatedly."""
    strips = dict(strips)
    while strips:
        used = np.zeros(len(cb), bool)
        for i, j in strips:
            used[[i, j]] = True
        bad = np.unique(cb[~used & np.isin(cb, cb[used])])
        drop = [p for p in strips if cb[p[0]] in bad or cb[p[1]] in bad]
        if not drop:
            break
        for p in drop:
            del strips[p]
    return strips


def _loop(edges):
    """Vertex ids of a simple cycle of half-edges u -> v (b, 2), in order from its lowest
    vertex (:func:`render._holefill.loop_order`, rolled); None when the half-edges do not
    form one simple cycle of three or more."""
    loop = loop_order(edges[:, 0], edges[:, 1])
    if loop is None:
        return None
    q = loop[0]
    return np.roll(q, -int(np.argmin(q)))


def _zipper(pts, outer, inner, normal):
    """Triangles (t, 3) of the strip between the plane loops ``outer`` and ``inner``
    (vertex ids in cycle order), merged by angle about the inner loop's centroid and
    oriented along ``normal`` (the outer loop's fan normal); None when a loop is missing,
    not star-shaped about that point, or the strip does not turn one way."""
    if outer is None or inner is None:
        return None
    c = pts[inner].mean(axis=0)
    ref = np.eye(3)[int(np.argmin(np.abs(normal)))]
    ax = np.cross(normal, ref)
    ax /= np.linalg.norm(ax)
    ay = np.cross(normal, ax)

    def angles(loop):
        t = np.unwrap(np.arctan2((pts[loop] - c) @ ay, (pts[loop] - c) @ ax))
        if t[-1] < t[0]:  # the loop in the sense of increasing angle
            loop = loop[::-1]
            t = np.unwrap(np.arctan2((pts[loop] - c) @ ay, (pts[loop] - c) @ ax))
        # star-shaped about c: the angle increases along the loop, once round
        if (np.diff(t) <= 0).any() or t[-1] - t[0] >= 2 * np.pi:
            return None, None
        return loop, t

    outer, to = angles(outer)
    inner, ti = angles(inner)
    if outer is None or inner is None:
        return None
    # the inner loop from the vertex nearest the outer's first in angle
    k0 = int(np.argmin(np.abs(np.angle(np.exp(1j * (ti - to[0]))))))
    inner, ti = np.roll(inner, -k0), np.roll(ti, -k0)
    ti = np.where(np.arange(len(ti)) >= len(ti) - k0, ti + 2 * np.pi, ti) if k0 else ti
    ti = ti + 2 * np.pi * np.round((to[0] - ti[0]) / (2 * np.pi))
    m, k = len(outer), len(inner)
    oa = np.append(to, to[0] + 2 * np.pi)[1:]
    ia = np.append(ti, ti[0] + 2 * np.pi)[1:]
    ev = np.concatenate([oa, ia])
    tag = np.concatenate([np.zeros(m, bool), np.ones(k, bool)])
    o = np.argsort(ev, kind="stable")
    tag = tag[o]
    i = np.concatenate([[0], np.cumsum(~tag)[:-1]])  # outer vertices passed before
    j = np.concatenate([[0], np.cumsum(tag)[:-1]])
    O = np.append(outer, outer[0])
    I = np.append(inner, inner[0])
    tri = np.where(tag[:, None], np.stack([O[i], I[np.minimum(j + 1, k)], I[j]], axis=1),
                   np.stack([O[i], O[np.minimum(i + 1, m)], I[j]], axis=1))
    a, b, cc = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    s = np.cross(b - a, cc - a) @ normal
    if (s > 0).all():
        return tri
    if (s < 0).all():
        return tri[:, ::-1]
    return None


def _bridge_clear(field, pts, keys, strips, centre, n, cb, vbody, faces, body, rng,
                  n_samples: int = 64):
    """Per pair of :func:`rim_bridges`: whether ``field`` is clear where the strips make
    material (below the strip) and where they leave none (below the inner loop's fan)."""
    allt = np.concatenate([strips[p] for p in keys])
    wst = WindingField(pts[allt.reshape(-1)], np.arange(3 * len(allt)).reshape(-1, 3))
    qs, own, kind = [], [], []
    for q, (i, j) in enumerate(keys):
        vo = np.unique(faces[body == cb[i]])
        size = float(np.linalg.norm(np.ptp(pts[vo], axis=0)))
        t = strips[(i, j)]
        a, b, c = pts[t[:, 0]], pts[t[:, 1]], pts[t[:, 2]]
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        pick = rng.choice(len(t), n_samples, p=area / area.sum())
        r = rng.random((n_samples, 2))
        flip = r.sum(axis=1) > 1
        r[flip] = 1 - r[flip]
        ps = a[pick] + r[:, :1] * (b - a)[pick] + r[:, 1:] * (c - a)[pick]
        # the hollow: points of the inner loop's disk (its centroid towards its vertices)
        sv = np.unique(t)
        vi = pts[rng.choice(sv[vbody[sv] == cb[j]], n_samples)]
        ph = centre[j] + rng.random((n_samples, 1)) * (vi - centre[j])
        depth = size * rng.uniform(0.02, 0.5, (2 * n_samples, 1))
        qs.append(np.vstack([ps, ph]) - depth * n[i])
        own.append(np.full(2 * n_samples, q))
        kind.append(np.repeat([0, 1], n_samples))
    qs, own, kind = np.vstack(qs), np.concatenate(own), np.concatenate(kind)
    w = field(qs)
    wc = w + wst(qs)
    P = len(keys)
    wall = (kind == 0) & (wc > 0.5)
    hollow = (kind == 1) & (wc < 0.5)
    nw = np.bincount(own, weights=wall, minlength=P)
    nh = np.bincount(own, weights=hollow, minlength=P)
    cw = np.bincount(own, weights=wall & (w > 0.5), minlength=P)
    ch = np.bincount(own, weights=hollow & (np.abs(w) < W_OUT), minlength=P)
    need = n_samples // 8
    return (nw >= need) & (nh >= need) & (cw >= BRIDGE_CLEAR * np.maximum(nw, 1)) & \
        (ch >= BRIDGE_CLEAR * np.maximum(nh, 1))
