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

from .cleaning import _groups, _in_sorted, _ranges, graph_labels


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

    About 0.1 us per solid face on a smooth scan (one sort of each grid's keys, one of the
    candidate faces' edges; see :func:`_plane_groups` and :func:`_patches`).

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
    idx, sign, *grids = keys
    with np.errstate(over="ignore"):
        # the normal along the canonical one
        k0, k1 = (key * np.int64(2) + (sign > 0) for key in grids)
    grouped = _plane_groups(k0, k1)
    if grouped is None:
        return None
    at, grp = grouped
    idx = idx[at]
    found = _patches(faces, idx, len(vertices), grp)
    if found is None:
        return None
    sel, patch = found
    idx, grp = idx[sel], grp[sel]
    f = np.asarray(faces)
    st = _build(vertices, f, idx, grp, patch)
    # only patches whose box meets the box of another patch of their group can stack
    # np.ptp of the float64 vertices (min and max are exact in their own dtype)
    vt = np.ascontiguousarray(np.asarray(vertices).T)
    size = float((vt.max(axis=1).astype(np.float64) - vt.min(axis=1)).max()) or 1.0
    pad = 1e-6 * size
    g = st.patch_group
    deg = st.gptr[g + 1] - st.gptr[g]
    a = np.repeat(np.arange(len(g)), deg)
    b = _ranges(st.gptr[g], deg)
    # each pair once (a < b: the test is symmetric), column by column
    pair = a < b
    a, b = a[pair], b[pair]
    lo, hi = np.ascontiguousarray(st.lo.T), np.ascontiguousarray((st.hi + pad).T)
    meet = np.ones(len(a), bool)
    for j in range(3):
        meet &= lo[j].take(a) <= hi[j].take(b)
        meet &= lo[j].take(b) <= hi[j].take(a)
    over = np.zeros(len(g), bool)
    over[a[meet]] = True
    over[b[meet]] = True
    if not over.any():
        return None
    if over.all():
        return st
    return _kept(st, over)


def _kept(st: Stacked, over) -> Stacked:
    """The :class:`Stacked` of the patches ``over`` (p,) bool of ``st``: what
    :func:`_build` gives for their faces (the same order, numbering and values)."""
    size = np.diff(st.pptr)
    keep = np.repeat(over, size)  # per member
    pid = np.cumsum(over) - 1
    pgrp = st.patch_group[over]
    change = np.r_[True, pgrp[1:] != pgrp[:-1]]
    members = st.members[keep]
    face_patch = np.full(len(st.face_patch), -1, np.int64)
    face_patch[members] = np.repeat(pid[over], size[over])
    return Stacked(face_patch, (np.cumsum(change) - 1).astype(np.int64),
                   np.r_[np.flatnonzero(change), len(pgrp)].astype(np.int64),
                   np.r_[0, np.cumsum(size[over])].astype(np.int64), members,
                   st.lo[over], st.hi[over], st.v0[keep], st.e1[keep], st.e2[keep],
                   st.normal[keep])


def _sorted_pairs(hi, lo):
    """``(hi, lo)`` of non-negative int64 pairs sorted by ``hi``, then ``lo``: one plain
    sort of ``hi << b | lo`` where that fits in 63 bits (~10x faster than a stable
    argsort), else a lexsort."""
    if not len(hi):
        return hi, lo
    b = int(lo.max()).bit_length()
    if int(hi.max()).bit_length() + b <= 63:
        s = np.sort((hi << b) | lo)
        return s >> b, s & np.int64((1 << b) - 1)
    order = np.lexsort((lo, hi))
    return hi[order], lo[order]


def _plane_groups(k0, k1):
    """Faces in one plane on either grid: the connected components of the faces with
    equal keys on one grid or the other.

    Parameters
    ----------
    k0, k1 : (k,) int64
        Plane keys (with the orientation) of the faces on the two grids.

    Returns
    -------
    ``(at (n,) int64, grp (n,) int64)`` or None (every face in a plane of its own)
        The faces (positions in ``k0``) in groups of two or more, group by group, in
        order of position within a group, and their group: groups numbered 0.. in order
        of their first face.

    Notes
    -----
    One sort of ``k0`` makes its classes (equal keys); classes are joined where they share
    a ``k1`` key, found among one entry per class and run of ``k1`` within it (a plane one
    grid's rounding splits is rare: a few entries more than classes).
    """
    k = len(k0)
    if k < 2:
        return None
    # a smooth surface: every face in a plane of its own on both grids (a plain sort each)
    rep = []
    for x in (k0, k1):
        srt = np.sort(x)
        eq = srt[1:] == srt[:-1]
        rep.append(srt[1:][eq] if eq.any() else None)  # the repeated keys, sorted
    if rep[0] is None and rep[1] is None:
        return None
    # a face whose keys are unique on both grids is a group of its own; the others keep
    # every class and link they have, so the groups of the rest are those of all faces
    hold = np.zeros(k, bool)
    for x, r in zip((k0, k1), rep):
        if r is not None:
            hold |= _in_sorted(x, r)
    pos = np.flatnonzero(hold)
    if len(pos) == k:
        return _joined(k0, k1)
    found = _joined(k0[pos], k1[pos])
    return None if found is None else (pos[found[0]], found[1])


def _joined(k0, k1):
    """:func:`_plane_groups` of faces (two or more) without the gates."""
    k = len(k0)
    o, new = _groups(k0, stable=False)
    cs = np.cumsum(new) - 1  # class at each sorted position
    starts = np.flatnonzero(new)
    nc = len(starts)
    t = k1[o]
    run = new.copy()
    run[1:] |= t[1:] != t[:-1]
    ent = np.flatnonzero(run)
    ek, ec = t[ent], cs[ent]
    oe = np.argsort(ek)
    link = ek[oe[1:]] == ek[oe[:-1]]
    a, b = ec[oe[:-1]][link], ec[oe[1:]][link]
    cross = a != b
    size = np.diff(np.r_[starts, k])
    first = np.minimum.reduceat(o, starts)  # lowest position of each class
    if cross.any():
        a, b = a[cross], b[cross]
        comp = graph_labels(a, b, nc)
        ncomp = int(comp.max()) + 1
        csize = np.bincount(comp, weights=size, minlength=ncomp)
        cfirst = np.full(ncomp, k, np.int64)
        np.minimum.at(cfirst, comp, first)
    else:
        comp, csize, cfirst = np.arange(nc), size, first
    kc = np.flatnonzero(csize >= 2)
    if not len(kc):
        return None
    rank = np.full(len(csize), -1, np.int64)
    rank[kc[np.argsort(cfirst[kc])]] = np.arange(len(kc))
    gp = np.empty(k, np.int64)
    gp[o] = rank[comp[cs]]
    at = np.flatnonzero(gp >= 0)
    grp, at = _sorted_pairs(gp[at], at)
    return at, grp


def _patches(faces, idx, nv: int, grp):
    """The faces of the groups with two patches or more (faces of one group joined across
    an edge, either vertex order) and their patch.

    Parameters
    ----------
    faces : (nf, 3) int
    idx : (n,) int64
        The faces of the groups, group by group.
    nv : int
        Number of vertices.
    grp : (n,) int64
        Group of each of them (sorted).

    Returns
    -------
    ``(sel (s,) int64, patch (s,) int64)`` or None (no group with two patches)
        Positions in ``idx`` and patch labels (numbered in order of their first face).
    """
    n = len(idx)
    nv = np.int64(nv)
    # edges of one group used by two faces: consecutive in the order of (edge, face); the
    # code of edge (a, b) is min * nv + max, for each of the three edges of every face
    ft = np.ascontiguousarray(np.asarray(faces).T)
    c = [ft[k].take(idx) for k in range(3)]
    bits = max(n - 1, 1).bit_length()
    code = np.empty(3 * n, np.int64)
    for k in range(3):
        x, y = c[k], c[(k + 1) % 3]
        part = code[k * n:(k + 1) * n]
        np.minimum(x, y, out=part)
        part *= nv
        part += np.maximum(x, y)
    if (int(nv) ** 2 - 1).bit_length() + bits <= 63:
        # one plain sort of code << bits | face (an equal code differs below bit `bits`)
        code <<= bits
        owner = np.arange(n, dtype=np.int64)
        for k in range(3):
            code[k * n:(k + 1) * n] |= owner
        code.sort()
        eq = np.flatnonzero((code[1:] ^ code[:-1]) < (1 << bits))
        low = np.int64((1 << bits) - 1)
        i, j = code[eq] & low, code[eq + 1] & low
    else:
        es, oo = _sorted_pairs(code, np.tile(np.arange(n, dtype=np.int64), 3))
        eq = np.flatnonzero(es[1:] == es[:-1])
        i, j = oo[eq], oo[eq + 1]
    same = grp[i] == grp[j]
    patch = graph_labels(i[same], j[same], n)
    npatch = int(patch.max()) + 1
    # groups with two patches or more (a patch lies in one group)
    group_of = np.empty(npatch, np.int64)
    group_of[patch] = grp
    keep = np.flatnonzero(np.bincount(group_of)[grp] >= 2)
    if not len(keep):
        return None
    return keep, patch[keep]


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
        of the hit (at least 1); None when that is 1 for every crossing.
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
    if not len(q):
        return None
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
    if not found.any():
        return None
    out = np.ones(len(prim), np.int32)
    out[ci] = 1 + np.bincount(cr[found], minlength=len(ci))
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
