"""Geometric features on analytic masks (ground truth from closed-form solids)."""

import math

import cv2
import numpy as np
import pytest

from train_geometry.features import (
    FEATURE_KEYS, FOREGROUND_THRESHOLD, IMAGE2MASS_VECTOR_NAMES, Rect, fit_rect,
    geometric_features, image2mass_vector, legacy_rect, normalise_rect,
)


def supersampled(g, fn, n=16):
    """Exact-ish area average over (g, g) cells of ``fn(x, y)``; x, y in image widths."""
    c = (np.arange(g * n) + 0.5) / (g * n)
    x, y = np.meshgrid(c, c)
    return fn(x, y).reshape(g, n, g, n).mean(axis=(1, 3))


def sphere_mask(g, r, cx=0.5, cy=0.5, n=16):
    """Thickness (image widths) of a sphere of radius r (image widths) seen orthographically."""
    return supersampled(g, lambda x, y: 2 * np.sqrt(np.clip(r * r - (x - cx) ** 2 - (y - cy) ** 2,
                                                           0, None)), n)


def angle_diff(a, b):
    """Difference of two line directions (degrees, period 180)."""
    d = (a - b) % 180.0
    return min(d, 180.0 - d)


# ------------------------------------------------------------------------------- boxes

@pytest.mark.parametrize("g,rows,cols", [(19, (3, 15), (5, 13)), (19, (0, 19), (2, 9)),
                                         (32, (10, 17), (4, 30))])
def test_face_on_box_fills_its_box(g, rows, cols):
    # a box of L x W x H world units, photographed face-on along H, with the image g cells wide
    cell = 0.025                                    # world units per cell
    n_rows, n_cols = rows[1] - rows[0], cols[1] - cols[0]
    L, W, H = n_cols * cell, n_rows * cell, 0.12
    mask = np.zeros((g, g))
    mask[rows[0]:rows[1], cols[0]:cols[1]] = H / (g * cell)     # image-width units
    f = geometric_features(mask, (L, W, H))
    assert set(f) == set(FEATURE_KEYS)
    assert f["o1"] == pytest.approx(1.0, abs=1e-5)
    assert f["o2"] == pytest.approx(1.0, abs=1e-5)
    assert f["volume_3d"] == pytest.approx(L * W * H, rel=1e-5)
    big, small = sorted((L, W), reverse=True)
    assert f["volume_2d"] == pytest.approx(big * small, rel=1e-5)
    assert f["length"] == pytest.approx(max(n_rows, n_cols), abs=1e-4)
    assert f["width"] == pytest.approx(min(n_rows, n_cols), abs=1e-4)
    assert f["depth"] == pytest.approx(H / cell, rel=1e-9)             # cells
    assert f["mask_sum"] == pytest.approx(n_rows * n_cols * H / cell, rel=1e-9)
    assert f["nonzero"] == n_rows * n_cols
    assert f["center_x"] == pytest.approx((cols[0] + cols[1]) / 2, abs=1e-4)
    assert f["center_y"] == pytest.approx((rows[0] + rows[1]) / 2, abs=1e-4)
    # axis-aligned: long side horizontal -> 0, vertical -> 90 (never -90)
    assert f["angle"] == (0.0 if n_cols > n_rows else 90.0)


def test_box_volume_is_order_free_and_unit_follows_dims():
    mask = np.zeros((19, 19))
    mask[4:10, 2:17] = 0.1
    a = geometric_features(mask, (2.0, 3.0, 5.0))
    b = geometric_features(mask, (5.0, 2.0, 3.0))
    c = geometric_features(mask, (20.0, 30.0, 50.0))
    assert a["volume_3d"] == pytest.approx(b["volume_3d"]) == pytest.approx(30.0, rel=1e-5)
    assert a["volume_2d"] == pytest.approx(b["volume_2d"]) == pytest.approx(15.0, rel=1e-5)
    assert c["volume_3d"] == pytest.approx(1000 * a["volume_3d"])


def test_below_threshold_cells_are_background():
    mask = np.zeros((19, 19))
    mask[5:9, 5:9] = 0.2
    mask[0, :] = 0.9 * FOREGROUND_THRESHOLD       # faint noise row: not foreground
    f = geometric_features(mask, (1, 1, 1))
    assert f["nonzero"] == 16 and f["length"] == pytest.approx(4, abs=1e-4)
    assert f["o1"] == pytest.approx(1.0, abs=1e-5)


# ------------------------------------------------------------------------------- spheres

def test_sphere_filling_the_grid_gives_pi_over_6():
    g = 19
    f = geometric_features(sphere_mask(g, 0.5), (1.0, 1.0, 1.0))
    # disc exactly spans the 19 cells; the centre cell's average under-reads the diameter by
    # ~1/(12 R^2) and the sub-threshold rim loses < 0.1% of the volume: 0.5% is ample
    assert f["length"] == pytest.approx(19, abs=1e-4) and f["width"] == pytest.approx(19, abs=1e-4)
    assert f["depth"] == pytest.approx(19, rel=2e-3)
    assert f["mask_sum"] == pytest.approx(4 / 3 * math.pi * 9.5 ** 3, rel=2e-3)
    assert f["o1"] == pytest.approx(math.pi / 6, rel=5e-3)
    assert f["volume_3d"] == pytest.approx(f["o1"])


@pytest.mark.parametrize("seed", range(6))
def test_sphere_anywhere_o1_within_discretisation_bounds(seed):
    rng = np.random.default_rng(seed)
    g = int(rng.choice([19, 32]))
    r = rng.uniform(0.2, 0.45)
    cx, cy = rng.uniform(0.5 - (0.5 - r) * 0.9, 0.5 + (0.5 - r) * 0.9, size=2)
    f = geometric_features(sphere_mask(g, r, cx, cy), (1, 1, 1))
    R = r * g                                        # radius in cells
    # the rectangle hugs whole cells: each side lies in [2R - rim, 2R + 2] cells, where the
    # rim (thickness < 1/32 image widths) is far below a cell; depth <= 2R
    hi = math.pi / 6 * (1 + 1 / (4 * R * R)) + 1e-3
    lo = math.pi / 6 * (R / (R + 1)) ** 2 - 1e-3
    assert lo <= f["o1"] <= hi, (g, R, f["o1"])
    assert f["center_x"] == pytest.approx(cx * g, abs=0.75)
    assert f["center_y"] == pytest.approx(cy * g, abs=0.75)
    assert f["o2"] == pytest.approx(math.pi / 4, abs=2.5 / R)        # disc in its square


# ------------------------------------------------------------------------------- rotation

@pytest.mark.parametrize("angle", [-75.0, -30.0, 0.0, 12.5, 45.0, 60.0, 90.0])
def test_rotated_rectangle_angle_centre_and_sides(angle):
    g, length, width = 64, 40.0, 14.0           # cells
    cx, cy = 30.3, 33.7
    a = math.radians(angle)
    u, v = (math.cos(a), math.sin(a)), (-math.sin(a), math.cos(a))

    def inside(x, y):
        dx, dy = x * g - cx, y * g - cy
        return ((np.abs(dx * u[0] + dy * u[1]) <= length / 2)
                & (np.abs(dx * v[0] + dy * v[1]) <= width / 2)).astype(np.float64)

    mask = supersampled(g, inside, n=8) * 0.2        # 0.2 image widths thick
    f = geometric_features(mask, (1, 1, 1))
    assert -90.0 < f["angle"] <= 90.0
    assert f["length"] >= f["width"]
    assert angle_diff(f["angle"], angle) <= 2.0
    if angle in (0.0, 90.0):
        assert f["angle"] == angle
    assert f["center_x"] == pytest.approx(cx, abs=0.6)
    assert f["center_y"] == pytest.approx(cy, abs=0.6)
    assert length - 1 <= f["length"] <= length + 2.5
    assert width - 1 <= f["width"] <= width + 2.5


def test_normalise_rect_is_independent_of_the_opencv_angle_convention():
    ref = normalise_rect(((5.0, 7.0), (10.0, 4.0), 30.0))
    assert ref.length == pytest.approx(10) and ref.width == pytest.approx(4)
    assert ref.angle == pytest.approx(30.0, abs=1e-4)
    # the same rectangle written the other ways OpenCV versions write it
    for r in [((5.0, 7.0), (4.0, 10.0), -60.0), ((5.0, 7.0), (4.0, 10.0), 120.0),
              ((5.0, 7.0), (10.0, 4.0), 210.0), ((5.0, 7.0), (10.0, 4.0), -150.0)]:
        n = normalise_rect(r)
        assert n.length == pytest.approx(ref.length, abs=1e-4)
        assert n.width == pytest.approx(ref.width, abs=1e-4)
        assert n.angle == pytest.approx(ref.angle, abs=1e-4)
        assert n.center == pytest.approx(ref.center)
    # squares fold into (-45, 45]
    assert normalise_rect(((0, 0), (3, 3), -90.0)).angle == pytest.approx(0.0, abs=1e-6)
    assert normalise_rect(((0, 0), (3, 3), 135.0)).angle == pytest.approx(45.0, abs=1e-4)
    assert normalise_rect(((0, 0), (3, 3), 100.0)).angle == pytest.approx(10.0, abs=1e-4)


def test_installed_opencv_convention_and_legacy_conversion():
    version = tuple(int(p) for p in cv2.__version__.split(".")[:3])
    pts = cv2.boxPoints(((20.0, 10.0), (30.0, 8.0), 25.0)).astype(np.float32)
    raw = cv2.minAreaRect(pts)
    ours = normalise_rect(raw)
    assert ours.length == pytest.approx(30, abs=1e-3) and ours.angle == pytest.approx(25, abs=1e-3)
    (lcx, lcy), (lw, lh), lt = ours.to_opencv_legacy()
    assert -90.0 <= lt < 0.0
    assert normalise_rect(((lcx, lcy), (lw, lh), lt)).angle == pytest.approx(25, abs=1e-3)
    if version < (4, 5, 1) or version >= (5, 1, 0):
        # legacy range [-90, 0): measured on opencv-python-headless 5.1.0
        assert -90.0 <= raw[2] < 0.0
        assert (lw, lh, lt) == pytest.approx((raw[1][0], raw[1][1], raw[2]), abs=1e-3)
        axis = cv2.minAreaRect(np.array([[0, 0], [10, 0], [10, 4], [0, 4]], np.float32))
        assert axis[2] == pytest.approx(-90.0) and axis[1] == pytest.approx((4.0, 10.0))
    elif version < (5, 0, 0):
        assert 0.0 < raw[2] <= 90.0                 # OpenCV 4.5.1 .. 4.x


def test_rect_corners_enclose_foreground_cells():
    mask = np.zeros((19, 19))
    mask[[3, 4, 5, 6, 7, 8], [2, 4, 6, 8, 10, 12]] = 0.3   # a diagonal chain
    r = fit_rect(mask)
    # the chain descends one row every two columns: long side at atan(1/2), clockwise
    assert isinstance(r, Rect) and r.angle == pytest.approx(math.degrees(math.atan(0.5)), abs=1e-3)
    poly = r.corners().astype(np.float32).reshape(-1, 1, 2)
    for row, col in zip(*np.nonzero(mask)):
        for dx in (0, 1):
            for dy in (0, 1):
                assert cv2.pointPolygonTest(poly, (float(col + dx), float(row + dy)), True) > -1e-3


# ------------------------------------------------------------------------------- empty

@pytest.mark.parametrize("value", [0.0, 0.5 * FOREGROUND_THRESHOLD])
def test_empty_mask_is_defined(value):
    f = geometric_features(np.full((19, 19), value), (1.0, 2.0, 3.0))
    assert all(math.isfinite(v) for v in f.values())
    assert f["o1"] == f["o2"] == f["volume_3d"] == f["volume_2d"] == 0.0
    assert f["length"] == f["width"] == f["depth"] == f["mask_sum"] == f["nonzero"] == 0.0
    assert (f["center_x"], f["center_y"], f["angle"]) == (9.5, 9.5, 0.0)
    vec = image2mass_vector(np.full((19, 19), value), (1.0, 2.0, 3.0))
    assert vec.shape == (35,) and np.all(np.isfinite(vec))
    if value == 0.0:
        assert tuple(vec[4:10]) == (0.0, 0.0, 0.0, 16.0, 16.0, 0.0)   # authors' fallback rect


def test_single_cell_gives_unit_square():
    mask = np.zeros((19, 19))
    mask[7, 11] = 0.2
    f = geometric_features(mask, (1, 1, 1))
    assert f["length"] == pytest.approx(1, abs=1e-5) and f["rect_area"] == pytest.approx(1, abs=1e-5)
    assert f["o1"] == pytest.approx(1, abs=1e-4) and f["o2"] == pytest.approx(1, abs=1e-4)
    assert (f["center_x"], f["center_y"]) == pytest.approx((11.5, 7.5))


def test_features_reject_bad_input():
    with pytest.raises(ValueError, match="square"):
        geometric_features(np.zeros((19, 18)), (1, 1, 1))
    with pytest.raises(ValueError, match="NaN"):
        geometric_features(np.full((19, 19), np.nan), (1, 1, 1))
    with pytest.raises(ValueError, match="dims"):
        geometric_features(np.zeros((19, 19)), (1, -1, 1))
    with pytest.raises(ValueError, match="dims"):
        image2mass_vector(np.zeros((19, 19)), None)
    assert math.isnan(geometric_features(np.ones((19, 19)) * 0.1, None)["volume_3d"])


# ------------------------------------------------------------------------------- 35-vector

def test_image2mass_vector_matches_hand_computation():
    mask19 = np.zeros((19, 19))
    mask19[6:9, 4:9] = 0.25                         # 3 rows x 5 columns, 0.25 image widths
    fit32 = np.zeros((32, 32))
    fit32[10:16, 7:17] = 0.25                       # 6 rows x 10 columns of cells
    dims = (4.0, 2.0, 3.0)
    vec = image2mass_vector(mask19, dims, fit_mask=fit32)
    # rectangle on cell centres: columns 7..16 (9 apart), rows 10..15 (5 apart), long side
    # horizontal -> legacy OpenCV (w, h, theta) = (5, 9, -90), centre (11.5, 12.5)
    w, h, mx = 5.0, 9.0, 8.0                        # max*32 = 0.25*32
    s = 15 * 0.25                                   # sum of mask19
    dv = 24.0
    o1, o2 = s / (w * h * mx), 15 / (w * h)
    expected = [
        dv, 4, 2, 3,
        w, h, mx,
        11.5, 12.5, -90.0,
        s * 32, 15, w * h, w * h * mx, o1, o2,
        dv * o1, dv * o2, dv * o1 ** 0.5, dv * o2 ** 0.5, o1 ** 2, o2 ** 2,
        4, 3, 2, 16, 9, 4, 12, 8, 6, 3 / 4, 2 / 4,
        h / w, mx / w,
    ]
    assert len(IMAGE2MASS_VECTOR_NAMES) == 35
    assert vec.shape == (35,) and vec.dtype == np.float64
    np.testing.assert_allclose(vec, expected, rtol=1e-5, atol=1e-5)
    assert legacy_rect(fit32) == pytest.approx((11.5, 12.5, 5.0, 9.0, -90.0), abs=1e-4)


def test_image2mass_vector_guards_divisions():
    mask = np.zeros((19, 19))
    mask[5, 3:12] = 0.2                             # one row: a zero-width rectangle
    fit = np.zeros((32, 32))
    fit[8, 4:20] = 0.2
    vec = image2mass_vector(mask, (0.0, 0.0, 0.0), fit_mask=fit)
    assert np.all(np.isfinite(vec))
    names = dict(zip(IMAGE2MASS_VECTOR_NAMES, vec))
    assert names["rect_w"] * names["rect_h"] == 0.0
    assert names["o2"] == 0.0 and names["sorted_1_over_0"] == 0.0


def test_image2mass_vector_resamples_other_grids():
    g = sphere_mask(32, 0.4)
    a = image2mass_vector(g, (3, 3, 3))                       # fit on itself, 19 by area
    b = image2mass_vector(cv2.resize(g, (19, 19), interpolation=cv2.INTER_AREA), (3, 3, 3),
                          fit_mask=g)
    np.testing.assert_allclose(a, b, rtol=1e-9)
    assert a[9] >= -90 and a[9] < 0


def test_holes_blobs_rows_and_dtypes():
    g = 19
    ring = np.zeros((g, g))
    ring[4:15, 4:15] = 0.2
    ring[7:12, 7:12] = 0.0                      # a hole: the rectangle still spans the ring
    f = geometric_features(ring, (1, 1, 1))
    assert (f["length"], f["width"], f["nonzero"]) == (11.0, 11.0, 96.0)
    assert f["o2"] == pytest.approx(96 / 121)
    two = np.zeros((g, g))
    two[2:5, 2:5] = two[14:17, 14:17] = 0.2     # two blobs on a diagonal: one rectangle
    f = geometric_features(two, None)
    assert f["length"] == pytest.approx(15 * np.sqrt(2), rel=1e-5)
    assert f["width"] == pytest.approx(3 * np.sqrt(2), rel=1e-5)
    assert f["angle"] == pytest.approx(45.0, abs=1e-4)
    row = np.zeros((g, g))
    row[9, 3:16] = 0.1
    f = geometric_features(row, (1, 1, 1))
    assert (f["length"], f["width"], f["angle"], f["o2"]) == (13.0, 1.0, 0.0, 1.0)
    assert f["o1"] == pytest.approx(1.0)
    # float16 / float32 grids give the features of their float64 values
    f16 = ring.astype(np.float16)
    assert geometric_features(f16, (1, 2, 3)) == geometric_features(f16.astype(np.float64),
                                                                     (1, 2, 3))
    with pytest.raises(ValueError, match="square"):
        geometric_features(np.zeros((19, 20)), (1, 1, 1))
