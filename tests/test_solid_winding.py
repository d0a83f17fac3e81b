"""The winding number of the solid faces from checked Embree lines (render._inside.
CappedWinding.on_lines, render.raycast._SolidWinding), which decides the rays with a clamped
exit without building libigl's hierarchy over every solid face."""

import os
import sys

import numpy as np
import trimesh

from render._inside import CappedWinding, WindingField
from render._prepare import SHELL, WSOLID
from render.raycast import Tracer

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "scripts"))
from bench_thickness import model_cameras, open_bumpy_sphere  # noqa: E402


def test_lines_give_the_exact_winding_number_of_nested_closed_spheres():
    # two concentric closed spheres of the same orientation: w = 2 inside the inner one,
    # 1 between them, 0 outside (exactly: integer counts of crossings)
    outer = trimesh.creation.icosphere(3, radius=1.0)
    inner = trimesh.creation.icosphere(3, radius=0.5)
    mesh = trimesh.util.concatenate([outer, inner])
    field = CappedWinding(mesh.vertices, mesh.faces, step=1e-6)
    assert len(field.caps) == 0
    rng = np.random.default_rng(0)
    d = rng.normal(size=(600, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = np.concatenate([rng.uniform(0, 0.45, 200), rng.uniform(0.55, 0.95, 200),
                        rng.uniform(1.05, 2.0, 200)])
    w, ok = field.on_lines(d * r[:, None])
    assert ok.all()
    np.testing.assert_array_equal(w, np.repeat([2.0, 1.0, 0.0], 200))


def _exact_winding(vertices, faces, points):
    """Generalised winding number by the solid angles of all triangles (Van Oosterom and
    Strackee 1983), point by point."""
    tri = np.asarray(vertices, np.float64)[faces]
    out = np.zeros(len(points))
    for i, q in enumerate(points):
        a, b, c = tri[:, 0] - q, tri[:, 1] - q, tri[:, 2] - q
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        det = np.einsum("ij,ij->i", a, np.cross(b, c))
        dot = lambda x, y: np.einsum("ij,ij->i", x, y)  # noqa: E731
        den = la * lb * lc + dot(a, b) * lc + dot(a, c) * lb + dot(b, c) * la
        out[i] = np.arctan2(det, den).sum() / (2 * np.pi)
    return out


def test_lines_of_an_open_surface_are_capped():
    # a sphere with a cap cut off: the lines count the sphere and the fan closing it, the
    # fan's own winding number is subtracted (libigl on the few fan faces): the generalised
    # winding number of the open sphere (closer to the exact sum of solid angles than
    # libigl's approximation over all its faces: 5e-4 against 2e-3 here)
    s = trimesh.creation.icosphere(4, radius=1.0)
    f = s.faces[s.triangles_center[:, 2] < 0.8]
    field = CappedWinding(s.vertices, f, step=1e-6)
    assert len(field.caps) > 10
    rng = np.random.default_rng(1)
    p = rng.uniform(-1.2, 1.2, size=(400, 3))
    w, ok = field.on_lines(p)
    assert ok.all()
    ref = _exact_winding(s.vertices, f, p)
    assert np.abs(w - ref).max() < 1e-3
    assert (np.abs(ref - 0.5) < 0.2).sum() > 5  # points where w is far from an integer


def test_lines_crossing_coincident_faces_are_not_taken():
    # boxes touching face to face (coincident faces of opposite orientation, triangulated
    # differently): a line through the contact is returned one of the two faces, so its
    # count is off by one while its crossings may still sum to 0; the tracer's solid
    # winding number does not take such lines (libigl decides those points)
    a = trimesh.creation.box(bounds=[[0, 0, 0], [1, 1, 1]])
    b = trimesh.creation.box(bounds=[[1, 0, 0], [2, 1, 1]]).subdivide()
    c = trimesh.creation.box(bounds=[[-1, 0, 0], [0, 1, 1]])
    tr = Tracer(trimesh.util.concatenate([a, b, c]))
    assert tr.info["contact_faces"] > 0
    sw = tr._winding_field(all_solid=True)
    rng = np.random.default_rng(2)
    p = rng.uniform([-0.95, 0.05, 0.05], [1.95, 0.95, 0.95], size=(600, 3))
    w_all, ok_all = sw._lines.on_lines(p)
    assert (ok_all & (w_all != 1)).sum() > 20  # unchecked lines would be wrong there
    w, ok = sw._lines.on_lines(p, reject=sw._coincident)
    assert 0 < ok.sum() < len(p)
    np.testing.assert_array_equal(w[ok], 1.0)
    got = sw(p)
    assert np.abs(got - 1.0).max() < 5e-3  # the others from libigl's field
    assert sw._field is not None


def test_clamped_rays_of_folded_fans_need_no_libigl_field():
    # a bumpy sphere with a cap cut off: the fan closing its jagged opening folds onto
    # itself, and a few rays per view get a clamped exit there; they are decided by the
    # exact winding number from lines (no libigl hierarchy over the 20k faces), with the
    # layers libigl's field gives
    mesh = open_bumpy_sphere(20000)
    tr, ref = Tracer(mesh), Tracer(mesh)
    p = ref._prepared
    ref._sfield = WindingField(p.vertices, p.faces[p.kind != SHELL])
    ref._wkind = np.where(p.kind == SHELL, SHELL, WSOLID).astype(np.int8)
    for cam in model_cameras(mesh, 10, 256):
        a, b = tr.trace(cam), ref.trace(cam)
        for key in ("thickness", "extent", "depth", "hits", "unresolved"):
            np.testing.assert_allclose(getattr(a, key), getattr(b, key), rtol=0,
                                       atol=1e-6 * p.scale, err_msg=key)
    assert tr._sfield is not None and tr._sfield._field is None
