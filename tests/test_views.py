"""thickgen/views.py: camera sampling, framing, never cut off."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from render.camera import look_at
from thickgen.views import ViewConfig, sample_view


def _ndc(cam, pts):
    pix, depth = cam.project(pts)
    return np.stack([pix[:, 0] / cam.width * 2 - 1, 1 - pix[:, 1] / cam.height * 2], 1), depth


@pytest.mark.parametrize("cfg", [
    ViewConfig(distribution="sphere", roll_range=(-180, 180), fill_range=(0.3, 1.0)),
    ViewConfig(orthographic_prob=1.0, fill_range=(0.5, 0.9)),
    ViewConfig(fov_range=(10, 90), fill_range=(0.95, 0.95)),
])
def test_object_fills_the_sampled_fraction_and_is_never_cut_off(cfg):
    rng = np.random.default_rng(0)
    box = trimesh.creation.box((2.0, 0.3, 0.8))
    box.apply_translation((0.3, -0.2, 0.1))
    pts = np.asarray(box.vertices)
    for _ in range(200):
        v = sample_view(pts, rng, cfg, width=80, height=60)
        ndc, depth = _ndc(v.camera, pts)
        assert np.all(depth > v.camera.znear) and np.all(depth < v.camera.zfar)
        reach = np.abs(ndc).max()
        assert reach == pytest.approx(v.params["fill"], abs=1e-9)
        assert v.params["fill_achieved"] == pytest.approx(reach, abs=1e-9)
        assert cfg.fill_range[0] - 1e-12 <= reach <= cfg.fill_range[1] + 1e-12
        assert v.camera.projection == ("orthographic" if cfg.orthographic_prob == 1 else "perspective")
        # the camera looks at the box centre
        centre, _ = _ndc(v.camera, [v.target])
        np.testing.assert_allclose(centre, 0, atol=1e-9)


def test_ray_cast_silhouette_stays_inside_the_frame():
    """Ground truth with the real tracer: the hit mask of a sphere never touches the border
    and spans the sampled fill fraction."""
    from render.raycast import Tracer

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    tracer = Tracer(sphere)
    rng = np.random.default_rng(1)
    for _ in range(6):
        v = sample_view(sphere.vertices, rng, ViewConfig(distribution="sphere",
                                                         fill_range=(0.7, 0.97)),
                        width=96, height=96)
        hit = tracer.trace(v.camera).hits > 0
        assert not (hit[0].any() or hit[-1].any() or hit[:, 0].any() or hit[:, -1].any())
        cols = np.flatnonzero(hit.any(0))
        span = (cols[-1] - cols[0] + 1) / 96
        assert span == pytest.approx(v.params["fill"], abs=0.04)


def test_bounding_sphere_radius_is_framed_exactly():
    """Given only a radius, the sphere's traced silhouette spans exactly the fill."""
    from render.raycast import Tracer

    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.8)
    tracer = Tracer(sphere)
    rng = np.random.default_rng(4)
    for ortho in (0.0, 1.0):
        for _ in range(3):
            v = sample_view(0.8, rng, ViewConfig(fill_range=(0.6, 0.9), fov_range=(20, 70),
                                                 orthographic_prob=ortho), width=120, height=80)
            hit = tracer.trace(v.camera).hits > 0
            rows = np.flatnonzero(hit.any(1))
            span = (rows[-1] - rows[0] + 1) / 80  # the tighter (vertical) axis
            assert span == pytest.approx(v.params["fill"], abs=0.03)
            assert v.params["fill_achieved"] == pytest.approx(v.params["fill"], rel=1e-9)
            assert not (hit[0].any() or hit[-1].any())


def test_ranges_and_roll_are_respected_and_recorded():
    cfg = ViewConfig(azimuth_range=(30, 60), elevation_range=(10, 20), roll_range=(5, 7),
                     fov_range=(40, 41))
    rng = np.random.default_rng(2)
    up = np.array([0.0, 1.0, 0.0])
    for _ in range(100):
        v = sample_view(np.array([[-1, -1, -1], [1, 1, 1.0]]), rng, cfg)
        p = v.params
        assert 30 <= p["azimuth_deg"] <= 60 and 10 <= p["elevation_deg"] <= 20
        assert 5 <= p["roll_deg"] <= 7 and 40 <= p["yfov_deg"] <= 41
        d = v.camera.position - v.target
        d /= np.linalg.norm(d)
        assert np.degrees(np.arcsin(d[1])) == pytest.approx(p["elevation_deg"], abs=1e-6)
        assert np.degrees(np.arctan2(d[0], d[2])) == pytest.approx(p["azimuth_deg"], abs=1e-6)
        # roll: rotation of the camera's x axis about the view axis from the level pose
        base = look_at(v.camera.position, v.target, up)
        x = v.camera.pose[:3, 0]
        roll = np.degrees(np.arctan2(x @ base[:3, 1], x @ base[:3, 0]))
        assert roll == pytest.approx(p["roll_deg"], abs=1e-6)
        np.testing.assert_allclose(v.camera.pose[:3, 2], base[:3, 2], atol=1e-12)
        assert np.degrees(v.camera.yfov) == pytest.approx(p["yfov_deg"])


def test_uniform_sphere_directions():
    rng = np.random.default_rng(3)
    cfg = ViewConfig(distribution="sphere", roll_range=(0, 0))
    dirs = []
    for _ in range(2000):
        v = sample_view(np.array([[-1, -1, -1], [1, 1, 1.0]]), rng, cfg, width=8, height=8)
        d = v.camera.position - v.target
        dirs.append(d / np.linalg.norm(d))
    dirs = np.array(dirs)
    np.testing.assert_allclose(dirs.mean(0), 0, atol=0.06)
    np.testing.assert_allclose(np.cov(dirs.T), np.eye(3) / 3, atol=0.04)


def test_same_rng_same_view_and_input_checks():
    pts = np.random.default_rng(0).normal(size=(50, 3))
    a = sample_view(pts, np.random.default_rng(7), ViewConfig(orthographic_prob=0.5))
    b = sample_view(pts, np.random.default_rng(7), ViewConfig(orthographic_prob=0.5))
    np.testing.assert_array_equal(a.camera.pose, b.camera.pose)
    assert a.params == b.params
    with pytest.raises(ValueError, match="Generator"):
        sample_view(pts, 7)
    with pytest.raises(ValueError, match="fill_range"):
        ViewConfig(fill_range=(0.5, 1.2))
    ViewConfig(fill_range=(0.5, 1.2), allow_cutoff=True)
    with pytest.raises(ValueError, match="elevation_range"):
        ViewConfig(elevation_range=(-100, 0))
    with pytest.raises(ValueError, match="distribution"):
        ViewConfig(distribution="cube")
    with pytest.raises(ValueError, match="identical"):
        sample_view(np.zeros((4, 3)), np.random.default_rng(0))
    assert ViewConfig.from_dict(ViewConfig().to_dict()) == ViewConfig()
