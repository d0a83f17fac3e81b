"""Embree thickness against closed-form ground truth (thickgen.solids) and basic contracts."""

import pickle

import numpy as np
import pytest
import trimesh

from render import Camera, look_at
from render.raycast import (Layers, TraceOptions, Tracer, to_image_width_units,
                            trace)
from thickgen.solids import KINDS, make_solid, random_pose

TOL = 1e-4  # x object size, on interior rays


def _cameras(size, rng, px=48):
    """An orthographic and a perspective camera looking at the origin from random sides."""
    out = []
    for proj in ("orthographic", "perspective"):
        v = rng.normal(size=3)
        v /= np.linalg.norm(v)
        up = rng.normal(size=3)
        if proj == "orthographic":
            pose = look_at(3.0 * size * v, rng.normal(scale=0.05 * size, size=3), up)
            out.append(Camera.orthographic(px, px, 0.75 * size, 0.75 * size, pose))
        else:
            pose = look_at(2.5 * size * v, rng.normal(scale=0.05 * size, size=3), up)
            out.append(Camera.perspective(px, px, 0.75, pose))
    return out


# fine tessellation (<= 1e-4 x size from the surface); the costly kinds are covered by one
# projection each to keep the suite fast
@pytest.mark.parametrize("kind", KINDS)
def test_analytic_solids_match_closed_form(kind):
    rng = np.random.default_rng(KINDS.index(kind) + 11)
    solid = make_solid(kind, rng, resolution="fine")
    pose = random_pose(rng, translate=0.1 * solid.size)
    tracer = Tracer(solid.mesh_at(pose))
    for cam in _cameras(solid.size, rng):
        layers = tracer.trace(cam)
        o, d = cam.rays()
        truth = solid.thickness(o, d, transform=pose).reshape(cam.height, cam.width)
        interior = solid.interior_mask(o, d, margin=0.02 * solid.size,
                                       transform=pose).reshape(truth.shape)
        assert interior.sum() > 0.04 * interior.size
        err = np.abs(layers.thickness - truth)
        assert err[interior].max() <= TOL * solid.size, (kind, cam.projection)
        assert not layers.unresolved[interior].any()
        # nowhere a flood: never more material than the front-to-back extent
        assert np.all(layers.thickness <= layers.extent + 1e-6 * solid.size)
        assert np.all(layers.thickness[~layers.mask] == 0)
        # hollows are excluded and interior crossings are complete (even counts)
        assert np.all(layers.hits[interior] % 2 == 0)


def test_box_closed_form_with_depth_and_extent():
    mesh = trimesh.creation.box(extents=(0.6, 0.4, 0.8))
    cam = Camera.orthographic(40, 40, 0.5, 0.5, look_at([0, 0, 3.0], [0, 0, 0]))
    layers = trace(mesh, cam)
    o, _ = cam.rays()
    inside = (np.abs(o[:, 0]) < 0.3 - 1e-3) & (np.abs(o[:, 1]) < 0.2 - 1e-3)
    inside = inside.reshape(40, 40)
    np.testing.assert_allclose(layers.thickness[inside], 0.8, atol=1e-6)
    np.testing.assert_allclose(layers.extent[inside], 0.8, atol=1e-6)
    np.testing.assert_allclose(layers.depth[inside], 3.0 - 0.4, atol=1e-6)
    assert np.all(layers.hits[inside] == 2)
    assert np.all(layers.thickness[~layers.mask] == 0) and np.all(layers.depth[~layers.mask] == 0)
    assert layers.thickness.dtype == np.float32 and layers.hits.dtype == np.int32
    assert layers.unresolved.dtype == bool and layers.thickness.shape == (40, 40)


def test_perspective_depth_is_camera_space_depth():
    # a sphere of radius 0.5 at distance 4: the front point has camera depth 3.5 and the
    # ray parameter there equals the depth divided by the cosine to the axis
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    pose = look_at([0, 0, 4.0], [0, 0, 0])
    cam = Camera.perspective(33, 33, 0.4, pose)
    layers = trace(mesh, cam)
    assert layers.depth[16, 16] == pytest.approx(3.5, abs=2e-3)
    o, d = cam.rays()
    pts = o.astype(np.float64) + d.astype(np.float64) * (layers.depth.ravel() /
                                                         (d.astype(np.float64) @ cam.forward))[:, None]
    hit = layers.mask.ravel()
    r = np.linalg.norm(pts[hit], axis=1)
    np.testing.assert_allclose(r, 0.5, atol=2e-3)  # first hits lie on the sphere


def test_box_hit_exactly_on_edges_vertices_and_diagonals():
    # pixel centres fall exactly on the box's edges, corners and face diagonals
    mesh = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    cam = Camera.orthographic(9, 9, 1.125, 1.125, look_at([0, 0, 5.0], [0, 0, 0]))
    layers = trace(mesh, cam)
    o, _ = cam.rays()
    x, y = o[:, 0].reshape(9, 9), o[:, 1].reshape(9, 9)
    interior = (np.abs(x) < 0.99) & (np.abs(y) < 0.99)
    np.testing.assert_allclose(layers.thickness[interior], 2.0, atol=1e-5)
    assert not layers.unresolved[interior].any()
    # rays along the box's side faces see either the whole side or nothing: no partial,
    # doubled or negative counts
    edge = (np.abs(np.abs(x) - 1) < 1e-6) | (np.abs(np.abs(y) - 1) < 1e-6)
    t = layers.thickness[edge]
    assert np.all((np.abs(t) < 1e-5) | (np.abs(t - 2.0) < 1e-5) | layers.unresolved[edge])
    assert np.all(t <= 2.0 + 1e-5)
    # a tilted view puts rays exactly through the vertical edges' endpoints too
    cam2 = Camera.orthographic(9, 9, 1.5, 1.5, look_at([5.0, 0, 5.0], [0, 0, 0]))
    l2 = trace(mesh, cam2)
    assert l2.thickness.max() <= 2 * np.sqrt(2) + 1e-5
    o2, d2 = cam2.rays()
    truth = _box_chord(o2, d2, 1.0).reshape(9, 9)
    ok = ~l2.unresolved
    assert np.abs(l2.thickness - truth)[ok].max() <= 2 * np.sqrt(2) + 1e-5
    centre = np.abs(truth - 2 * np.sqrt(2)) < 1e-6
    np.testing.assert_allclose(l2.thickness[centre & ok], 2 * np.sqrt(2), atol=1e-5)


def _box_chord(o, d, h):
    o, d = o.astype(np.float64), d.astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-h - o) / d, (h - o) / d
    lo = np.nanmax(np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2)), axis=1)
    hi = np.nanmin(np.where(np.isnan(t2), np.inf, np.maximum(t1, t2)), axis=1)
    return np.clip(hi - lo, 0, None)


def test_two_disjoint_objects_on_one_ray_add_up():
    a = trimesh.creation.box(extents=(1, 1, 0.3))
    b = trimesh.creation.box(extents=(1, 1, 0.5))
    b.apply_translation([0, 0, -1.0])
    mesh = trimesh.util.concatenate([a, b])
    cam = Camera.perspective(24, 24, 0.15, look_at([0, 0, 4.0], [0, 0, 0]))
    layers = trace(mesh, cam)
    o, d = cam.rays()
    cosz = -d[:, 2].reshape(24, 24).astype(np.float64)
    np.testing.assert_allclose(layers.thickness, 0.8 / cosz, rtol=1e-5)
    np.testing.assert_allclose(layers.extent, (0.15 + 1.25) / cosz, rtol=1e-5)
    assert np.all(layers.hits == 4)


def test_nested_shells_and_a_ball_in_the_cavity():
    rng = np.random.default_rng(5)
    shell = make_solid("shell", rng, resolution="fine", radius=0.5, thickness=0.1)
    ball = make_solid("sphere", rng, resolution="fine", radius=0.25)
    mesh = trimesh.util.concatenate([shell.mesh, ball.mesh])
    tracer = Tracer(mesh)
    assert tracer.info["cavities"] == 1 and tracer.info["flipped"] == 0
    cam = Camera.orthographic(32, 32, 0.55, 0.55, look_at([0.2, 0.3, 3.0], [0, 0, 0]))
    layers = tracer.trace(cam)
    o, d = cam.rays()
    truth = shell.thickness(o, d) + ball.thickness(o, d)
    interior = shell.interior_mask(o, d, 0.02) & ball.interior_mask(o, d, 0.02, hits_only=False)
    err = np.abs(layers.thickness.ravel() - truth)[interior]
    assert interior.sum() > 300 and err.max() <= TOL * shell.size
    # rays through the ball cross 6 surfaces
    assert layers.hits.max() == 6


def test_duplicated_faces_are_not_counted_twice():
    solid = make_solid("torus", np.random.default_rng(2), resolution=128)
    m = solid.mesh
    dup = trimesh.Trimesh(np.vstack([m.vertices, m.vertices]),
                          np.vstack([m.faces, m.faces + len(m.vertices), m.faces[:, ::-1]]),
                          process=False)
    cam = Camera.perspective(40, 40, 0.7, look_at([1.0, 1.5, 2.0], [0, 0, 0]))
    ref = trace(m, cam)
    layers = trace(dup, cam)
    np.testing.assert_allclose(layers.thickness, ref.thickness, atol=1e-6)
    np.testing.assert_array_equal(layers.hits, ref.hits)
    assert Tracer(dup).info["duplicates_dropped"] == 2 * len(m.faces)


def test_tracer_is_reusable_picklable_and_thread_invariant():
    solid = make_solid("cup", np.random.default_rng(3))
    tracer = Tracer(solid.mesh)
    cam = Camera.perspective(64, 64, 0.6, look_at([0.5, 0.8, 1.2], [0, 0, 0]))
    a = tracer.trace(cam)
    b = pickle.loads(pickle.dumps(tracer)).trace(cam)
    c = Tracer(solid.mesh, TraceOptions(threads=2)).trace(cam)
    for other in (b, c):
        np.testing.assert_array_equal(a.thickness, other.thickness)
        np.testing.assert_array_equal(a.hits, other.hits)
        np.testing.assert_array_equal(a.depth, other.depth)
    assert isinstance(a, Layers) and a.camera is cam


def test_trace_rays_for_arbitrary_rays_and_origins_inside():
    mesh = trimesh.creation.box(extents=(1, 1, 1))
    tracer = Tracer(mesh)
    origins = np.array([[0, 0, 2.0], [0, 0, 0.0], [3, 3, 3.0], [0.2, 0.1, -5]])
    dirs = np.array([[0, 0, -2.0], [1, 0, 0], [1, 0, 0], [0, 0, 1]])
    r = tracer.trace_rays(origins, dirs)
    np.testing.assert_allclose(r.thickness, [1.0, 0.0, 0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(r.distance, [1.5, 0.5, 0.0, 4.5], atol=1e-6)
    np.testing.assert_array_equal(r.hits, [2, 1, 0, 2])
    np.testing.assert_array_equal(r.origin_inside, [False, True, False, False])
    np.testing.assert_array_equal(r.unresolved, [False, True, False, False])


def test_image_width_units():
    cam = Camera.perspective(32, 32, 0.5, np.eye(4))
    t = np.full((32, 32), 0.2)
    np.testing.assert_allclose(to_image_width_units(t, cam, 2.0), 0.2 / cam.image_width_at(2.0))
    ortho = Camera.orthographic(32, 32, 0.5, 0.5, np.eye(4))
    np.testing.assert_allclose(to_image_width_units(t, ortho, 7.0), 0.2)


def test_bad_input_raises_clear_errors():
    box = trimesh.creation.box()
    cam = Camera.orthographic(16, 16, 1, 1, look_at([0, 0, 3.0], [0, 0, 0]))
    with pytest.raises(ValueError, match="empty"):
        Tracer(trimesh.Trimesh())
    bad = box.copy()
    v = np.array(bad.vertices)
    v[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        Tracer(trimesh.Trimesh(v, box.faces, process=False))
    v = np.array(box.vertices)
    v[5, 1] = np.inf
    with pytest.raises(ValueError, match="inf"):
        Tracer(trimesh.Trimesh(v, box.faces, process=False))
    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2], [0, 0, 1]],
                           process=False)
    with pytest.raises(ValueError, match="degenerate"):
        Tracer(flat)
    # degenerate faces next to good ones are dropped
    extra = trimesh.Trimesh(np.vstack([box.vertices, [[5, 5, 5]]]),
                            np.vstack([box.faces, [[0, 0, 8], [1, 2, 2]]]), process=False)
    t = Tracer(extra)
    assert t.info["degenerate_dropped"] == 2
    np.testing.assert_allclose(t.trace(cam).thickness, trace(box, cam).thickness)
    # a camera inside a closed mesh
    inside = Camera.perspective(16, 16, 1.0, look_at([0.1, 0, 0.2], [0, 0, -1]))
    with pytest.raises(ValueError, match="inside"):
        trace(box, inside)
    with pytest.raises(ValueError, match="inside"):  # the general loop too (non-convex path)
        trace(box, inside, convex_shortcut=False)
    with pytest.raises(ValueError, match="image size"):
        Camera.orthographic(0, 16, 1, 1, np.eye(4))
    with pytest.raises(ValueError, match="unknown trace options"):
        trace(box, cam, stepp=1e-6)
    with pytest.raises(ValueError):
        TraceOptions(step=0)
    with pytest.raises(ValueError):
        Tracer(box).trace_rays(np.zeros((2, 3)), np.zeros((2, 3)))


def test_grazing_rays_do_not_count_a_triangle_twice():
    # rays entering a sphere at |cos| ~ 1e-3 to the face normal: the re-cast step moves the
    # origin less than float32 resolution off the face's plane, so Embree returns the same
    # triangle again (without the same-triangle rule ~30 % of these rays are unresolved)
    m = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    m.apply_translation([0.3, -0.2, 0.5])
    rng = np.random.default_rng(0)
    n = 20000
    fi = rng.integers(len(m.faces), size=n)
    p = np.einsum("ij,ijk->ik", rng.dirichlet([1, 1, 1], size=n), m.triangles[fi])
    nrm = m.face_normals[fi]
    tang = np.cross(nrm, rng.normal(size=(n, 3)))
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    cos = rng.uniform(1e-3, 8e-3, n)
    d = tang * np.sqrt(1 - cos ** 2)[:, None] - nrm * cos[:, None]
    for opts in (TraceOptions(convex_shortcut=False), TraceOptions()):
        r = Tracer(m, opts).trace_rays(p - 0.5 * d, d)
        assert np.mean(r.hits == 2) > 0.995
        assert r.unresolved.mean() < 0.005
        assert r.thickness.max() <= 2.0


@pytest.mark.parametrize("kind", ["torus", "cup"])
def test_shortcuts_do_not_change_the_result(kind):
    # the convex-hull exit and the convex shortcut only skip casts that cannot hit
    solid = make_solid(kind, np.random.default_rng(4))
    cam = Camera.perspective(48, 48, 0.7, look_at([0.4, 0.9, 1.3], [0, 0, 0]))
    plain = Tracer(solid.mesh, TraceOptions(hull_exit=False, convex_shortcut=False)).trace(cam)
    tracer = Tracer(solid.mesh, TraceOptions(hull_exit_after=0))  # hull faces at once
    fast = tracer.trace(cam)
    assert 0 < np.count_nonzero(tracer._hull_sign) < len(tracer._hull_sign)  # in use
    lazy = Tracer(solid.mesh)  # by default they wait until they pay for themselves
    np.testing.assert_array_equal(lazy.trace(cam).thickness, fast.thickness)
    assert lazy._hull_sign is None
    np.testing.assert_allclose(fast.thickness, plain.thickness, atol=1e-6)
    np.testing.assert_array_equal(fast.hits, plain.hits)
    np.testing.assert_array_equal(fast.unresolved, plain.unresolved)


@pytest.mark.parametrize("kind", ["sphere", "torus"])
def test_threaded_chunks_match_one_thread(kind):
    # >= 4096 rays reach the box, so the threaded path really splits them into chunks
    # (the sphere takes the convex shortcut, the torus the general loop)
    solid = make_solid(kind, np.random.default_rng(5))
    cam = Camera.perspective(96, 96, 0.7, look_at([0.4, 0.9, 1.3], [0, 0, 0]))
    one = Tracer(solid.mesh).trace(cam)
    assert np.count_nonzero(one.hits) >= 4096
    many = Tracer(solid.mesh, TraceOptions(threads=3)).trace(cam)
    for f in ("thickness", "extent", "depth", "hits", "unresolved"):
        np.testing.assert_array_equal(getattr(one, f), getattr(many, f))


def test_bounding_sphere_culling_keeps_every_hit():
    # trace() skips pixels whose ray passes outside the mesh's bounding sphere; the same
    # rays through trace_rays() (no culling) must give the same image, also for a camera
    # inside the bounding sphere (in a torus's hole), an object partly out of frame and
    # an off-centre, elongated mesh
    torus = make_solid("torus", np.random.default_rng(6)).mesh
    bar = trimesh.creation.box(extents=(2.0, 0.2, 0.3))
    bar.apply_transform(trimesh.transformations.rotation_matrix(0.6, [0.3, 1.0, 0.2]))
    bar.apply_translation([0.7, -0.4, 0.2])
    cases = [
        (torus, Camera.perspective(48, 40, 0.8, look_at([0.3, 0.8, 1.1], [0, 0, 0]))),
        (torus, Camera.orthographic(40, 48, 0.6, 0.7, look_at([0.9, 0.7, 0.4], [0, 0, 0]))),
        (torus, Camera.perspective(48, 48, 1.6, look_at([0.0, 0.02, 0.0], [0.3, 0.0, 0.0]))),
        (torus, Camera.perspective(48, 48, 0.5, look_at([0.4, 0.6, 1.4], [0.5, 0.0, 0.2]))),
        (bar, Camera.perspective(48, 48, 0.9, look_at([0.2, 1.5, 2.5], [0.5, -0.3, 0.0]))),
        (bar, Camera.orthographic(48, 48, 1.2, 1.2, look_at([2.0, 1.0, 1.5], [0.0, 0.0, 0.0]))),
    ]
    for mesh, cam in cases:
        tracer = Tracer(mesh)
        img = tracer.trace(cam)
        o, d = cam.rays()
        rays = tracer.trace_rays(o, d)
        assert np.count_nonzero(img.hits) > 50
        np.testing.assert_array_equal(img.hits.ravel(), rays.hits)
        np.testing.assert_allclose(img.thickness.ravel(), rays.thickness, atol=1e-5)


def test_one_shot_trace_reuses_the_tracer_until_the_geometry_changes(monkeypatch):
    # render.trace caches its Tracer on the mesh (as trimesh caches mesh.ray): a loop of
    # one-shot calls prepares the mesh once; moving or editing the mesh, or other options,
    # start afresh. Counted on the real prepare (wrapped, not replaced).
    import render.raycast as raycast

    calls = []
    real = raycast.prepare
    monkeypatch.setattr(raycast, "prepare", lambda *a, **k: calls.append(1) or real(*a, **k))
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    cams = [Camera.orthographic(33, 33, 0.6, 0.6, look_at(2.0 * v / np.linalg.norm(v), [0, 0, 0]))
            for v in np.random.default_rng(11).normal(size=(6, 3))]
    shots = [trace(mesh, c) for c in cams]
    assert len(calls) == 1  # one preparation for six one-shot images
    for c, s in zip(cams, shots):
        ref = Tracer(mesh).trace(c)
        np.testing.assert_array_equal(s.thickness, ref.thickness)
        assert abs(float(s.thickness[16, 16]) - 1.0) < 2e-3  # the diameter through the centre
    assert len(calls) == 1 + len(cams)
    n = len(calls)
    trace(mesh, cams[0], step=2e-6)  # other options: another tracer ...
    trace(mesh, cams[1], step=2e-6)  # ... kept as well
    assert len(calls) == n + 1
    mesh.apply_translation([0.3, 0.0, 0.0])  # geometry changed: trimesh clears its cache
    moved = trace(mesh, cams[0])
    assert len(calls) == n + 2
    np.testing.assert_array_equal(moved.thickness, Tracer(mesh).trace(cams[0]).thickness)
    assert not np.array_equal(moved.thickness, shots[0].thickness)
    trace(mesh, cams[1])
    assert len(calls) == n + 3  # the Tracer just above; this trace reuses the cached one
    mesh.vertices[0] += 0.01  # an in-place edit of the vertex array, too
    trace(mesh, cams[0])
    assert len(calls) == n + 4
    # the cache pickles empty: a pickled mesh traces the same, preparing once
    copy = pickle.loads(pickle.dumps(mesh))
    np.testing.assert_array_equal(trace(copy, cams[2]).thickness, trace(mesh, cams[2]).thickness)
    assert len(calls) == n + 5


def _supporting_side(mesh_prepared):
    """Brute force: +1 / -1 where a face's plane (normal / reversed) supports all the
    vertices (to 1e-7 x scale), else 0."""
    v = mesh_prepared.vertices.astype(np.float64)
    tri = v[mesh_prepared.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    h = n @ v.T - np.einsum("ij,ij->i", n, tri[:, 0])[:, None]  # (faces, vertices)
    eps = 1e-7 * mesh_prepared.scale
    return np.where(h.max(1) <= eps, 1, np.where(h.min(1) >= -eps, -1, 0))


def test_hull_faces_are_faces_in_supporting_planes():
    # hull_signs marks a face only if no vertex lies beyond its plane (so a ray leaving
    # through it can hit nothing more), and finds the faces inside large flat hull facets
    # (a subdivided box: most of their corners are no hull vertices) and on curved hulls
    from render._intervals import hull_signs
    from render._prepare import prepare

    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0)).subdivide().subdivide()
    torus = make_solid("torus", np.random.default_rng(8)).mesh
    inverted = trimesh.creation.icosphere(subdivisions=2)
    inverted = trimesh.Trimesh(inverted.vertices, inverted.faces[:, ::-1], process=False)
    cup = make_solid("cup", np.random.default_rng(9)).mesh
    for mesh in (box, torus, inverted, cup):
        p = prepare(mesh)
        truth = _supporting_side(p)
        got = hull_signs(p)
        assert np.all((got == 0) | (got == truth))  # never a wrong face or side
        assert np.count_nonzero(got) >= 0.85 * np.count_nonzero(truth)
    assert np.count_nonzero(hull_signs(prepare(box))) == len(box.faces)


def test_convexity_test_gives_trimesh_answer():
    # the shortcut's convexity test answers as trimesh's is_watertight, is_winding_consistent
    # and is_convex would, from integer edge keys (no trimesh adjacency), with a definite
    # answer away from trimesh's threshold
    from render._intervals import _convexity
    from render._prepare import prepare

    dent = trimesh.creation.icosphere(subdivisions=2)
    v = np.array(dent.vertices)
    v[0] *= 0.8  # one vertex pushed in: locally concave
    meshes = [trimesh.creation.box(extents=(1.0, 2.0, 3.0)),
              trimesh.creation.box().subdivide(),  # coplanar faces: still convex
              trimesh.creation.icosphere(subdivisions=3),
              trimesh.creation.cylinder(radius=0.5, height=1.0, sections=48),
              trimesh.creation.capsule(),
              trimesh.Trimesh(v, dent.faces, process=False),
              make_solid("torus", np.random.default_rng(1)).mesh,
              make_solid("cup", np.random.default_rng(2)).mesh,
              trimesh.creation.box().subdivide().subdivide()]
    open_box = trimesh.creation.box()
    meshes.append(trimesh.Trimesh(open_box.vertices, open_box.faces[1:], process=False))
    answers = []
    for m in meshes:
        p = prepare(m)
        mm = trimesh.Trimesh(p.vertices.astype(np.float64), p.faces, process=False)
        want = bool(mm.is_watertight and mm.is_winding_consistent and mm.is_convex)
        got = _convexity(p.vertices.astype(np.float64), p.faces.astype(np.int64))
        assert got is want
        answers.append(got)
    assert answers == [True, True, True, True, True, False, False, False, True, False]
    # an unused vertex makes two "bodies" for trimesh, hence not convex
    ico = trimesh.creation.icosphere(subdivisions=2)
    extra = np.vstack([ico.vertices, [[0.0, 0.0, 0.0]]]).astype(np.float64)
    assert _convexity(extra, np.asarray(ico.faces, np.int64)) is False


def test_volume_sums_continued_over_appended_rows_are_the_sums_of_all_rows():
    # prepare adds the fans' volumes on to the sums it had
    # (render._prepare._volume6_sums_continued) instead of summing every face again: the same bits, and a changed
    # first row falls back to the full sum
    from render._prepare import _volume6, _volume6_sums, _volume6_sums_continued
    from render.cleaning import _by_blocks

    rng = np.random.default_rng(4)
    v = rng.normal(size=(40000, 3))
    f = rng.integers(0, len(v), (60000, 3))
    body = np.sort(rng.integers(0, 7, len(f)))
    tail = rng.integers(0, len(v), (900, 3))
    tb = rng.integers(0, 9, len(tail))
    sums0 = _volume6_sums(v, f, body, 7)
    per_face = _by_blocks(v, f, _volume6)
    assert np.array_equal(_volume6_sums(v, f, body, 7, per_face=(f, per_face)), sums0)
    all_f, all_b = np.concatenate([f, tail]), np.concatenate([body, tb])
    full = np.bincount(all_b, weights=_by_blocks(v, all_f, _volume6), minlength=9)
    got = _volume6_sums_continued(v, all_f, all_b, 9, (f, sums0))
    assert got.tobytes() == full.tobytes()
    flipped = all_f.copy()
    flipped[0] = flipped[0, ::-1]
    want = np.bincount(all_b, weights=_by_blocks(v, flipped, _volume6), minlength=9)
    assert _volume6_sums_continued(v, flipped, all_b, 9, (f, sums0)).tobytes() == \
        want.tobytes()
