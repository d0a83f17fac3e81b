"""render._embree: Embree scenes filled straight into Embree's buffers must be the very
scenes embreex's TriangleMesh builds (the same hits, bit for bit)."""

import os

import numpy as np
import pytest
import trimesh
from embreex import rtcore, rtcore_scene
from embreex.mesh_construction import TriangleMesh

from render import _embree
from render._embree import embree_scene


def _reference(vertices, faces, robust=True):
    scene = rtcore_scene.EmbreeScene(robust=robust)
    TriangleMesh(scene, np.ascontiguousarray(vertices, np.float32),
                 np.ascontiguousarray(faces, np.int32))
    return scene


def _meshes():
    rng = np.random.default_rng(5)
    bumpy = trimesh.creation.icosphere(4)
    bumpy.vertices *= 1 + 0.05 * np.sin(7 * bumpy.vertices[:, :1])
    soup_v = rng.normal(size=(600, 3))
    soup_f = rng.integers(0, 600, size=(400, 3))  # random triangles, some degenerate
    return [("icosphere", trimesh.creation.icosphere(2).vertices,
             trimesh.creation.icosphere(2).faces),
            ("bumpy", bumpy.vertices, bumpy.faces),
            ("soup", soup_v, soup_f),
            ("one triangle", np.eye(3), np.array([[0, 1, 2]]))]


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"),
                    reason="the direct path finds Embree among the mapped files (Linux)")
def test_the_direct_path_is_taken():
    lib = _embree._library()
    assert lib is not None
    device = rtcore.EmbreeDevice()
    scene = rtcore_scene.EmbreeScene(device)
    handles = _embree._handles(lib, scene, device)
    assert handles is not None and all(handles)
    # the scene of a device built elsewhere is refused (its device pointer differs)
    assert _embree._handles(lib, scene, rtcore.EmbreeDevice()) is None


@pytest.mark.parametrize("robust", [True, False])
@pytest.mark.parametrize("case", range(4))
def test_same_hits_as_trianglemesh(case, robust):
    name, v, f = _meshes()[case]
    rng = np.random.default_rng(case)
    centre = v.mean(axis=0)
    org = (centre + rng.normal(size=(4000, 3)) * 3).astype(np.float32)
    target = centre + rng.normal(size=(4000, 3)) * 0.5
    d = (target - org) / np.linalg.norm(target - org, axis=1, keepdims=True)
    d = d.astype(np.float32)
    got = embree_scene(v, f, robust).run(org, d, output=1)
    ref = _reference(v, f, robust).run(org, d, output=1)
    assert (ref["primID"] >= 0).sum() > 100, name
    for key in ("primID", "geomID", "tfar", "u", "v", "Ng"):
        np.testing.assert_array_equal(got[key], ref[key], err_msg=f"{name}: {key}")


def test_bad_input_is_refused_with_a_clear_error():
    v = np.eye(3)
    with pytest.raises(ValueError, match="out of range"):
        embree_scene(v, np.array([[0, 1, 3]]))
    with pytest.raises(ValueError, match="out of range"):
        embree_scene(v, np.array([[0, -1, 2]]))
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        embree_scene(v[:, :2], np.array([[0, 1, 2]]))


def _rays(centre, n, seed):
    rng = np.random.default_rng(seed)
    org = (centre + rng.normal(size=(n, 3)) * 3).astype(np.float32)
    target = centre + rng.normal(size=(n, 3)) * 0.5
    d = (target - org) / np.linalg.norm(target - org, axis=1, keepdims=True)
    return org, d.astype(np.float32)


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"),
                    reason="the direct path finds Embree among the mapped files (Linux)")
def test_an_extended_scene_hits_as_one_scene_of_all_faces():
    """The inside judgement's scene of an open sphere, the closing fan added after it was
    used (render.Tracer's shared scene): the hits of one scene of all the faces, bit for
    bit, primitive ids numbered on."""
    sphere = trimesh.creation.icosphere(4)
    keep = sphere.triangles_center[:, 2] < 0.9
    v, f = sphere.vertices, sphere.faces[keep]
    # a fan to the cap's centre closing the opening (its faces follow the sphere's)
    from render._inside import unbalanced_edges
    edges = unbalanced_edges(f, len(v))
    apex = np.vstack([v, [[0.0, 0.0, 0.95]]])
    fan = np.column_stack([np.full(len(edges), len(v)), edges[:, 1], edges[:, 0]])
    org, d = _rays(np.zeros(3), 6000, 3)
    scene = _embree.extendable_scene(apex, f)
    first = scene.run(org, d, output=1)  # used (committed) before the fan is added
    one = embree_scene(apex, f).run(org, d, output=1)
    for key in ("primID", "tfar", "u", "v", "Ng"):
        np.testing.assert_array_equal(first[key], one[key], err_msg=key)
    assert scene.extend(apex, fan) and scene.num_faces == len(f) + len(fan)
    got = scene.run(org, d, output=1)
    ref = embree_scene(apex, np.vstack([f, fan])).run(org, d, output=1)
    on_fan = ref["primID"] >= len(f)
    assert on_fan.sum() > 100 and (ref["primID"] < 0).sum() > 100
    for key in ("primID", "tfar", "u", "v", "Ng"):
        np.testing.assert_array_equal(got[key], ref[key], err_msg=key)
    np.testing.assert_array_equal(scene.run(org, d), ref["primID"])


def test_a_tracer_casts_into_the_judgements_scene_with_the_same_layers():
    """An open sphere judged not solid (no faces added after the judgement): the tracer
    casts into the inside judgement's scene (one BVH, not two) and traces what a scene
    built anew traces; with closing fans added (a smaller cap cut off) it casts into the
    judgement's scene extended by the fans, again with the layers of a scene built anew."""
    from render import Tracer
    from render._embree import ExtendableScene
    from render.camera import Camera, look_at

    sphere = trimesh.creation.icosphere(4)
    mesh = trimesh.Trimesh(sphere.vertices, sphere.faces[sphere.triangles_center[:, 2] < 0.9])
    shared, fresh = Tracer(mesh), Tracer(mesh)
    assert shared._prepared.judged is not None
    fresh._prepared.judged = None  # builds a scene of all the faces, as before
    cam = Camera.orthographic(64, 64, 1.1, 1.1, look_at([0.3, -0.2, 3.0], [0, 0, 0]))
    a, b = shared.trace(cam), fresh.trace(cam)
    assert isinstance(shared._scene, ExtendableScene) and shared._prepared.judged is None
    assert not isinstance(fresh._scene, ExtendableScene)
    assert shared._scene.num_faces == len(shared._prepared.faces)
    for key in ("thickness", "extent", "depth", "hits", "unresolved"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
    assert a.hits.max() == 2 and (a.hits > 0).sum() > 1000  # the shell's two walls
    closed = Tracer(trimesh.Trimesh(sphere.vertices,
                                    sphere.faces[sphere.triangles_center[:, 2] < 0.97]))
    filled = trimesh.Trimesh(sphere.vertices, sphere.faces[sphere.triangles_center[:, 2] < 0.97])
    closed, anew = Tracer(filled), Tracer(filled)
    assert closed.info["winding_filled_bodies"] == 1
    assert closed._prepared.judged.num_faces == len(closed._prepared.faces)
    anew._prepared.judged = None
    a, b = closed.trace(cam), anew.trace(cam)
    assert isinstance(closed._scene, ExtendableScene) and len(closed._scene._offsets) == 2
    assert not isinstance(anew._scene, ExtendableScene)
    for key in ("thickness", "extent", "depth", "hits", "unresolved"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
    assert abs(float(a.thickness.max()) - 2.0) < 0.02  # the solid ball
