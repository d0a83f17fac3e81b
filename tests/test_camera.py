"""Camera conventions (pyrender's): -Z forward, +Y up, row 0 at the top, pixel centres."""

import numpy as np
import pytest

from render import Camera, look_at


def _pose(eye=(0.3, -0.2, 4.0), target=(0.1, 0.05, 0.0)):
    return look_at(eye, target, up=(0, 1, 0))


def test_look_at_is_a_rigid_pose_looking_at_the_target():
    eye, target = np.array([1.0, 2.0, 3.0]), np.array([-0.5, 0.2, 0.1])
    pose = look_at(eye, target)
    rot = pose[:3, :3]
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    fwd = -rot[:, 2]
    np.testing.assert_allclose(fwd, (target - eye) / np.linalg.norm(target - eye), atol=1e-12)
    assert rot[1, 1] > 0  # camera +Y points roughly up
    np.testing.assert_allclose(pose[:3, 3], eye)


def test_look_at_straight_down_still_gives_a_valid_pose():
    pose = look_at([0, 5, 0], [0, 0, 0], up=(0, 1, 0))
    rot = pose[:3, :3]
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(-rot[:, 2], [0, -1, 0], atol=1e-12)


@pytest.mark.parametrize("make", [
    lambda p: Camera.perspective(7, 5, 0.9, p),
    lambda p: Camera.orthographic(7, 5, 1.3, 0.8, p),
])
def test_rays_go_through_pixel_centres_row_major(make):
    cam = make(_pose())
    o, d = cam.rays()
    assert o.shape == d.shape == (35, 3) and o.dtype == d.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    # a point along each ray projects back onto its own pixel centre
    pts = o.astype(np.float64) + 2.5 * d.astype(np.float64)
    pix, depth = cam.project(pts)
    rows, cols = np.divmod(np.arange(35), 7)
    np.testing.assert_allclose(pix[:, 0], cols + 0.5, atol=1e-4)
    np.testing.assert_allclose(pix[:, 1], rows + 0.5, atol=1e-4)
    assert np.all(depth > 0)
    # row 0 is the top: its rays point further along camera +Y than the last row's
    up = cam.pose[:3, 1]
    assert (pts[:7] @ up).mean() > (pts[-7:] @ up).mean()
    # column 0 is the left
    right = cam.pose[:3, 0]
    assert (pts[::7] @ right).mean() < (pts[6::7] @ right).mean()


def test_unnormalised_perspective_rays_have_depth_as_parameter():
    cam = Camera.perspective(9, 6, 0.7, _pose())
    o, d = cam.rays(normalize=False)
    pts = o.astype(np.float64) + 3.0 * d.astype(np.float64)
    _, depth = cam.project(pts)
    np.testing.assert_allclose(depth, 3.0, rtol=1e-5)


def test_perspective_field_of_view_matches_pyrender():
    yfov = 0.8
    cam = Camera.perspective(64, 32, yfov, np.eye(4))
    # the top edge of the image at depth 1 lies at y = tan(yfov / 2)
    pix, _ = cam.project([[0.0, np.tan(yfov / 2), -1.0]])
    assert pix[0, 1] == pytest.approx(0.0, abs=1e-9)
    # horizontal field from the aspect ratio
    pix, _ = cam.project([[2.0 * np.tan(yfov / 2), 0.0, -1.0]])
    assert pix[0, 0] == pytest.approx(64.0, abs=1e-9)
    assert cam.image_width_at(2.0) == pytest.approx(2 * 2.0 * 2 * np.tan(yfov / 2))
    K = cam.intrinsics()
    assert K[0, 0] == pytest.approx(K[1, 1])  # square pixels
    assert K[0, 2] == 32 and K[1, 2] == 16


def test_orthographic_extent_and_pixel_area():
    cam = Camera.orthographic(40, 20, 2.0, 1.0, np.eye(4))
    assert cam.image_width_at() == pytest.approx(4.0)
    assert cam.pixel_area_at() == pytest.approx((4.0 / 40) * (2.0 / 20))
    o, d = cam.rays()
    np.testing.assert_allclose(d, np.tile([0, 0, -1], (800, 1)), atol=1e-7)
    assert o[:, 0].min() == pytest.approx(-2.0 + 0.05) and o[:, 1].max() == pytest.approx(0.95)


def test_round_trip_and_resize():
    for cam in (Camera.perspective(8, 6, 0.5, _pose()), Camera.orthographic(8, 6, 1, 2, _pose())):
        back = Camera.from_dict(cam.to_dict())
        for a, b in zip(cam.rays(), back.rays()):
            np.testing.assert_array_equal(a, b)
        big = cam.with_size(16, 12)
        assert (big.width, big.height) == (16, 12)
        assert big.image_width_at(3.0) == pytest.approx(cam.image_width_at(3.0))


@pytest.mark.parametrize("bad", [
    lambda: Camera.perspective(0, 10, 0.5, np.eye(4)),
    lambda: Camera.perspective(10, 10, 0.0, np.eye(4)),
    lambda: Camera.perspective(10, 10, 0.5, np.eye(3)),
    lambda: Camera.orthographic(10, 10, -1.0, 1.0, np.eye(4)),
    lambda: Camera.orthographic(10, 10, 1.0, 1.0, np.diag([1.0, 1.0, -1.0, 1.0])),
    lambda: Camera.from_dict({"projection": "fisheye"}),
    lambda: look_at([0, 0, 0], [0, 0, 0]),
])
def test_bad_camera_parameters_raise(bad):
    with pytest.raises(ValueError):
        bad()
