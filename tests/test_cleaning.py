"""render.cleaning: the one implementation of vertex merging, bad-face removal, edge
analysis and bodies, checked against hand-counted ground truth and against trimesh."""
import os
import sys

import numpy as np
import pytest
import trimesh
from PIL import Image

sys.path.insert(0, os.path.dirname(__file__))
from test_meshes import textured_obj  # noqa: E402

from render.cleaning import (_UNION_FIND_EDGES, column_bounds, components,  # noqa: E402
                             duplicate_face_groups, duplicate_faces, edge_balance, edge_net,
                             edge_state, edge_uses, graph_labels, merge_by_position,
                             radius_about, repeated_vertex_faces, unique_rows)
from render.materials import MAX_TEXTURE_SIZE, part_look, shrink_texture  # noqa: E402
from thickgen.meshes import PrepareOptions, load_mesh_file, prepare_parts  # noqa: E402


def _box():
    b = trimesh.creation.box()
    return np.asarray(b.vertices, np.float64), np.asarray(b.faces, np.int64)


def test_merge_by_position_rejoins_a_soup():
    v, f = _box()
    soup_v, soup_f = v[f].reshape(-1, 3), np.arange(36).reshape(-1, 3)
    mv, mf = merge_by_position(soup_v, soup_f)
    assert len(mv) == 8
    # same corner positions, vertices in order of first occurrence
    assert np.array_equal(mv[mf], soup_v[soup_f])
    firsts = [int(np.flatnonzero((soup_v == p).all(1))[0]) for p in mv]
    assert firsts == sorted(firsts)
    # nothing to merge: the very same arrays come back
    assert merge_by_position(v, f)[0] is v


def test_repeated_and_duplicate_faces():
    f = np.array([[0, 1, 2], [2, 1, 0], [1, 2, 0], [0, 0, 3], [1, 2, 3], [3, 3, 3]])
    assert repeated_vertex_faces(f).tolist() == [False, False, False, True, False, True]
    good = f[~repeated_vertex_faces(f)]
    assert duplicate_faces(good).tolist() == [False, True, True, False]
    first, inverse = duplicate_face_groups(good)
    assert sorted(first.tolist()) == [0, 3] and inverse.tolist() == [0, 0, 0, 1]
    assert duplicate_face_groups(good[[0, 3]]) is None
    assert not duplicate_faces(good[[0, 3]]).any()


def test_edge_state_conflicts_match_trimesh_winding_and_counts_match_edge_net():
    """edge_state's per-face ``conflict`` is trimesh's is_winding_consistent (edges used
    exactly twice, in one direction), and its edge counts are edge_net's, on open and
    closed spheres with random shares of faces reversed (render._prepare skips trimesh's
    re-winding and re-uses these counts on that ground)."""
    rng = np.random.default_rng(3)
    s = trimesh.creation.icosphere(3)
    v = np.asarray(s.vertices, np.float64)
    for open_ in (False, True):
        f0 = np.asarray(s.faces, np.int64)
        if open_:
            f0 = f0[s.triangles_center[:, 2] < 0.8]
        for share in (0.0, 0.0, 0.01, 0.2):
            f = f0.copy()
            flip = rng.random(len(f)) < share
            f[flip] = f[flip][:, ::-1]
            bal, man, bnd, conflict, net = edge_state(f, len(v))
            assert [x.tolist() for x in (bal, man, bnd)] == \
                [x.tolist() for x in edge_balance(f, len(v))]
            tm = trimesh.Trimesh(v, f, process=False)
            assert (not conflict.any()) == tm.is_winding_consistent == (not flip.any())
            if net is None:  # the two-sort case: closed and consistently wound
                assert not open_ and not flip.any()
                continue
            assert all(np.array_equal(x, y) for x, y in zip(net, edge_net(f, len(v))))
            # the faces with a same-direction edge: a neighbour reversed and the other not
            adj = tm.face_adjacency
            cut = adj[flip[adj[:, 0]] != flip[adj[:, 1]]].reshape(-1)
            assert np.flatnonzero(conflict).tolist() == np.unique(cut).tolist()


def test_edge_uses_and_balance_of_box_variants():
    v, f = _box()
    uses, consistent = edge_uses(f, len(v))
    assert len(uses) == 18 and (uses == 2).all() and consistent
    bal, man, bnd = edge_balance(f, len(v))
    assert bal.all() and man.all() and not bnd.any()
    # one face removed: a triangular hole (3 open edges)
    uses, consistent = edge_uses(f[1:], len(v))
    assert (uses == 1).sum() == 3 and (uses == 2).sum() == 15 and consistent
    bal, man, bnd = edge_balance(f[1:], len(v))
    assert bnd.sum() == 3 and not bal.all() and man.all()
    # one face reversed: its three edges are used twice in one direction
    g = f.copy()
    g[0] = g[0][::-1]
    assert not edge_uses(g, len(v))[1]
    assert (~edge_balance(g, len(v))[0]).sum() >= 1
    # a face doubled: three edges used by three faces (non-manifold)
    uses, _ = edge_uses(np.vstack([f, f[:1]]), len(v))
    assert (uses == 3).sum() == 3
    open_uses = edge_uses(f[1:], len(v))[0]
    tm = trimesh.Trimesh(v, f[1:], process=False)
    assert open_uses.sum() == 33 and len(open_uses) == len(tm.edges_unique)


def test_components_and_unique_rows_match_trimesh():
    v, f = _box()
    two = np.vstack([f, f + 8, f[:4] + 16])  # two boxes and a strip on its own vertices
    body = components(two, 24 + 4)
    assert body.tolist() == [0] * 12 + [1] * 12 + [2] * 4
    rng = np.random.default_rng(0)
    for rows in (rng.integers(0, 5, (500, 3)), rng.integers(-2**40, 2**40, (300, 3))):
        rows = np.vstack([rows, rows[:50]])
        first, inverse = unique_rows(rows)
        tf, ti = trimesh.grouping.unique_rows(rows)
        assert np.array_equal(np.sort(first), np.sort(tf))
        assert np.array_equal(rows[first][inverse], rows)
        assert np.array_equal(first[inverse], tf[ti])


def test_trace_mesh_is_cleaned_by_the_tracers_functions():
    v, f = _box()
    soup = trimesh.Trimesh(v[f].reshape(-1, 3), np.vstack([np.arange(36).reshape(-1, 3),
                                                           [[0, 1, 2], [3, 3, 4]]]),
                           process=False)
    loaded = prepare_parts([soup], options=PrepareOptions(remove_duplicate_faces=True))
    s = loaded.stats
    assert (s["vertices"], s["faces"], s["watertight"], s["winding_consistent"]) == (8, 12, True, True)
    assert (s["degenerate_faces_removed"], s["duplicate_faces_removed"]) == (1, 1)
    tv = np.asarray(loaded.trace_mesh.vertices)
    assert merge_by_position(tv, np.asarray(loaded.trace_mesh.faces))[0] is tv


def test_textures_are_shrunk_once_at_the_renderers_limit(tmp_path):
    rng = np.random.default_rng(1)
    w, h = MAX_TEXTURE_SIZE + 300, 700
    rgba = rng.integers(0, 256, (h, w, 4), dtype=np.uint8)
    big = Image.fromarray(rgba, "RGBA")
    obj = textured_obj(str(tmp_path), image=big)
    loaded = load_mesh_file(obj)
    tex = loaded.render_meshes[0].visual.material.baseColorTexture
    want = big.convert("RGB").resize((MAX_TEXTURE_SIZE, round(h * MAX_TEXTURE_SIZE / w)),
                                     Image.BILINEAR)
    assert tex.size == want.size and np.array_equal(np.asarray(tex), np.asarray(want))
    # the renderer gets that very image: nothing is resized a second time
    look = part_look(loaded.render_meshes[0], None, (0.5, 0.5, 0.5))
    assert look.origin == "texture" and np.array_equal(np.asarray(look.image), np.asarray(want))
    # the fallback colour is the mean of the full-size texture
    mean = rgba[..., :3].reshape(-1, 3).mean(0)
    base = np.array([0.8, 0.4, 0.2]) * 255
    fb = np.asarray(loaded.render_meshes[0].metadata["fallback_color"][:3])
    assert np.abs(fb - mean * np.round(base) / 255.0).max() <= 0.5 + 1e-9
    # a smaller limit applies once too; larger ones are capped at the renderer's
    small = load_mesh_file(obj, options=PrepareOptions(max_texture_size=100))
    assert small.render_meshes[0].visual.material.baseColorTexture.size == (100, 30)
    assert shrink_texture(big, 10 * MAX_TEXTURE_SIZE).size == want.size
    assert shrink_texture(want) is want
    with pytest.raises(ValueError, match="max_texture_size"):
        PrepareOptions(max_texture_size=0)


def test_edge_state_of_an_open_consistently_wound_surface():
    # every directed edge used once, some without their reverse (a sphere with a cap cut
    # off): edge_state takes the path without grouping the edges; its results against a
    # plain count of the directed edges
    from collections import Counter

    s = trimesh.creation.icosphere(3)
    f = np.asarray(s.faces[s.triangles_center[:, 2] < 0.7], np.int64)
    bal, man, bnd, conf, (a, b, net) = edge_state(f, len(s.vertices))
    count = Counter(map(tuple, f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).tolist()))
    und = sorted({(min(u, v), max(u, v)) for u, v in count})
    np.testing.assert_array_equal(a, [u for u, _ in und])
    np.testing.assert_array_equal(b, [v for _, v in und])
    np.testing.assert_array_equal(net, [count[(u, v)] - count[(v, u)] for u, v in und])
    expect = np.array([[count[(v, u)] == 0 for u, v in zip(row, np.roll(row, -1))]
                       for row in f.tolist()])
    assert expect.sum() > 10
    np.testing.assert_array_equal(bnd, expect)
    np.testing.assert_array_equal(bal, ~expect.any(axis=1))
    assert man.all() and not conf.any()


def test_edge_state_of_an_open_surface_with_a_repeated_vertex_face():
    # the open path of edge_state finds boundary edges among the undirected codes: a face
    # with a repeated vertex adds an edge u -> u, its own reverse (not a boundary, not an
    # undirected edge); a second cap cut leaves two rims. Against a plain count.
    from collections import Counter

    s = trimesh.creation.icosphere(3)
    z = s.triangles_center[:, 2]
    f = np.asarray(s.faces[(z < 0.7) & (z > -0.8)], np.int64)
    u = f[0, 0]
    v = f[~(f == u).any(axis=1)][-1, 0]  # a vertex of a face not at u
    f = np.concatenate([f, [[u, u, v]]])  # u -> u, u -> v and v -> u (new: matched)
    bal, man, bnd, conf, (a, b, net) = edge_state(f, len(s.vertices))
    count = Counter(map(tuple, f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).tolist()))
    assert max(count.values()) == 1 and count[(u, u)] == 1
    und = sorted({(min(p, q), max(p, q)) for p, q in count if p != q})
    np.testing.assert_array_equal(a, [p for p, _ in und])
    np.testing.assert_array_equal(b, [q for _, q in und])
    np.testing.assert_array_equal(net, [count[(p, q)] - count[(q, p)] for p, q in und])
    expect = np.array([[count[(q, p)] == 0 for p, q in zip(row, np.roll(row, -1))]
                       for row in f.tolist()])
    assert expect.sum() > 20 and not expect[-1].any()
    np.testing.assert_array_equal(bnd, expect)
    np.testing.assert_array_equal(bal, ~expect.any(axis=1))
    assert man.all() and not conf.any()


def test_bounds_and_radius_column_by_column_are_the_row_values_bit_for_bit():
    # column_bounds and radius_about replace min(0)/max(0)/ptp and the row formula
    # sqrt(((v - c) ** 2).sum(axis=1).max()) in prepare and the tracer: the same bits
    rng = np.random.default_rng(5)
    for dtype in (np.float64, np.float32):
        v = (rng.normal(size=(20011, 3)) * [1.0, 1e-3, 1e3]).astype(dtype)
        lo, hi = column_bounds(v)
        np.testing.assert_array_equal(lo, v.min(axis=0))
        np.testing.assert_array_equal(hi, v.max(axis=0))
        c = 0.5 * (lo.astype(np.float64) + hi)
        want = float(np.sqrt(((v.astype(np.float64) - c) ** 2).sum(axis=1).max()))
        assert radius_about(v, c) == want


def test_graph_labels_are_scipys_components_numbered_by_lowest_node():
    # graph_labels (union-find up to _UNION_FIND_EDGES edges, scipy above) replaces
    # scipy's connected_components in components() and the stacked-face pass: the same
    # labels, whatever the edge order, isolated nodes, self-loops or repeated edges
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    def scipy_labels(a, b, n):
        g = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n, n))
        return connected_components(g, directed=False)[1]

    rng = np.random.default_rng(3)
    for t in range(400):
        n = int(rng.integers(1, 200))
        a, b = rng.integers(0, n, (2, int(rng.integers(0, 3 * n))))
        if t % 3 == 0:  # one path visiting the nodes in random order: the most rounds
            p = rng.permutation(n)
            a, b = p[:-1], p[1:]
        got = graph_labels(a, b, n)
        assert got.dtype == np.int64
        np.testing.assert_array_equal(got, scipy_labels(a, b, n))
    assert graph_labels([], [], 3).tolist() == [0, 1, 2]
    assert graph_labels([2, 2], [0, 2], 4).tolist() == [0, 1, 0, 2]
    # a mesh on either side of the union-find limit: components() as before
    for count in (40, 200):
        m = trimesh.creation.uv_sphere(count=[count, count])
        f = np.vstack([m.faces, m.faces + len(m.vertices)])
        a, b = f[:, :2].ravel(), f[:, 1:].ravel()
        assert (len(a) > _UNION_FIND_EDGES) == (count == 200)
        np.testing.assert_array_equal(graph_labels(a, b, 2 * len(m.vertices)),
                                      scipy_labels(a, b, 2 * len(m.vertices)))
        assert components(f, 2 * len(m.vertices)).tolist() == \
            [0] * len(m.faces) + [1] * len(m.faces)
