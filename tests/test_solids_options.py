"""Options of the built-in solids: the hollow kinds' wall range (``walls``) and pale colours
(``pale``), on :func:`make_solid` and on the ``solids`` source."""

import math

import numpy as np
import pytest

from thickgen.solids import (WALL_PRESETS, WALLS, make_solid, pale_color, random_pose,
                             resolve_walls)
from thickgen.sources import open_source

HOLLOW = ("tube", "cup", "bowl", "shell")


def _volume(kind, p):
    """Closed-form volume from the parameters alone (independent of the library)."""
    R, t = p["radius"], p["thickness"]
    Ri = R - t
    if kind == "tube":
        return math.pi * (R * R - Ri * Ri) * p["height"]
    if kind == "cup":
        return math.pi * R * R * p["height"] - math.pi * Ri * Ri * (p["height"] - p["bottom"])
    if kind == "bowl":
        return 2.0 / 3.0 * math.pi * (R ** 3 - Ri ** 3)
    return 4.0 / 3.0 * math.pi * (R ** 3 - Ri ** 3)


@pytest.mark.parametrize("kind", HOLLOW)
def test_thin_walls_range_same_other_params_and_true_volumes(kind):
    lo, hi = WALL_PRESETS["thin"]
    assert (lo, hi) == (0.02, 0.1)
    for seed in range(6):
        default = make_solid(kind, np.random.default_rng(seed))
        thin = make_solid(kind, np.random.default_rng(seed), walls="thin")
        dlo, dhi = WALLS[kind]
        assert dlo <= default.params["thickness"] / default.params["radius"] <= dhi
        assert lo <= thin.params["thickness"] / thin.params["radius"] <= hi
        # the same draws: only the wall changes, by the ratio of the two ranges' positions
        u_d = (default.params["thickness"] / default.params["radius"] - dlo) / (dhi - dlo)
        u_t = (thin.params["thickness"] / thin.params["radius"] - lo) / (hi - lo)
        assert u_t == pytest.approx(u_d, abs=1e-12)
        assert {k: v for k, v in thin.params.items() if k != "thickness"} == \
            {k: v for k, v in default.params.items() if k != "thickness"}
        # closed-form volume, and the watertight mesh agrees with it
        assert thin.volume == pytest.approx(_volume(kind, thin.params), rel=1e-12)
        assert thin.mesh.is_watertight and thin.mesh.is_winding_consistent
        assert abs(thin.mesh.volume / thin.volume - 1) < 1e-3
    # an explicit range, and an explicit thickness still wins over it
    s = make_solid(kind, np.random.default_rng(0), walls=(0.05, 0.05))
    assert s.params["thickness"] == pytest.approx(0.05 * s.params["radius"])
    s = make_solid(kind, np.random.default_rng(0), walls="thin", radius=0.4, thickness=0.2)
    assert s.params["thickness"] == 0.2


@pytest.mark.parametrize("kind", ("cup", "bowl"))
def test_thin_wall_thickness_integrates_to_volume(kind):
    """Volume identity on a thin-walled solid: the integral of the closed-form thickness
    over an orthographic image plane is the closed-form volume."""
    rng = np.random.default_rng(5)
    s = make_solid(kind, rng, walls=(0.03, 0.03))
    pose = random_pose(rng)
    r = float(np.linalg.norm(s.half_extents)) * 1.01
    d = np.array([0.3, -0.9, 0.2])
    d /= np.linalg.norm(d)
    u = np.cross(d, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    n = 700
    g = (np.arange(n) + 0.5) / n * 2 * r - r
    a, b = np.meshgrid(g, g)
    o = a.reshape(-1, 1) * u + b.reshape(-1, 1) * v - 3 * r * d
    vol = s.thickness(o, d, transform=pose).sum() * (2 * r / n) ** 2
    assert vol == pytest.approx(_volume(kind, s.params), rel=3e-3)


def test_bad_walls_are_rejected():
    assert resolve_walls(None) is None
    for bad in ("paper", (0.2, 0.1), (0.0, 0.1), (0.5, 1.0), (0.1,), "0.1", 3):
        with pytest.raises(ValueError, match="walls"):
            make_solid("cup", 0, walls=bad)
    with pytest.raises(ValueError, match="walls"):
        open_source("solids:3", walls=[0.3, 0.2])
    with pytest.raises(ValueError, match="pale"):
        open_source("solids:3", pale=1.5)
    with pytest.raises(ValueError, match="pale"):
        open_source("solids:3", pale="some")


def test_pale_color_is_pale():
    rng = np.random.default_rng(0)
    cols = np.array([pale_color(rng) for _ in range(500)])
    assert cols.dtype == np.uint8 and np.all(cols[:, 3] == 255)
    rgb = cols[:, :3].astype(float) / 255
    # HSV: value 0.85-1, saturation <= 0.15
    assert np.all(rgb.max(1) >= 0.85 - 1e-9)
    assert np.all((rgb.max(1) - rgb.min(1)) / rgb.max(1) <= 0.15 + 0.01)
    assert np.all(cols[:, :3].mean(1) > 190)


def test_source_pale_share_keeps_shapes_and_other_colours():
    n = 60
    base = open_source("solids:60", seed=2)
    pale = open_source("solids:60", seed=2, pale=0.5)
    recs = list(base.records())
    assert len(recs) == n
    n_pale = 0
    for rec in recs:
        a, b = base.load(rec.id), pale.load(rec.id)
        sa, sb = a.stats["solid"], b.stats["solid"]
        assert sa["params"] == sb["params"] and sa["volume_original"] == sb["volume_original"]
        assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
        ca, cb = _colour(a), _colour(b)
        if np.array_equal(ca, cb):
            continue
        n_pale += 1
        assert cb.mean() > 190 and (cb.max() - cb.min()) <= 0.16 * cb.max()
    # binomial(60, 0.5): 30 +- 3.9; the base set has 1 pale solid at most by chance
    assert 18 <= n_pale <= 42


def _colour(loaded):
    """Mean vertex / texture colour of the first rendered part (RGB, float)."""
    part = loaded.render_meshes[0]
    vis = part.visual
    if getattr(vis, "kind", None) == "texture":
        img = np.asarray(vis.material.baseColorTexture.convert("RGB"), dtype=float)
        return img.reshape(-1, 3).mean(0)
    return np.asarray(vis.vertex_colors, dtype=float)[:, :3].mean(0)


def test_source_walls_and_weighted_kinds():
    kinds = ["cup", "cup", "bowl"]
    src = open_source("solids:9", kinds=kinds, walls="thin")
    recs = list(src.records())
    assert [r.category for r in recs].count("cup") == 6
    for rec in recs:
        st = src.load(rec.id).stats["solid"]
        p = st["params"]
        assert 0.02 <= p["thickness"] / p["radius"] <= 0.1
        assert st["volume_original"] == pytest.approx(_volume(st["kind"], p), rel=1e-12)
