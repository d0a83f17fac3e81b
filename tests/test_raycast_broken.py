"""Open and broken meshes: the documented inside rule (docs/thickness.md) and `unresolved`.

Rule: solid bodies (closed and consistently oriented, after re-winding and filling small
holes) count the union of their insides with a winding counter clamped at 0; open bodies
are thin shells, each crossing counting ``shell_thickness`` x scale; a ray is unresolved
when its crossings are not those of a closed surface (odd shell crossings, clamped exits,
unmatched entries, origin inside).
"""

import numpy as np
import pytest
import trimesh

from render import Camera, look_at
from render.raycast import TraceOptions, Tracer, trace


def _sphere(r=0.5, sub=4):
    return trimesh.creation.icosphere(subdivisions=sub, radius=r)


def _ortho(px=48, half=0.6, eye=(0.0, 0.0, 3.0), target=(0, 0, 0), up=(0, 1, 0)):
    return Camera.orthographic(px, px, half, half, look_at(eye, target, up))


def _chord(cam, r, centre=(0, 0, 0)):
    """Closed-form chord of a sphere for every pixel of an orthographic camera."""
    o, d = cam.rays()
    o = o.astype(np.float64) - centre
    d = d.astype(np.float64)
    b = np.einsum("ij,ij->i", o, d)
    disc = b * b - (np.einsum("ij,ij->i", o, o) - r * r)
    return (2 * np.sqrt(np.clip(disc, 0, None))).reshape(cam.height, cam.width)


def _interval_union(cam, spheres):
    """Length of the union of the sphere chords along each ray."""
    o, d = cam.rays()
    o, d = o.astype(np.float64), d.astype(np.float64)
    iv = []
    for c, r in spheres:
        oc = o - c
        b = np.einsum("ij,ij->i", oc, d)
        disc = b * b - (np.einsum("ij,ij->i", oc, oc) - r * r)
        s = np.sqrt(np.clip(disc, 0, None))
        iv.append(np.where(disc > 0, -b - s, np.nan))
        iv.append(np.where(disc > 0, -b + s, np.nan))
    (a0, a1), (b0, b1) = (iv[0], iv[1]), (iv[2], iv[3])
    la = np.nan_to_num(a1 - a0)
    lb = np.nan_to_num(b1 - b0)
    overlap = np.clip(np.fmin(a1, b1) - np.fmax(a0, b0), 0, None)
    overlap = np.nan_to_num(overlap)
    return (la + lb - overlap).reshape(cam.height, cam.width)


def test_small_holes_are_filled_and_the_sphere_stays_solid():
    sphere = _sphere()
    rng = np.random.default_rng(0)
    # delete 12 scattered faces and one 6-face fan around a vertex
    fan = np.flatnonzero((sphere.faces == 7).any(axis=1))
    drop = np.concatenate([rng.choice(len(sphere.faces), 12, replace=False), fan])
    holed = trimesh.Trimesh(sphere.vertices, np.delete(sphere.faces, drop, axis=0),
                            process=False)
    assert not holed.is_watertight
    tracer = Tracer(holed)
    assert tracer.info["holes_filled"] >= 10 and tracer.info["shell_bodies"] == 0
    for cam in (_ortho(), _ortho(eye=(2.0, 1.0, 2.0)),
                Camera.perspective(48, 48, 0.6, look_at([1.5, -1.0, 1.5], [0, 0, 0]))):
        ref = trace(sphere, cam)
        layers = tracer.trace(cam)
        # fan fills are flat: differences only where a ray passes through a filled hole,
        # and there by less than the sagitta of one face
        assert np.abs(layers.thickness - ref.thickness).max() < 0.01
        assert np.mean(np.abs(layers.thickness - ref.thickness) > 1e-5) < 0.05
        assert not layers.unresolved.any()


def test_sphere_with_a_big_opening_is_a_thin_shell_bowl():
    sphere = _sphere()
    centres = sphere.triangles_center
    bowl = trimesh.Trimesh(sphere.vertices, sphere.faces[centres[:, 1] < 0.3], process=False)
    opts = TraceOptions(shell_thickness=0.01)
    tracer = Tracer(bowl, opts)
    assert tracer.info["shell_bodies"] == 1 and tracer.info["solid_bodies"] == 0
    shell = 0.01 * tracer.scale
    # side view: rays below the rim cross the bowl twice: two walls, the cavity is air
    cam = _ortho(eye=(0, 0, 3.0))
    layers = tracer.trace(cam)
    o, _ = cam.rays()
    y = o[:, 1].reshape(cam.height, cam.width)
    below = layers.mask & (y < 0.2)
    np.testing.assert_allclose(layers.thickness[below], 2 * shell, rtol=1e-6)
    assert not layers.unresolved[below].any()
    # top view: rays through the opening cross the bottom only: one crossing, flagged
    top = Camera.orthographic(48, 48, 0.6, 0.6, look_at([0, 3.0, 0], [0, 0, 0], (0, 0, -1)))
    lt = tracer.trace(top)
    one = lt.hits == 1
    assert one.sum() > 100
    np.testing.assert_allclose(lt.thickness[one], shell, rtol=1e-6)
    np.testing.assert_array_equal(lt.unresolved, lt.hits % 2 == 1)
    # no ray floods: at most one shell per crossing
    assert np.all(lt.thickness <= lt.hits * shell * (1 + 1e-6))


def test_single_sheet_counts_one_shell_per_crossing_and_is_flagged():
    sheet = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    sheet = trimesh.Trimesh(sheet.vertices, sheet.faces[sheet.face_normals[:, 2] > 0.9],
                            process=False)  # the top square only
    sheet.apply_transform(trimesh.transformations.rotation_matrix(0.4, [1, 0, 0]))
    tracer = Tracer(sheet, TraceOptions(shell_thickness=0.02))
    cam = Camera.perspective(40, 40, 0.8, look_at([0.3, 0.2, 2.5], [0, 0, 0]))
    layers = tracer.trace(cam)
    hit = layers.mask
    assert hit.sum() > 200
    np.testing.assert_allclose(layers.thickness[hit], 0.02 * tracer.scale, rtol=1e-6)
    np.testing.assert_array_equal(layers.unresolved, hit)
    assert np.all(layers.extent == 0)


def test_zero_thickness_mug_keeps_its_cavity_empty():
    cyl = trimesh.creation.cylinder(radius=0.4, height=1.0, sections=64)
    # drop the top cap: a single-surface container, open at the top
    keep = ~((cyl.face_normals[:, 2] > 0.9) & (cyl.triangles_center[:, 2] > 0.49))
    mug = trimesh.Trimesh(cyl.vertices, cyl.faces[keep], process=False)
    tracer = Tracer(mug)
    shell = tracer.options.shell_thickness * tracer.scale
    assert tracer.info["shell_bodies"] == 1
    side = _ortho(eye=(3.0, 0.0, 0.0), up=(0, 0, 1))
    layers = tracer.trace(side)
    two = layers.hits == 2
    assert two.sum() > 0.3 * layers.mask.sum()
    np.testing.assert_allclose(layers.thickness[two], 2 * shell, rtol=1e-6)
    # a parity / winding rule would give the full chord (up to 0.8) here
    assert layers.thickness.max() <= 4 * shell * (1 + 1e-6)
    assert not layers.unresolved[two].any()


def test_overlapping_hulls_count_their_union_once():
    a, b = _sphere(0.5), _sphere(0.4)
    b.apply_translation([0.5, 0.1, 0.0])
    mesh = trimesh.util.concatenate([a, b])
    tracer = Tracer(mesh)
    assert tracer.info["solid_bodies"] == 2
    for eye in ((0.2, 0.0, 3.0), (3.0, 0.5, 0.3)):
        cam = _ortho(64, 1.0, eye=eye)
        layers = tracer.trace(cam)
        truth = _interval_union(cam, [(np.array([0, 0, 0.0]), 0.5), (np.array([0.5, 0.1, 0]), 0.4)])
        # the icospheres are inscribed: compare away from silhouettes with the polygon error
        sep = _chord(cam, 0.47) > 0
        sep &= _chord(cam, 0.37, np.array([0.5, 0.1, 0])) > 0
        assert sep.sum() > 50
        err = np.abs(layers.thickness - truth)[sep]
        assert err.max() < 0.03  # icosphere(4) deviation, never the doubled overlap
        assert not layers.unresolved[sep].any()
        assert np.all(layers.thickness <= layers.extent + 1e-6)
        # the sum of both chords would double-count the lens
        both = _chord(cam, 0.5) + _chord(cam, 0.4, np.array([0.5, 0.1, 0]))
        lens = sep & (both - truth > 0.1)
        assert lens.any() and np.all(layers.thickness[lens] < both[lens] - 0.05)


def test_flipped_faces_are_rewound_and_inverted_bodies_flipped():
    sphere = _sphere()
    cam = _ortho(eye=(1.0, 2.0, 2.0))
    ref = trace(sphere, cam)
    rng = np.random.default_rng(1)
    faces = np.array(sphere.faces)
    sel = rng.choice(len(faces), len(faces) // 10, replace=False)
    faces[sel] = faces[sel][:, ::-1]
    tracer = Tracer(trimesh.Trimesh(sphere.vertices, faces, process=False))
    assert tracer.info["rewound"] == 1
    layers = tracer.trace(cam)
    np.testing.assert_allclose(layers.thickness, ref.thickness, atol=1e-6)
    assert not layers.unresolved.any()
    inverted = Tracer(trimesh.Trimesh(sphere.vertices, sphere.faces[:, ::-1], process=False))
    assert inverted.info["flipped"] == 1
    np.testing.assert_allclose(inverted.trace(cam).thickness, ref.thickness, atol=1e-6)


def test_uv_seam_split_vertices_are_merged_for_topology():
    box = trimesh.creation.box(extents=(1, 1, 1))
    # every face gets its own three vertices (as in a textured OBJ split at seams)
    split = trimesh.Trimesh(box.vertices[box.faces].reshape(-1, 3),
                            np.arange(len(box.faces) * 3).reshape(-1, 3), process=False)
    tracer = Tracer(split)
    assert tracer.info["bodies"] == 1 and tracer.info["solid_bodies"] == 1
    cam = _ortho(eye=(2.0, 1.5, 1.0))
    np.testing.assert_allclose(tracer.trace(cam).thickness, trace(box, cam).thickness,
                               atol=1e-6)


def test_a_closed_sphere_and_an_open_sheet_through_it():
    sphere = _sphere()
    plane = trimesh.Trimesh([[-1, -1, 0.1], [1, -1, 0.1], [1, 1, 0.1], [-1, 1, 0.1]],
                            [[0, 1, 2], [0, 2, 3]], process=False)
    tracer = Tracer(trimesh.util.concatenate([sphere, plane]))
    shell = tracer.options.shell_thickness * tracer.scale
    cam = _ortho(eye=(0.0, 0.0, 3.0), half=0.9)
    layers = tracer.trace(cam)
    ref = trace(sphere, cam)
    o, _ = cam.rays()
    rho = np.hypot(o[:, 0], o[:, 1]).reshape(cam.height, cam.width)
    inside = rho < 0.47  # where the sheet (z = 0.1) lies inside the sphere
    # inside the sphere the sheet adds nothing; outside it is one shell (and flagged)
    np.testing.assert_allclose(layers.thickness[inside], ref.thickness[inside], atol=1e-6)
    out = layers.mask & ~ref.mask
    np.testing.assert_allclose(layers.thickness[out], shell, rtol=1e-6)
    assert layers.unresolved[out].all() and layers.unresolved[inside].all()


@pytest.mark.parametrize("shell_thickness", [0.0, 0.005])
def test_shell_thickness_option(shell_thickness):
    sheet = trimesh.Trimesh([[-1, -1, 0], [1, -1, 0], [1, 1, 0]], [[0, 1, 2]], process=False)
    tracer = Tracer(sheet, TraceOptions(shell_thickness=shell_thickness))
    layers = tracer.trace(_ortho(16, 1.0))
    assert layers.mask.any()
    np.testing.assert_allclose(layers.thickness[layers.mask], shell_thickness * tracer.scale,
                               rtol=1e-6)


def test_decimation_fins_and_collapsed_faces_keep_a_scan_solid():
    # decimated scans (e.g. YCB's 025_mug) carry zero-volume fins: a face plus its reverse,
    # next to collapsed faces with a repeated vertex; the body must stay a closed solid
    sphere = _sphere()
    f = np.array(sphere.faces)
    a, b, c = f[10]
    d = int(np.argmin(sphere.vertices @ sphere.vertices[a]))  # the opposite pole: the fin
    fins = np.array([[a, b, d], [b, a, d]])  # cuts through the whole ball if it were kept
    collapsed = np.array([[a, a, b], [c, c, a]])
    mesh = trimesh.Trimesh(sphere.vertices, np.vstack([f, fins, collapsed]), process=False)
    assert not mesh.is_watertight
    tracer = Tracer(mesh)
    assert tracer.info["solid_bodies"] == 1 and tracer.info["fins_dropped"] >= 1
    cam = _ortho(eye=(1.0, 2.0, 2.0))
    np.testing.assert_allclose(tracer.trace(cam).thickness, trace(sphere, cam).thickness,
                               atol=1e-6)
    # a double-sided sheet (every face with its reverse) stays a sheet
    sheet = trimesh.Trimesh([[-1, -1, 0], [1, -1, 0], [1, 1, 0]], [[0, 1, 2], [1, 0, 2]],
                            process=False)
    t2 = Tracer(sheet)
    assert t2.info["shell_bodies"] == 1 and t2.trace(_ortho(16, 1.0)).mask.any()


@pytest.mark.parametrize("shift", [0.0, 0.2])
def test_convex_parts_touching_or_crossing_are_not_one_convex_solid(shift):
    """Two convex spheres sharing a vertex (one body, every edge convex) or passing through
    each other: the convex shortcut (one backward cast per ray) would count the gap between
    them as material; the result must equal the general loop's."""
    a = trimesh.creation.icosphere(3, radius=0.5)
    p = a.vertices[np.argmax(a.vertices[:, 0])]
    # b = a mirrored about the plane x = p.x (+ a shift): at shift 0 they share vertex p
    v = a.vertices * [-1.0, 1.0, 1.0] + [2 * p[0] - shift, 0.0, 0.0]
    b = trimesh.Trimesh(v, a.faces[:, ::-1], process=False)
    m = trimesh.util.concatenate([a, b])
    m.merge_vertices()
    assert len(m.vertices) == 2 * len(a.vertices) - (1 if shift == 0 else 0)
    c = (m.bounds[0] + m.bounds[1]) / 2
    cam = Camera.orthographic(128, 128, 1.2, 1.2, look_at(c + [0, 0.013, 4], c))
    fast = Tracer(m).trace(cam)
    ref = Tracer(m, TraceOptions(convex_shortcut=False)).trace(cam)
    assert Tracer(m).info["convex"] == 0
    np.testing.assert_allclose(fast.thickness, ref.thickness, atol=1e-5)
    # the volume identity: the union of the two (their overlap counted once)
    got = float(fast.thickness.astype(np.float64).sum()) * (2.4 / 128) ** 2
    if shift == 0:
        assert got == pytest.approx(2 * a.volume, rel=0.02)
    else:
        assert got < 2 * a.volume * 0.99  # the lens where they overlap counts once


def test_convex_edges_alone_do_not_make_one_convex_solid():
    """trimesh's edge test calls two spheres sharing a vertex convex; the shortcut also
    needs the topology of a sphere."""
    from render._intervals import _sphere_topology

    a = trimesh.creation.icosphere(2, radius=0.5)
    p = a.vertices[np.argmax(a.vertices[:, 0])]
    b = trimesh.Trimesh(a.vertices * [-1.0, 1.0, 1.0] + [2 * p[0], 0.0, 0.0], a.faces[:, ::-1],
                        process=False)
    m = trimesh.util.concatenate([a, b])
    m.merge_vertices()
    assert m.is_convex  # what trimesh says
    assert _sphere_topology(np.asarray(a.faces)) and not _sphere_topology(np.asarray(m.faces))


def _contact_by_definition(vertices, faces, tol_normal=1e-3, tol_offset=1e-4):
    """Contact faces straight from their definition (render._intervals.contact_faces): per
    grid (shift 0 and 1/2 cell), faces grouped by their exact rounded plane (canonical unit
    normal in cells of ``tol_normal``, offset in cells of ``tol_offset`` x size, as tuples,
    no hash); a face is a contact face when its group holds both orientations."""
    v = np.asarray(vertices, np.float64)
    size = float(np.ptp(v, axis=0).max())
    out = np.zeros(len(faces), np.int8)
    planes = []
    for i, f in enumerate(np.asarray(faces)):
        n = np.cross(v[f[1]] - v[f[0]], v[f[2]] - v[f[0]])
        n = n / np.linalg.norm(n)
        q = np.round(n / tol_normal)
        s = 1 if q[np.flatnonzero(q)[0]] > 0 else -1
        planes.append((i, s, n * s / tol_normal, float(n @ v[f[0]]) * s / (tol_offset * size)))
    for shift in (0.0, 0.5):
        groups = {}
        for i, s, cn, cd in planes:
            key = tuple(np.floor(cn + shift).astype(int)) + (int(np.floor(cd + shift)),)
            groups.setdefault(key, []).append((i, s))
        for members in groups.values():
            if len({s for _, s in members}) == 2:
                for i, s in members:
                    out[i] = s
    return out


@pytest.mark.parametrize("case", ["two boxes", "three boxes, other triangulations",
                                  "boxes apart", "sphere"])
def test_contact_faces_match_their_definition(case):
    from render._intervals import contact_faces

    a = trimesh.creation.box([1.0, 1.0, 1.0])
    if case == "sphere":
        m = trimesh.creation.icosphere(3)
    elif case == "boxes apart":
        b = trimesh.creation.box([1.0, 1.0, 1.0])
        b.apply_translation([1.5, 0.2, 0.0])
        m = trimesh.util.concatenate([a, b])
    else:
        b = trimesh.creation.box([1.0, 1.0, 1.0])
        b.apply_translation([1.0, 0.0, 0.0])
        parts = [a, b]
        if case.startswith("three"):
            c = trimesh.creation.box([2.0, 1.0, 1.0]).subdivide()
            c.apply_translation([0.5, 1.0, 0.0])
            parts.append(c)
        m = trimesh.util.concatenate(parts)
    v = np.asarray(m.vertices, np.float32)
    f = np.asarray(m.faces, np.int32)
    want = _contact_by_definition(v, f)
    got = contact_faces(v, f, np.ones(len(f), bool))
    if not want.any():
        assert got is None
    else:
        assert got is not None and got.dtype == np.int8
        np.testing.assert_array_equal(got, want)
        # touching boxes: the two (or four) coincident squares, each a contact face
        assert np.count_nonzero(got) >= 4
    # the solid mask restricts the candidates: no solid face, no contact
    assert contact_faces(v, f, np.zeros(len(f), bool)) is None


def test_membership_by_low_bit_table_is_exact():
    # render._intervals._in_sorted (the contact planes' set tests): keys that share their
    # low bits with a value (let through by the table) but differ above them are not
    # members; the same answer as np.isin on random, colliding and negative keys
    from render._intervals import _in_sorted

    rng = np.random.default_rng(3)
    values = np.unique(rng.integers(-2 ** 62, 2 ** 62, 300))
    shifted = values + (np.int64(1) << 40)  # same low 22 bits, never a member
    key = np.concatenate([rng.integers(-2 ** 62, 2 ** 62, 5000), values[::3], shifted,
                          -values[::5]])
    got = _in_sorted(key, values)
    np.testing.assert_array_equal(got, np.isin(key, values))
    assert got.sum() >= len(values[::3]) and not got[5000 + len(values[::3]):][:300].any()
    assert not _in_sorted(key, values[:0]).any()
    assert not _in_sorted(key[:0], values).size
    # many values (a table of 2**22 entries): still exact
    big = np.unique(rng.integers(-2 ** 62, 2 ** 62, 600000))
    key = np.concatenate([big[::7], big[::11] + (np.int64(1) << 50),
                          rng.integers(-2 ** 62, 2 ** 62, 10000)])
    np.testing.assert_array_equal(_in_sorted(key, big), np.isin(key, big))


def test_convexity_certificate_on_a_subset_agrees_with_all_vertices():
    # render._intervals._above_sampled_planes looks at every 64th vertex first: the same
    # verdict as the test of every vertex, on convex meshes (no vertex above: both False),
    # a dented one (a vertex far above a face plane among the subset) and one where the only
    # offending vertex is not among the subset
    from render._intervals import _above_sampled_planes

    def every_vertex(v, f, height):
        tri = v[f[np.unique(np.linspace(0, len(f) - 1, 16).astype(np.int64))]]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n = n / np.linalg.norm(n, axis=1, keepdims=True)
        return bool(max(((v - t[0]) @ nn).max() for t, nn in zip(tri, n)) > height)

    s = trimesh.creation.icosphere(4)
    v, f = np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)
    cases = [(v, f)]
    dented = v.copy()
    dented[::64] *= 1.2  # bumps at the subset's vertices
    cases.append((dented, f))
    # one bump above the first sampled face's plane, at a vertex not among every 64th
    # one nor of a sampled face: only the test of every vertex finds it
    sampled = f[np.unique(np.linspace(0, len(f) - 1, 16).astype(np.int64))]
    n0 = np.cross(*(v[sampled[0, 1:]] - v[sampled[0, 0]]))
    cand = np.setdiff1d(np.arange(len(v)), np.union1d(sampled, np.arange(0, len(v), 64)))
    lone = v.copy()
    lone[cand[np.argmax(v[cand] @ n0)]] *= 1.2
    cases.append((lone, f))
    verdicts = []
    for vv, ff in cases:
        want = every_vertex(vv, ff, 1e-3)
        assert _above_sampled_planes(vv, ff, 1e-3) == want
        verdicts.append(want)
    assert verdicts == [False, True, True]
