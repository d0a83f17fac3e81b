"""Overlapping closed parts sharing a face plane (V-HACD hulls along a flat side).

Three closed convex hulls of a cylinder's axis: the long one (32 sides) and two thin
slabs at its ends (24 and 40 sides), each bounded by one of its end planes. A ray along
the axis enters the long hull and the first slab through coincident faces of the same
orientation (triangulated differently); Embree returns one of them, so the winding counter
saw one entry, went to 0 at the slab's exit and lost the chord up to the second slab,
whose exit coincides with the long hull's: no clamped exit, no flag, −84 % on the axis
(the V-HACD decompositions of the stress corpus: −7.0 % on a box of 5 hulls). Ground
truth: the union's volume from manifold3d (tests/corpus.py)."""

import numpy as np
import pytest
import trimesh

from render import Camera, look_at
from render._intervals import plane_keys
from render._stacked import _patches, _plane_groups, stacked_faces
from render.raycast import TraceOptions, Tracer

from tests.corpus import union_volume

TOL = 0.02


def _prism(sections, z0, z1, r=0.5, turn=0.0):
    a = turn + 2 * np.pi * np.arange(sections) / sections
    ring = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
    pts = np.concatenate([np.c_[ring, np.full(sections, z0)], np.c_[ring, np.full(sections, z1)]])
    return trimesh.Trimesh(pts).convex_hull


def _hulls(rot):
    parts = [_prism(32, 0.0, 1.0), _prism(24, 0.0, 0.06, turn=0.1),
             _prism(40, 0.9, 1.0, turn=0.05)]
    for p in parts:
        p.apply_transform(rot)
    return parts


def _ortho_volume(tracer, mesh, direction):
    centre = mesh.bounds.mean(axis=0)
    radius = float(np.linalg.norm(mesh.vertices - centre, axis=1).max()) * 1.01
    d = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    up = np.cross(d, [0.3, 0.5, 0.8])
    cam = Camera.orthographic(160, 160, radius, radius, look_at(centre + 3 * radius * d,
                                                                   centre, up))
    layers = tracer.trace(cam)
    return float(layers.thickness.astype(np.float64).sum()) * cam.pixel_area_at(), layers


@pytest.mark.parametrize("seed", [0, 1])
def test_overlapping_hulls_sharing_end_planes_keep_the_union_volume(seed):
    rot = trimesh.transformations.random_rotation_matrix(np.random.default_rng(seed).random(3))
    parts = _hulls(rot)
    mesh = trimesh.util.concatenate(parts)
    volume = union_volume(parts)
    axis = rot[:3, :3] @ [0.0, 0.0, 1.0]
    tracer = Tracer(mesh)
    assert tracer.info["closed_bodies"] == 3 and tracer.info["stacked_faces"] > 0
    for direction in (axis, -axis, axis + 0.2 * np.cross(axis, [1.0, 0.0, 0.0])):
        got, layers = _ortho_volume(tracer, mesh, direction)
        assert got == pytest.approx(volume, rel=TOL), (got / volume - 1, tracer.info)
        # every ray's crossings matched: nothing left for the winding number to decide
        assert layers.num_unresolved <= 0.01 * layers.mask.sum()
    # threads split the rays: same bytes
    got1 = _ortho_volume(Tracer(mesh, TraceOptions(threads=2)), mesh, axis)[1].thickness
    np.testing.assert_array_equal(_ortho_volume(tracer, mesh, axis)[1].thickness, got1)


def _floor_boxes():
    """A unit box on the plane z = 0 and a box of side 0.5 on it turned by 45 degrees, the
    boxes of whose bottoms meet although the bottoms do not."""
    a = trimesh.creation.box(bounds=[[0, 0, 0], [1, 1, 1]]).subdivide()
    b = trimesh.creation.box(extents=(0.5, 0.5, 0.5)).subdivide().subdivide()
    b.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 4, [0, 0, 1]))
    b.apply_translation([1.3, 1.3, 0.25])
    return a, b


def test_coplanar_faces_of_separate_closed_surfaces_count_once():
    # two separate boxes standing on one plane, the second turned by 45 degrees, so that
    # the boxes of their bottoms meet although the bottoms do not: stacked, but each
    # crossing meets one of them; boxes apart along the plane are not even stacked
    a, b = _floor_boxes()
    far = trimesh.creation.box(bounds=[[1.5, 0, 0], [2.5, 1, 0.7]]).subdivide()
    for parts, volume, stacked in (([a, b], 1.125, True), ([a, far], 1.7, False)):
        mesh = trimesh.util.concatenate(parts)
        tracer = Tracer(mesh)
        assert (tracer.info["stacked_faces"] > 0) == stacked
        for direction in ((0, 0, 1), (0.2, 0.3, -1), (1, 0.1, 0.2)):
            got, layers = _ortho_volume(tracer, mesh, direction)
            assert got == pytest.approx(volume, rel=5e-3)
            assert layers.num_unresolved == 0


def test_one_closed_surface_has_no_stacked_faces():
    box = trimesh.creation.box().subdivide().subdivide()
    v, f = np.asarray(box.vertices, np.float32), np.asarray(box.faces, np.int32)
    assert stacked_faces(v, f, plane_keys(v, f, np.ones(len(f), bool))) is None
    hulls = trimesh.util.concatenate(_hulls(np.eye(4)))
    v, f = np.asarray(hulls.vertices, np.float32), np.asarray(hulls.faces, np.int32)
    st = stacked_faces(v, f, plane_keys(v, f, np.ones(len(f), bool)))
    # the two end planes, each with faces of two hulls
    assert st is not None and np.diff(st.gptr).tolist() == [2, 2]


@pytest.mark.slow
def test_vhacd_box_of_the_seed_1_draw_keeps_its_union_volume():
    # decomp_vhacd/002_box48 of the draw of seed 1 (view seed 2): 5 hulls of a box, the
    # end faces of several in one plane; one view was -7.0 %, 10-20 % of the rays
    # unresolved (docs/thickness.md, "V-HACD decompositions")
    from tests.corpus import corpus
    from tests.corpus_check import check_case, view_rng

    case = list(corpus(1, ["decomp_vhacd"], 3))[2]
    assert case.name == "decomp_vhacd/002_box48"
    r = check_case(case, view_rng(2, case.name), px=128, n_ortho=4, n_persp=1)
    assert r.ok, (r.failures, r.info)
    assert r.max_error < 0.002, r.max_error
    assert max(v.unresolved for v in r.views) < 0.01, [v.unresolved for v in r.views]


def _components(n, pairs):
    """Connected components of ``n`` nodes joined by ``pairs`` (a plain union-find): the
    label of each node is its component's lowest node."""
    parent = list(range(n))

    def root(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in pairs:
        ra, rb = root(int(a)), root(int(b))
        parent[max(ra, rb)] = min(ra, rb)
    return np.array([root(x) for x in range(n)])


@pytest.mark.parametrize("split", [0.0, 0.1, 1.0])
def test_plane_groups_are_the_components_of_equal_keys_on_either_grid(split):
    # keys from few values (many equal ones); the second grid equals the first except
    # for a share `split` of the faces (a plane one grid's rounding splits)
    rng = np.random.default_rng(7)
    k0 = rng.integers(0, 60, 300).astype(np.int64) * 1_000_003
    k1 = np.where(rng.random(300) < split, rng.integers(0, 60, 300) * 7_919, k0 + 1)
    n = len(k0)
    pairs = [(a, b) for a in range(n) for b in range(a + 1, n)
             if k0[a] == k0[b] or k1[a] == k1[b]]
    root = _components(n, pairs)
    size = np.bincount(root, minlength=n)
    grouped = np.flatnonzero(size[root] >= 2)
    at, grp = _plane_groups(k0, k1)
    # faces in groups of two or more, group by group in order of their first face
    firsts = np.unique(root[grouped])
    want_grp = np.searchsorted(firsts, root[grouped])
    order = np.lexsort((grouped, want_grp))
    np.testing.assert_array_equal(at, grouped[order])
    np.testing.assert_array_equal(grp, want_grp[order])
    assert _plane_groups(np.arange(5) * 3, np.arange(5) * 5) is None


def test_patches_are_the_faces_of_a_group_joined_across_an_edge():
    # a subdivided box, a second one touching it along a vertical edge (floors and tops in
    # its planes, joined at a vertex only) and a third overlapping it up to its top (two
    # coincident tops, triangulated differently): patches against a union-find of the
    # faces of one group sharing an edge; the packed sort and the lexsort (a vertex count
    # whose edge codes do not fit beside the face numbers) give the same
    a = trimesh.creation.box(bounds=[[0, 0, 0], [1, 1, 1]]).subdivide()
    b = trimesh.creation.box(bounds=[[1, 1, 0], [2, 2, 1]]).subdivide()
    c = trimesh.creation.box(bounds=[[0, 0, 0.2], [1, 1, 1]])
    mesh = trimesh.util.concatenate([a, b, c])
    mesh.merge_vertices()
    v, f = np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32)
    keys = plane_keys(v, f, np.ones(len(f), bool))
    at, grp = _plane_groups(*(k * 2 + (keys[1] > 0) for k in keys[2:]))
    idx = keys[0][at]
    fs = [set(f[i].tolist()) for i in idx]
    pairs = [(p, q) for p in range(len(idx)) for q in range(p + 1, len(idx))
             if grp[p] == grp[q] and len(fs[p] & fs[q]) >= 2]
    root = _components(len(idx), pairs)
    per_group = np.array([len(set(root[grp == g])) for g in grp])
    want = np.flatnonzero(per_group >= 2)
    assert len(want) and len(want) < len(idx)  # some groups of one patch, some of more
    for nv in (len(v), 2 ** 40):
        sel, patch = _patches(f, idx, nv, grp)
        np.testing.assert_array_equal(sel, want)
        # the same partition, patches numbered in order of their first face
        np.testing.assert_array_equal(np.unique(patch, return_inverse=True)[1],
                                      np.unique(root[want], return_inverse=True)[1])


def test_kept_patches_are_what_build_gives_for_their_faces():
    # two boxes stacked on one floor (their bottoms' boxes meet) and a third on it far
    # away (its bottom, a patch of the same group, meets neither): stacked_faces keeps the
    # first two patches by _kept, which must give what _build gives for their faces
    from render._stacked import _build

    a, b = _floor_boxes()
    far = trimesh.creation.box(bounds=[[4.0, 0, 0], [5.0, 1, 0.7]]).subdivide()
    mesh = trimesh.util.concatenate([a, b, far])
    v, f = np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32)
    keys = plane_keys(v, f, np.ones(len(f), bool))
    st = stacked_faces(v, f, keys)
    # the whole construction, then the faces of the patches kept
    idx, sign, *grids = keys
    at, grp = _plane_groups(*(key * np.int64(2) + (sign > 0) for key in grids))
    sel, patch = _patches(f, idx[at], len(v), grp)
    idx, grp = idx[at][sel], grp[sel]
    whole = _build(v, f, idx, grp, patch)
    # (the boxes' sides in the planes y = 0 and y = 1 are groups too)
    assert st is not None and 0 < len(st.patch_group) < len(whole.patch_group)
    keep = st.face_patch[idx] >= 0
    want = _build(v, f, idx[keep], grp[keep], patch[keep])
    for name in want.__dataclass_fields__:
        assert np.array_equal(getattr(st, name), getattr(want, name)), name
    # the far box's bottom is dropped, the other two kept
    bottom = (v[f][..., 2] == 0).all(axis=1)
    far_bottom = bottom & (v[f][..., 0] >= 4.0).all(axis=1)
    assert (whole.face_patch[far_bottom] >= 0).all() and (st.face_patch[far_bottom] < 0).all()
    assert (st.face_patch[bottom & ~far_bottom] >= 0).all()
