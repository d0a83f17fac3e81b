"""The on-disk cache of prepared meshes: identical arrays, invalidation, atomicity."""

import multiprocessing
import os
import sys
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest
import trimesh

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from test_meshes import texture_image, textured_obj, two_material_obj, ycb_stl  # noqa: E402

from thickgen.cache import MeshCache, file_fingerprint  # noqa: E402
from thickgen.meshes import PrepareOptions, load_mesh_file  # noqa: E402
from thickgen.sources import open_source  # noqa: E402


def assert_same(a, b):
    """Every array, material and texture of two LoadedMesh objects is identical."""
    for x, y in [(a.trace_mesh.vertices, b.trace_mesh.vertices),
                 (a.trace_mesh.faces, b.trace_mesh.faces), (a.transform, b.transform),
                 (a.mesh.vertices, b.mesh.vertices), (a.mesh.faces, b.mesh.faces),
                 (a.mesh.vertex_normals, b.mesh.vertex_normals)]:
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and np.array_equal(x, y)
    assert a.scale == b.scale and a.stats == b.stats
    assert a.mesh.visual.kind == b.mesh.visual.kind
    if a.mesh.visual.kind == "vertex":
        assert np.array_equal(a.mesh.visual.vertex_colors, b.mesh.visual.vertex_colors)
    assert len(a.render_meshes) == len(b.render_meshes)
    for p, q in zip(a.render_meshes, b.render_meshes):
        assert np.array_equal(p.vertices, q.vertices) and np.array_equal(p.faces, q.faces)
        assert np.array_equal(p.vertex_normals, q.vertex_normals)
        assert p.visual.kind == q.visual.kind and p.metadata == q.metadata
        if isinstance(p.visual, trimesh.visual.TextureVisuals):
            assert (p.visual.uv is None) == (q.visual.uv is None)
            if p.visual.uv is not None:
                assert np.array_equal(p.visual.uv, q.visual.uv)
            m, n = p.visual.material, q.visual.material
            assert m.name == n.name and np.array_equal(m.baseColorFactor, n.baseColorFactor)
            assert (m.metallicFactor, m.roughnessFactor, m.doubleSided, m.alphaMode) == \
                   (n.metallicFactor, n.roughnessFactor, n.doubleSided, n.alphaMode)
            assert (m.baseColorTexture is None) == (n.baseColorTexture is None)
            if m.baseColorTexture is not None:
                assert m.baseColorTexture.mode == n.baseColorTexture.mode
                assert np.array_equal(np.asarray(m.baseColorTexture),
                                      np.asarray(n.baseColorTexture))
        elif p.visual.kind == "vertex":
            assert np.array_equal(p.visual.vertex_colors, q.visual.vertex_colors)


def _colour_ply(path):
    m = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(0)
    m.visual.vertex_colors = rng.integers(0, 256, (len(m.vertices), 4), dtype=np.uint8)
    path.write_bytes(m.export(file_type="ply"))
    return str(path)


@pytest.mark.parametrize("kind", ["textured", "two_materials", "scan", "vertex_colours"])
def test_cached_and_uncached_loads_are_identical(tmp_path, kind):
    path = {"textured": lambda: textured_obj(str(tmp_path / "t"), tex_ref="../images/t.png",
                                             tex_file=os.path.join("..", "images", "t.png")),
            "two_materials": lambda: two_material_obj(str(tmp_path / "m")),
            "scan": lambda: ycb_stl("025_mug"),
            "vertex_colours": lambda: _colour_ply(tmp_path / "c.ply")}[kind]()
    opts = PrepareOptions()
    cache = MeshCache(tmp_path / "cache")
    plain = load_mesh_file(path, options=opts)
    first = cache.get_or_create(path, opts.key(), lambda: load_mesh_file(path, options=opts))
    assert cache.misses == 1 and cache.report().entries == 1

    def must_not_run():
        raise AssertionError("cache miss")

    second = MeshCache(tmp_path / "cache").get_or_create(path, opts.key(), must_not_run)
    assert_same(plain, first)
    assert_same(plain, second)


def test_keys_follow_options_and_file_content(tmp_path):
    obj = textured_obj(str(tmp_path / "a"))
    cache = MeshCache(tmp_path / "cache")
    k1 = cache.key(obj, PrepareOptions().key())
    assert k1 == MeshCache(tmp_path / "elsewhere").key(obj, PrepareOptions().key())
    assert k1 != cache.key(obj, PrepareOptions(max_faces=100).key())
    assert k1 != cache.key(obj, PrepareOptions().key(), extra={"axes": "z_up"})
    before = file_fingerprint(obj)
    with open(obj, "a") as f:
        f.write("# touched\n")
    assert file_fingerprint(obj) != before and cache.key(obj, PrepareOptions().key()) != k1
    assert MeshCache(tmp_path / "c2", fingerprint="stat").key(obj, {}).isalnum()
    with pytest.raises(ValueError):
        MeshCache(tmp_path, fingerprint="guess")


def test_cache_keys_derive_from_the_options_and_stay_stable(tmp_path):
    """``PrepareOptions.key()`` lists every field but ``timeout_s`` (a new option joins the key
    by itself), and the keys are those of the hand-written list it replaced: cache entries
    written before stay valid (the hashes were computed with that code)."""
    import dataclasses

    path = tmp_path / "m.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    cache = MeshCache(tmp_path / "c")
    other = PrepareOptions(max_faces=100, face_limit="simplify", missing_mtl="error",
                           nonfinite="drop", max_texture_size=None, timeout_s=5,
                           remove_duplicate_faces=True, strict_materials=True)
    # the default max_texture_size became None (textures are shrunk once, to the renderer's
    # limit): entries made with the old default 4096 held textures over 4096 px shrunk
    # another way, so the default keys changed on purpose; keys of explicit options did not
    assert cache.key(str(path), PrepareOptions().key()) == \
        "952268022335dbb5f3de107380578f3f0b84221e4fb3e4e2d6b8e07f543ce01f"
    assert cache.key(str(path), PrepareOptions().key(), extra={"axes": "z_up"}) == \
        "12b37d4a245d4a6d13ba763147a1a047c79108cbab75e7a2578040da2336c650"
    assert cache.key(str(path), other.key()) == \
        "96bc3d334ff5d6a0d09557012bfd0ceabc1fb38059509b18b91a2921c1b0612a"
    assert PrepareOptions(timeout_s=1).key() == PrepareOptions().key()
    names = {f.name for f in dataclasses.fields(PrepareOptions)} - {"timeout_s"}
    assert set(PrepareOptions().key()) == names

    @dataclasses.dataclass(frozen=True)
    class MoreOptions(PrepareOptions):
        weld_tolerance: float = 0.0

    assert MoreOptions(weld_tolerance=1e-3).key() != MoreOptions().key()


def test_changed_texture_rebuilds_the_entry(tmp_path):
    obj = textured_obj(str(tmp_path / "m"), image=texture_image(1))
    cache = MeshCache(tmp_path / "cache")
    opts = PrepareOptions()
    old = cache.get_or_create(obj, opts.key(), lambda: load_mesh_file(obj, options=opts))
    texture_image(2).save(str(tmp_path / "m" / "tex.png"))  # the OBJ itself is unchanged
    new = cache.get_or_create(obj, opts.key(), lambda: load_mesh_file(obj, options=opts))
    assert cache.misses == 2 and cache.report().entries == 1
    img = np.asarray(new.render_meshes[0].visual.material.baseColorTexture)
    assert np.array_equal(img, np.asarray(texture_image(2)))
    old_img = np.asarray(old.render_meshes[0].visual.material.baseColorTexture)
    assert not np.array_equal(img, old_img)


def test_corrupt_entry_is_removed_and_rebuilt(tmp_path):
    path = ycb_stl("013_apple")
    cache = MeshCache(tmp_path / "cache")
    opts = PrepareOptions()
    ref = cache.get_or_create(path, opts.key(), lambda: load_mesh_file(path, options=opts))
    entry = cache.entry_path(cache.key(path, opts.key()))
    with open(entry, "r+b") as f:
        f.truncate(os.path.getsize(entry) // 2)
    assert cache.get(cache.key(path, opts.key())) is None and not os.path.exists(entry)
    again = cache.get_or_create(path, opts.key(), lambda: load_mesh_file(path, options=opts))
    assert_same(ref, again)
    assert os.path.exists(entry) and cache.misses == 2  # rebuilt and written back


def _load_in_worker(args):
    root, cache_dir = args
    src = open_source(f"meshes:{root}", cache=cache_dir)
    out = src.load("parts_two")
    return out.trace_mesh.vertices.copy(), out.trace_mesh.faces.copy()


def test_concurrent_workers_share_one_entry(tmp_path):
    two_material_obj(str(tmp_path / "data" / "parts"))
    cache_dir = str(tmp_path / "cache")
    ctx = multiprocessing.get_context("fork") if hasattr(os, "fork") else None
    with ProcessPoolExecutor(4, mp_context=ctx) as pool:
        results = list(pool.map(_load_in_worker, [(str(tmp_path / "data"), cache_dir)] * 8))
    for v, f in results[1:]:
        assert np.array_equal(v, results[0][0]) and np.array_equal(f, results[0][1])
    report = MeshCache(cache_dir).report()
    assert report.entries == 1 and report.temporary == 0 and report.bytes > 0
    src = open_source(f"meshes:{tmp_path / 'data'}", cache=cache_dir)
    assert_same(src.load("parts_two"), open_source(f"meshes:{tmp_path / 'data'}").load("parts_two"))
    assert src.cache.hits == 1


def test_report_and_clear(tmp_path):
    cache = MeshCache(tmp_path / "cache")
    assert cache.report().entries == 0 and cache.clear() == 0
    opts = PrepareOptions()
    for name in ("013_apple", "014_lemon"):
        p = ycb_stl(name)
        cache.get_or_create(p, opts.key(), lambda p=p: load_mesh_file(p, options=opts))
    rep = cache.report()
    assert rep.entries == 2 and rep.bytes > 2 * 16384 * 3 * 8 and "2 entries" in str(rep)
    assert cache.clear() == 2 and cache.report().entries == 0


def test_cache_keeps_what_a_first_render_would_derive(tmp_path):
    """A cached model comes back with its render parts' face normals and cull test and the
    convex hull already in the trimesh caches (a model's first view recomputed them: ~0.2 s
    at 262k faces), equal to those of the uncached load; an entry written without them
    still loads, and they are then computed as before."""
    import zipfile

    from render.materials import CLOSED_OUTWARD_KEY, is_closed_outward

    path = two_material_obj(str(tmp_path / "m"))
    opts = PrepareOptions()
    plain = load_mesh_file(path, options=opts)
    cache = MeshCache(tmp_path / "cache")
    cache.get_or_create(path, opts.key(), lambda: load_mesh_file(path, options=opts))
    again = MeshCache(tmp_path / "cache").get_or_create(path, opts.key(), None)
    assert len(again.render_meshes) == 2
    for p, q in zip(plain.render_meshes, again.render_meshes):
        assert "face_normals" in q._cache.cache and CLOSED_OUTWARD_KEY in q._cache.cache
        assert np.array_equal(p.face_normals, q.face_normals)
        assert q._cache[CLOSED_OUTWARD_KEY] == is_closed_outward(p.copy())
    assert "convex_hull" in again.mesh._cache.cache
    assert np.array_equal(again.mesh.convex_hull.vertices, plain.mesh.convex_hull.vertices)
    # an entry without the derived arrays (as written before): loads, derives them anew
    entry = cache.entry_path(cache.key(path, opts.key()))
    with np.load(entry) as z:
        old = {k: z[k] for k in z.files if "face_normals" not in k and "hull" not in k}
    np.savez(entry, **old)
    with zipfile.ZipFile(entry) as zf:
        assert not any("hull" in n for n in zf.namelist())
    old_load = MeshCache(tmp_path / "cache").get_or_create(path, opts.key(), None)
    assert "convex_hull" not in old_load.mesh._cache.cache
    assert np.array_equal(old_load.mesh.convex_hull.vertices, plain.mesh.convex_hull.vertices)
    for p, q in zip(plain.render_meshes, old_load.render_meshes):
        assert np.array_equal(p.face_normals, q.face_normals)
