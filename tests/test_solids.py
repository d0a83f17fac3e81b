"""Built-in solids: closed meshes, closed-form volumes and thickness, Embree agreement."""

import math

import numpy as np
import pytest

from render.camera import Camera, look_at
from thickgen.solids import (KINDS, MIN_COS, PARAMS, RESOLUTIONS, Solid, make_solid,
                             random_pose, random_solid)

# ---------------------------------------------------------------------------- fixtures

_FINE = {}


def fine_solid(kind):
    """One solid per kind at the 'fine' (validation) tessellation, built once."""
    if kind not in _FINE:
        _FINE[kind] = make_solid(kind, np.random.default_rng(100 + KINDS.index(kind)),
                                 resolution="fine")
    return _FINE[kind]


def _rays(o, d):
    return np.atleast_2d(np.asarray(o, float)), np.atleast_2d(np.asarray(d, float))


def _ortho_grid(solid, pose, n, direction):
    """Parallel rays along ``direction`` covering the posed solid's bounding sphere."""
    radius = float(np.linalg.norm(solid.half_extents)) * 1.01
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    helper = np.eye(3)[np.argmin(np.abs(d))]
    u = np.cross(d, helper)
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    g = (np.arange(n) + 0.5) / n * 2 * radius - radius
    a, b = np.meshgrid(g, g)
    o = pose[:3, 3] + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v - 3 * radius * d
    return o, np.broadcast_to(d, o.shape).copy(), (2 * radius / n) ** 2


# ---------------------------------------------------------------------------- meshes


@pytest.mark.parametrize("kind", KINDS)
def test_mesh_closed_oriented_centred(kind):
    for seed in range(3):
        s = make_solid(kind, np.random.default_rng(seed))
        m = s.mesh
        assert isinstance(s, Solid) and s.kind == kind and s.closed
        assert m.is_watertight, (kind, seed)
        assert m.is_winding_consistent, (kind, seed)
        assert m.volume > 0 and s.volume > 0  # outward normals
        # the shell is two nested closed surfaces, everything else one body
        assert len(m.split(only_watertight=False)) == (2 if kind == "shell" else 1)
        # bounding box centred, within the analytic box plus the tessellation deviation
        lo, hi = m.bounds
        assert np.allclose((lo + hi) / 2, 0, atol=1e-9 + 2 * s.deviation)
        assert np.all(np.abs(m.bounds) <= s.half_extents + 2 * s.deviation + 1e-12)
        assert np.all(hi >= s.half_extents - 2 * s.deviation - 1e-12)
        assert set(s.params) == set(PARAMS[kind])


@pytest.mark.parametrize("kind", KINDS)
def test_mesh_volume_matches_formula(kind):
    for s in (make_solid(kind, np.random.default_rng(7)), fine_solid(kind)):
        # the mesh lies within `deviation` of the surface, so the volumes differ by at most
        # area * deviation; straddling makes the actual gap much smaller
        tol = s.mesh.area * s.deviation + 1e-12
        assert abs(s.mesh.volume - s.volume) <= tol, (kind, s.resolution)
        assert abs(s.mesh.volume / s.volume - 1) < (1e-3 if s.resolution < 200 else 5e-5)


def test_face_counts_of_the_resolutions():
    rng = np.random.default_rng(3)
    data = [len(make_solid(k, rng).mesh.faces) for k in KINDS if k != "box"]
    assert max(data) <= 25000 and min(data) >= 1000
    assert make_solid("sphere", rng, resolution=RESOLUTIONS["fine"]).resolution == 512
    assert len(make_solid("sphere", rng, resolution=16).mesh.faces) < 1000


def test_same_seed_same_solid():
    for kind in KINDS:
        a = make_solid(kind, np.random.default_rng(42))
        b = make_solid(kind, np.random.default_rng(42))
        c = make_solid(kind, np.random.default_rng(43))
        assert a.params == b.params and a.params != c.params
        assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
        assert np.array_equal(a.mesh.faces, b.mesh.faces)
        assert np.array_equal(a.color, b.color) and a.texture == b.texture
        if a.texture != "plain":
            assert np.array_equal(a.mesh.visual.uv, b.mesh.visual.uv)
            ia = np.asarray(a.mesh.visual.material.baseColorTexture)
            ib = np.asarray(b.mesh.visual.material.baseColorTexture)
            assert np.array_equal(ia, ib)
    ra = random_solid(np.random.default_rng(5))
    rb = random_solid(np.random.default_rng(5))
    assert ra.kind == rb.kind and np.array_equal(ra.mesh.vertices, rb.mesh.vertices)


def test_random_solid_and_textures():
    rng = np.random.default_rng(0)
    kinds = {random_solid(rng, kinds=("cup", "torus")).kind for _ in range(12)}
    assert kinds == {"cup", "torus"}
    for texture in ("plain", "checker", "stripes"):
        s = make_solid("cup", rng, texture=texture, color=(200, 10, 10))
        assert s.texture == texture and s.color.tolist() == [200, 10, 10, 255]
        assert s.mesh.is_watertight  # planar UVs: no seam splits a vertex
        if texture == "plain":
            assert np.all(s.mesh.visual.vertex_colors == [200, 10, 10, 255])
        else:
            uv = s.mesh.visual.uv
            assert uv.shape == (len(s.mesh.vertices), 2)
            assert uv.min() >= 0 and uv.max() <= 1
            img = np.asarray(s.mesh.visual.material.baseColorTexture)
            assert img.ndim == 3 and len(np.unique(img.reshape(-1, 3), axis=0)) == 2
    given = make_solid("torus", rng, major_radius=0.4, minor_radius=0.1)
    assert given.params == {"major_radius": 0.4, "minor_radius": 0.1}
    assert given.volume == pytest.approx(2 * math.pi ** 2 * 0.4 * 0.01)


def test_bad_input_is_rejected():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="unknown solid kind"):
        make_solid("pyramid", rng)
    with pytest.raises(ValueError, match="unknown parameter"):
        make_solid("sphere", rng, height=1.0)
    with pytest.raises(ValueError, match="thickness"):
        make_solid("cup", rng, radius=0.2, thickness=0.3)
    with pytest.raises(ValueError, match="minor_radius"):
        make_solid("torus", rng, major_radius=0.2, minor_radius=0.3)
    with pytest.raises(ValueError, match="positive"):
        make_solid("box", rng, width=-1.0)
    with pytest.raises(ValueError, match="resolution"):
        make_solid("sphere", rng, resolution=4)
    with pytest.raises(ValueError, match="texture"):
        make_solid("sphere", rng, texture="marble")
    with pytest.raises(ValueError, match="rng"):
        make_solid("sphere", None)
    s = make_solid("sphere", rng)
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        s.thickness(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="finite"):
        s.thickness([[np.nan, 0, 0]], [[0, 0, 1]])
    with pytest.raises(ValueError, match="non-zero"):
        s.thickness([[0, 0, 5]], [[0, 0, 0]])
    shear = np.eye(4)
    shear[0, 1] = 0.5
    with pytest.raises(ValueError, match="rotation"):
        s.thickness([[0, 0, 5]], [[0, 0, -1]], transform=shear)


# ---------------------------------------------------------------------------- closed form


def _one(solid, o, d, **kw):
    return float(solid.thickness(*_rays(o, d), **kw)[0])


def test_thickness_known_chords():
    rng = np.random.default_rng(0)
    down, back = (0, -1, 0), (0, 0, -1)
    s = make_solid("sphere", rng, radius=0.4)
    assert _one(s, (0, 0, 3), back) == pytest.approx(0.8, abs=1e-12)
    assert _one(s, (0.3, 0, 3), back) == pytest.approx(2 * math.sqrt(0.16 - 0.09), abs=1e-12)
    assert _one(s, (0.41, 0, 3), back) == 0.0
    assert _one(s, (0, 0, 0), back) == pytest.approx(0.4, abs=1e-12)  # origin inside
    assert _one(s, (0, 0, -3), back) == 0.0  # solid behind the ray
    b = make_solid("box", rng, width=0.6, height=0.4, depth=0.2)
    assert _one(b, (-3, 0.1, 0.05), (1, 0, 0)) == pytest.approx(0.6, abs=1e-12)
    d = np.array([1.0, 1.0, 1.0]) / math.sqrt(3)
    assert _one(b, -3 * d, d) == pytest.approx(2 * 0.1 * math.sqrt(3), abs=1e-12)
    c = make_solid("cylinder", rng, radius=0.3, height=0.8)
    assert _one(c, (0.1, 3, 0), down) == pytest.approx(0.8, abs=1e-12)
    assert _one(c, (0, 0.2, 3), back) == pytest.approx(0.6, abs=1e-12)
    k = make_solid("cone", rng, radius=0.3, height=0.8)
    assert _one(k, (0, 3, 0), down) == pytest.approx(0.8, abs=1e-12)
    assert _one(k, (0, 0, 3), back) == pytest.approx(0.3, abs=1e-12)  # r(0) = R / 2
    t = make_solid("torus", rng, major_radius=0.4, minor_radius=0.1)
    assert _one(t, (0.4, 3, 0), down) == pytest.approx(0.2, abs=1e-10)
    assert _one(t, (0, 0, 3), back) == pytest.approx(0.4, abs=1e-10)
    assert _one(t, (0, 0.05, 3), back) == pytest.approx(4 * math.sqrt(0.01 - 0.0025), abs=1e-10)
    assert _one(t, (0, 3, 0), down) == 0.0  # through the hole
    p = make_solid("capsule", rng, radius=0.2, length=0.5)
    assert _one(p, (0, 3, 0), down) == pytest.approx(0.9, abs=1e-12)
    assert _one(p, (0, 0.3, 3), back) == pytest.approx(2 * math.sqrt(0.04 - 0.05 ** 2), abs=1e-12)
    u = make_solid("tube", rng, radius=0.3, thickness=0.05, height=0.6)
    assert _one(u, (0, 0, 3), back) == pytest.approx(0.1, abs=1e-12)
    assert _one(u, (0, 3, 0), down) == 0.0
    assert _one(u, (0.275, 3, 0), down) == pytest.approx(0.6, abs=1e-12)
    q = make_solid("cup", rng, radius=0.3, thickness=0.05, bottom=0.1, height=0.6)
    assert _one(q, (0, 3, 0), down) == pytest.approx(0.1, abs=1e-12)
    assert _one(q, (0, 0, 3), back) == pytest.approx(0.1, abs=1e-12)
    assert _one(q, (0, -0.25, 3), back) == pytest.approx(0.6, abs=1e-12)  # through the base
    w = make_solid("bowl", rng, radius=0.4, thickness=0.1)
    assert _one(w, (0, 3, 0), down) == pytest.approx(0.1, abs=1e-12)
    h = 0.15  # below the rim, which is at y = R / 2 = 0.2 (the sphere centre)
    chord = 2 * (math.sqrt(0.16 - h * h) - math.sqrt(0.09 - h * h))
    assert _one(w, (0, 0.2 - h, 3), back) == pytest.approx(chord, abs=1e-12)
    e = make_solid("shell", rng, radius=0.4, thickness=0.1)
    assert _one(e, (0, 0, 3), back) == pytest.approx(0.2, abs=1e-12)
    assert _one(e, (0.35, 0, 3), back) == pytest.approx(2 * math.sqrt(0.16 - 0.35 ** 2),
                                                        abs=1e-12)


def test_thickness_transform_and_scale():
    rng = np.random.default_rng(1)
    for kind in KINDS:
        s = make_solid(kind, rng)
        pose = random_pose(rng, translate=0.5)
        o = rng.normal(size=(200, 3)) * 0.3 + (0, 0, 3)
        d = -o + rng.normal(size=(200, 3)) * 0.2  # aimed at the solid, not unit length
        local = s.thickness(o, d)
        ow = o @ pose[:3, :3].T + pose[:3, 3]
        dw = d @ pose[:3, :3].T
        assert np.allclose(s.thickness(ow, dw, transform=pose), local, atol=1e-10)
        scaled = pose.copy()
        scaled[:3, :3] *= 2.0
        ow2 = o @ scaled[:3, :3].T + pose[:3, 3]
        assert np.allclose(s.thickness(ow2, dw, transform=scaled), 2 * local, atol=1e-10)
        assert local.max() > 0


@pytest.mark.parametrize("kind", KINDS)
def test_thickness_integrates_to_volume(kind):
    """Volume identity: the integral of the closed-form thickness over an orthographic
    image plane equals the closed-form volume."""
    rng = np.random.default_rng(11 + KINDS.index(kind))
    s = make_solid(kind, rng)
    pose = random_pose(rng, translate=0.2)
    o, d, area = _ortho_grid(s, pose, 300, rng.normal(size=3))
    vol = s.thickness(o, d, transform=pose).sum() * area
    assert vol == pytest.approx(s.volume, rel=2e-3)


def test_interior_mask_excludes_silhouettes_edges_and_grazing():
    rng = np.random.default_rng(0)
    s = make_solid("sphere", rng, radius=0.5)  # size 1, margin 0.01
    b = np.array([0.0, 0.3, 0.49, 0.499, 0.501, 0.505, 0.9])
    o = np.stack([b, np.zeros_like(b), np.full_like(b, 3.0)], 1)
    d = np.array([[0.0, 0.0, -1.0]])
    assert s.interior_mask(o, d, 0.01).tolist() == [True, True, False, False, False, False,
                                                    False]
    assert s.interior_mask(o, d, 0.01, hits_only=False).tolist()[-1] is True
    # min_cos: at b = 0.45 the incidence cos is sqrt(1 - 0.9^2) = 0.44
    o45 = np.array([[0.45, 0.0, 3.0]])
    assert s.interior_mask(o45, d, 0.01, min_cos=0.4)[0]
    assert not s.interior_mask(o45, d, 0.01, min_cos=0.5)[0]
    c = make_solid("cylinder", rng, radius=0.3, height=0.8)
    x = np.array([0.0, 0.15, 0.295, 0.305])
    oc = np.stack([x, np.full_like(x, 3.0), np.zeros_like(x)], 1)
    assert c.interior_mask(oc, [[0, -1, 0]], 0.01).tolist() == [True, True, False, False]
    # a ray grazing the box's top face at cos 0.1 is excluded, a steep one is kept
    box = make_solid("box", rng, width=1, height=1, depth=1)
    g = np.array([[0.0, -0.1, math.sqrt(0.99)]])
    og = np.array([[0.0, 0.5, -0.2]]) - 3 * g  # enters through the top at (0, 0.5, -0.2)
    assert _one(box, og, g) == pytest.approx(0.7 / math.sqrt(0.99), abs=1e-12)
    assert not box.interior_mask(og, g, 0.01)[0]
    assert box.interior_mask(og, g, 0.01, min_cos=0.05)[0]
    # the cup's inner edge between floor and wall
    q = make_solid("cup", rng, radius=0.3, thickness=0.05, bottom=0.1, height=0.6)
    xs = np.array([0.0, 0.248, 0.252])
    oq = np.stack([xs, np.full_like(xs, 3.0), np.zeros_like(xs)], 1)
    assert q.interior_mask(oq, [[0, -1, 0]], 0.006).tolist() == [True, False, False]


# ---------------------------------------------------------------------------- Embree


def _views(solid, rng, size):
    pose = random_pose(rng, translate=0.1 * solid.size)
    radius = float(np.linalg.norm(solid.half_extents))
    cams = []
    for projection in ("ortho", "persp"):
        eye = rng.normal(size=3)
        eye *= 3 * radius / np.linalg.norm(eye)
        cp = look_at(pose[:3, 3] + eye, pose[:3, 3], rng.normal(size=3))
        if projection == "ortho":
            cams.append(Camera.orthographic(size, size, 1.05 * radius, 1.05 * radius, cp))
        else:
            cams.append(Camera.perspective(size, size, 2.1 * math.asin(1 / 3), cp))
    return pose, cams


@pytest.mark.parametrize("kind", KINDS)
def test_traced_thickness_matches_closed_form(kind):
    """render.Tracer on the tessellated solid agrees with the closed form on interior rays:
    to 1e-4 x size at the 'fine' resolution, and within the documented bound
    (crossings x deviation / min_cos) at the 'data' resolution."""
    from render import Tracer

    rng = np.random.default_rng(1000 + KINDS.index(kind))
    for solid, tol in ((fine_solid(kind), 1e-4),
                       (make_solid(kind, rng), None)):
        pose, cams = _views(solid, rng, 48)
        tracer = Tracer(solid.mesh_at(pose))
        if tol is None:
            tol = 6 * solid.deviation / MIN_COS / solid.size + 1e-6
        for cam in cams:
            layers = tracer.trace(cam)
            o, dirs = cam.rays()
            ref = solid.thickness(o, dirs, transform=pose)
            inner = solid.interior_mask(o, dirs, 0.01 * solid.size, transform=pose)
            hit = ref > 0
            assert inner.sum() >= 0.4 * hit.sum() or inner.sum() >= 300, (kind, cam.projection)
            err = np.abs(layers.thickness.ravel().astype(np.float64) - ref) / solid.size
            assert err[inner].max() <= tol, (kind, solid.resolution, cam.projection,
                                              err[inner].max())
            # everywhere else errors stay local to silhouettes and edges
            assert np.median(err[hit]) <= tol
            assert layers.unresolved.sum() <= 0.01 * hit.sum()
