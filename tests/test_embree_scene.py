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
