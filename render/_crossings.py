"""Ray crossings with embreex: the re-cast step shared by the tracer's loops
(:mod:`render._intervals`) and the winding-number judgement (:mod:`render._inside`).

A leaf module (numpy only), so that neither of those imports the other.
"""

from __future__ import annotations

import numpy as np


def _dot(a, d):
    """Row-wise dot products of (n, 3) ``a`` with (n, 3) or (1, 3) ``d`` (per column:
    much faster than einsum or broadcasting on rows of three)."""
    with np.errstate(over="ignore", invalid="ignore"):  # a may hold a miss's garbage
        if d.shape[0] == 1:
            return a[:, 0] * d[0, 0] + a[:, 1] * d[0, 1] + a[:, 2] * d[0, 2]
        return a[:, 0] * d[:, 0] + a[:, 1] * d[:, 1] + a[:, 2] * d[:, 2]


def _advance(org, dirs, dist):
    """``org += dirs * dist[:, None]`` in place, column by column (same float32 result,
    several times faster than broadcasting a (1, 3) or (n, 3) direction)."""
    if dirs.shape[0] == 1:
        for j in range(3):
            org[:, j] += dist * dirs[0, j]
    else:
        for j in range(3):
            org[:, j] += dirs[:, j] * dist


def collect_crossings(scene, org, dirs, step, max_hits):
    """Every crossing of a few rays, in order along each ray.

    Parameters
    ----------
    scene : embreex EmbreeScene
    org : (n, 3) float32
        Ray start points (parameter 0); not modified.
    dirs : (n, 3) or (1, 3) float32
        Unit directions.
    step : float
        Re-cast offset, world units.
    max_hits : int

    Returns
    -------
    ray : (m,) int64
        Ray of each crossing, non-decreasing.
    t : (m,) float64
        Parameter of the crossing along its ray.
    prim : (m,) int64
        Face crossed.
    enter : (m,) bool
        The face normal points against the ray.
    """
    n = len(org)
    shared = dirs.shape[0] == 1
    org = np.array(org, dtype=np.float32)
    live = np.arange(n)
    tb = np.zeros(n)
    lastp = None  # the face each live ray hit last (none before the first cast)
    step32 = np.float32(step)
    d = dirs  # the directions of the live rays
    out_r, out_t, out_p, out_e = [], [], [], []
    for _ in range(max_hits):
        res = scene.run(org, d, output=1)
        prim = res["primID"]
        hit = prim >= 0
        k = int(np.count_nonzero(hit))
        if not k:
            break
        tf, ng = res["tfar"], res["Ng"]
        if k < len(live):
            keep = np.flatnonzero(hit)
            live, org, tb = live[keep], np.take(org, keep, axis=0), tb[keep]
            if lastp is not None:
                lastp = lastp[keep]
            if not shared:
                d = np.take(d, keep, axis=0)
            prim, tf, ng = prim[keep], tf[keep], np.take(ng, keep, axis=0)
        prim = prim.astype(np.int64)
        enter = _dot(ng, d) < 0  # (the normals of hits only)
        t = tb + tf.astype(np.float64)
        dup = None if lastp is None else prim == lastp
        if dup is not None and dup.any():
            real = ~dup
            out_r.append(live[real])
            out_t.append(t[real])
            out_p.append(prim[real])
            out_e.append(enter[real])
            adv = tf + step32 + np.where(dup, np.float32(15 * step), np.float32(0))
        else:  # no face hit twice in a row: nothing to drop, no extra step
            out_r.append(live)
            out_t.append(t)
            out_p.append(prim)
            out_e.append(enter)
            adv = tf + step32
        _advance(org, d, adv)
        tb = tb + adv.astype(np.float64)
        lastp = prim
    if not out_r:
        return (np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, bool))
    ray, t, prim, enter = (np.concatenate(x) for x in (out_r, out_t, out_p, out_e))
    o = np.lexsort((t, ray))
    return ray[o], t[o], prim[o], enter[o]
