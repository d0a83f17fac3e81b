"""Stacked faces: coincident solid faces of the same orientation (private to
:mod:`render.raycast`).

Overlapping closed parts that share a face plane (the hulls of a convex decomposition
along a flat side of the object, each of them bounded by it) enter or leave material
through coincident faces of the same orientation, triangulated differently. Embree returns
only one of them and the re-cast starts past both, so a winding counter sees one entry
where there are two: after the thinner part's exit it is 0 while the ray is still inside
the other part, and when the exits are coincident as well no exit is clamped (the error
is silent: −7 % on a V-HACD box of 5 hulls). :func:`stacked_faces` finds the solid faces
in a plane (rounded as :func:`render._intervals.contact_faces` rounds it) whose faces of
one orientation form more than one patch (faces joined across edges within the plane);
:func:`coincident_count` counts, at a crossing of such a face, the patches with a face
through the crossing point within one re-cast step along the ray, and the counter moves by
that many.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from .cleaning import _ranges, directed_edges


@dataclass(frozen=True)
class Stacked:
    """The stacked faces of a mesh and what :func:`coincident_count` needs.

    Attributes
    ----------
    face_patch : (nf,) int64
        Patch of each face; -1 for faces that are not stacked.
    patch_group : (p,) int64
        Plane-and-orientation group of each patch.
    gptr : (g + 1,) int64
        CSR offsets of the groups' patches (patches are numbered group by group).
    pptr : (p + 1,) int64
        CSR offsets of the patches' faces in ``members``.
    members : (s,) int64
        The stacked faces, patch by patch.
    lo, hi : (p, 3) float64
        Bounding box of each patch.
    v0, e1, e2, normal : (s, 3) float64
        Corner, edge vectors and unit normal of each member.
    """

    face_patch: np.ndarray
    patch_group: np.ndarray
    gptr: np.ndarray
    pptr: np.ndarray
    members: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    v0: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    normal: np.ndarray


def stacked_faces(vertices, faces, keys) -> Optional[Stacked]:
    """Solid faces in a plane whose faces of their orientation form ≥ 2 patches that may
    overlap.

    Planes are rounded as in :func:`render._intervals.contact_faces`; faces in one plane
    on either of its two grids are in one group. Only patches whose bounding box meets
    that of another patch of the group are kept. Separate flat regions of closed surfaces
    in one plane whose boxes meet (two parts standing on one floor, side by side) are
    stacked too: the count finds one patch there and the crossing counts as before.

    Parameters
    ----------
    vertices : (nv, 3) float
    faces : (nf, 3) int
    keys : tuple or None
        :func:`render._intervals.plane_keys` of the solid faces.

    Returns
    -------
    Stacked or None (no stacked face)
    """
    if keys is None:
        return None
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components


    idx, sign, *grids = keys
    # faces in one plane with one orientation on either grid (a plane one grid's rounding
    # splits is whole on the other): pairs of neighbours in the order of each grid's keys
    ii, jj = [], []
    for key in grids:
        with np.errstate(over="ignore"):
            key = key * np.int64(2) + (sign > 0)  # the normal along the canonical one
        if not (np.diff(np.sort(key)) == 0).any():
            continue  # every face in a plane of its own (a smooth surface)
        order = np.argsort(key, kind="stable")
        same = key[order[1:]] == key[order[:-1]]
        ii.append(order[:-1][same])
        jj.append(order[1:][same])
    if not ii:
        return None
    i, j = np.concatenate(ii), np.concatenate(jj)
    mark = np.zeros(len(idx), bool)
    mark[i] = True
    mark[j] = True
    nodes = np.flatnonzero(mark)
    m = len(nodes)
    pos = np.cumsum(mark) - 1  # face -> node
    li, lj = pos[i], pos[j]
    _, lab = connected_components(coo_matrix((np.ones(len(li)), (li, lj)), shape=(m, m)),
                                  directed=False)
    order = np.argsort(lab, kind="stable")
    idx, grp = idx[nodes[order]], lab[order].astype(np.int64)
    # patches: faces of one group joined across an edge (either vertex order)
    f = np.asarray(faces, dtype=np.int64)
    fm = f[idx]
    a, b = directed_edges(fm)
    nv = np.int64(len(vertices))
    edge = np.minimum(a, b) * nv + np.maximum(a, b)
    owner = np.repeat(np.arange(len(idx)), 3)
    eo = np.argsort(edge, kind="stable")
    es, oo = edge[eo], owner[eo]
    same = (es[1:] == es[:-1]) & (grp[oo[1:]] == grp[oo[:-1]])
    i, j = oo[:-1][same], oo[1:][same]
    n = len(idx)
    _, patch = connected_components(coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)),
                                    directed=False)
    patch = patch.astype(np.int64)
    # groups with two patches or more (grp is sorted: a patch lies in one group)
    ps = np.sort(patch + grp * n)  # grp * n + patch: patches in group order
    distinct = np.ones(n, bool)
    distinct[1:] = ps[1:] != ps[:-1]
    per_group = np.bincount(ps[distinct] // n, minlength=int(grp[-1]) + 1)
    keep = per_group[grp] >= 2
    if not keep.any():
        return None
    idx, grp, patch = idx[keep], grp[keep], patch[keep]
    st = _build(vertices, f, idx, grp, patch)
    # only patches whose box meets the box of another patch of their group can stack
    size = float(np.ptp(np.asarray(vertices, dtype=np.float64), axis=0).max()) or 1.0
    pad = 1e-6 * size
    g = st.patch_group
    deg = st.gptr[g + 1] - st.gptr[g]
    a = np.repeat(np.arange(len(g)), deg)
    b = _ranges(st.gptr[g], deg)
    meet = (a != b) & (st.lo[a] <= st.hi[b] + pad).all(axis=1) & \
        (st.lo[b] <= st.hi[a] + pad).all(axis=1)
    over = np.zeros(len(g), bool)
    over[a[meet]] = True
    if not over.any():
        return None
    if over.all():
        return st
    keep = over[st.face_patch[idx]]
    return _build(vertices, f, idx[keep], grp[keep], patch[keep])


def _build(vertices, f, idx, grp, patch) -> Stacked:
    """The :class:`Stacked` of faces ``idx`` of ``f`` in groups ``grp`` and patches
    ``patch`` (labels, any order)."""
    # patches numbered group by group, members patch by patch
    order = np.lexsort((patch, grp))
    idx, grp, patch = idx[order], grp[order], patch[order]
    newp = np.r_[True, (patch[1:] != patch[:-1]) | (grp[1:] != grp[:-1])]
    pid = np.cumsum(newp) - 1
    starts = np.flatnonzero(newp)
    pptr = np.r_[starts, len(idx)].astype(np.int64)
    pgrp = grp[starts]
    pgrp = np.cumsum(np.r_[True, pgrp[1:] != pgrp[:-1]]) - 1
    gptr = np.r_[np.flatnonzero(np.r_[True, pgrp[1:] != pgrp[:-1]]), len(pgrp)].astype(np.int64)
    face_patch = np.full(len(f), -1, np.int64)
    face_patch[idx] = pid
    c = np.asarray(vertices, dtype=np.float64)[f[idx]]
    lo = np.minimum.reduceat(c.min(axis=1), starts, axis=0)
    hi = np.maximum.reduceat(c.max(axis=1), starts, axis=0)
    e1, e2 = c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]
    nrm = np.cross(e1, e2)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return Stacked(face_patch, pgrp.astype(np.int64), gptr, pptr, idx, lo, hi, c[:, 0], e1,
                   e2, nrm)


def coincident_count(st: Stacked, prim, org, dirs, tf, step: float,
                     tol: float = 1e-6) -> Optional[np.ndarray]:
    """How many coincident faces of the same orientation each crossing stands for.

    Parameters
    ----------
    st : Stacked
    prim : (k,) int
        The faces hit.
    org : (k, 3) float32
        Where the casts started.
    dirs : (k, 3) or (1, 3) float32
        Unit directions.
    tf : (k,) float32
        Distances of the hits from ``org``.
    step : float
        The re-cast step: faces crossed within it of the hit were skipped with it.
    tol : float
        Barycentric tolerance of the point-in-triangle test.

    Returns
    -------
    (k,) int32 or None
        The number of patches of the hit face's group with a face crossed within ``step``
        of the hit (at least 1); None when no crossing is of a stacked face.
    """
    ph = st.face_patch[prim]
    ci = np.flatnonzero(ph >= 0)
    if not len(ci):
        return None

    ph = ph[ci]
    d = np.asarray(dirs, dtype=np.float64)
    d = d[np.zeros(len(ci), np.int64)] if len(d) == 1 else d[ci]
    p = np.asarray(org, dtype=np.float64)[ci] + d * np.asarray(tf, np.float64)[ci, None]
    # the other patches of the hit face's group whose box holds the point
    g = st.patch_group[ph]
    deg = st.gptr[g + 1] - st.gptr[g]
    cr = np.repeat(np.arange(len(ci)), deg)
    q = _ranges(st.gptr[g], deg)
    pad = 2.0 * step
    near = (q != ph[cr]) & (p[cr] >= st.lo[q] - pad).all(axis=1) & \
        (p[cr] <= st.hi[q] + pad).all(axis=1)
    cr, q = cr[near], q[near]
    out = np.ones(len(prim), np.int32)
    if not len(q):
        return out
    # their faces: (crossing, face) pairs, in blocks of at most _PAIRS
    size = st.pptr[q + 1] - st.pptr[q]
    found = np.zeros(len(q), bool)
    ends = np.cumsum(size)
    a = 0
    while a < len(q):
        b = max(int(np.searchsorted(ends, ends[a] - size[a] + _PAIRS, side="right")), a + 1)
        sel = np.arange(a, b)
        pair = np.repeat(sel, size[sel])
        m = _ranges(st.pptr[q[sel]], size[sel])
        hit = _crosses(st, m, p[cr[pair]], d[cr[pair]], step, tol)
        found[np.unique(pair[hit])] = True
        a = b
    k = 1 + np.bincount(cr[found], minlength=len(ci))
    out[ci] = k
    return out


_PAIRS = 1 << 20  # (crossing, face) pairs tested at once by :func:`coincident_count`


def _crosses(st: Stacked, m, pp, dp, step, tol) -> np.ndarray:
    """Whether the lines through ``pp`` (k, 3) along ``dp`` (k, 3) cross members ``m``
    (k,) within ``step`` of ``pp`` (barycentric tolerance ``tol``)."""
    nrm = st.normal[m]
    den = np.einsum("ij,ij->i", nrm, dp)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.einsum("ij,ij->i", nrm, st.v0[m] - pp) / den
    q = pp + t[:, None] * dp - st.v0[m]
    e1, e2 = st.e1[m], st.e2[m]
    d11 = np.einsum("ij,ij->i", e1, e1)
    d12 = np.einsum("ij,ij->i", e1, e2)
    d22 = np.einsum("ij,ij->i", e2, e2)
    q1, q2 = np.einsum("ij,ij->i", q, e1), np.einsum("ij,ij->i", q, e2)
    det = d11 * d22 - d12 * d12
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (d22 * q1 - d12 * q2) / det
        v = (d11 * q2 - d12 * q1) / det
    return (np.abs(t) <= step) & (u >= -tol) & (v >= -tol) & (u + v <= 1 + tol)
