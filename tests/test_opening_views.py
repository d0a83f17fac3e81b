"""scripts/opening_views.py: the share of a view's object pixels that look into a cavity,
on analytic solids whose answer is known (a cup from above, from the side; a box)."""

import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "scripts"))

import opening_views as ov  # noqa: E402
from render.camera import Camera, look_at  # noqa: E402
from thickgen.solids import make_solid  # noqa: E402


def _cam(elevation_deg, dist=4.0):
    e = math.radians(elevation_deg)
    eye = [dist * math.cos(e), dist * math.sin(e), 0.0]
    up = (1.0, 0.0, 0.0) if elevation_deg > 89 else (0.0, 1.0, 0.0)
    return Camera.perspective(64, 64, math.radians(35), look_at(eye, up=up))


def test_cup_from_above_shows_its_cavity_and_from_the_side_not():
    cup = make_solid("cup", np.random.default_rng(0), radius=0.5, thickness=0.05,
                     bottom=0.1, height=0.8).mesh
    # orthographic from straight above: everything inside the rim is cavity (the floor is
    # 0.7 of the 0.8 chord deep), (r_i / R)^2 of the disk
    ortho = Camera.orthographic(96, 96, 0.6, 0.6, look_at([0.0, 4.0, 0.0], up=(1.0, 0.0, 0.0)))
    top, n = ov.cavity_share(cup, ortho, 0.25)
    assert n > 2000
    assert top == pytest.approx((0.45 / 0.5) ** 2, abs=0.03)
    assert ov.cavity_share(cup, ortho, 0.9)[0] == 0.0     # ... but not 90 % of it
    persp, _ = ov.cavity_share(cup, _cam(90), 0.25)       # perspective: part inner wall
    assert 0.6 < persp < top
    side, _ = ov.cavity_share(cup, _cam(0), 0.25)
    assert side == 0.0
    mid, _ = ov.cavity_share(cup, _cam(45), 0.25)
    assert 0.1 < mid < top


def test_convex_solids_have_no_cavity():
    for kind in ("box", "sphere", "cylinder"):
        mesh = make_solid(kind, np.random.default_rng(1)).mesh
        for el in (0, 30, 90):
            share, n = ov.cavity_share(mesh, _cam(el), 0.25)
            assert n > 0 and share == 0.0, (kind, el)


def test_summary_groups():
    rows = [{"category": "cup", "hollow": True, "cavity_share": 0.5},
            {"category": "cup", "hollow": True, "cavity_share": 0.05},
            {"category": "box", "hollow": False, "cavity_share": 0.0}]
    t = ov.summarise(rows, 0.10)
    assert t["all"]["views"] == 3 and t["all"]["into_opening_share"] == pytest.approx(1 / 3)
    assert t["hollow"]["into_opening_share"] == 0.5
    assert t["category:cup"]["mean_cavity_share"] == pytest.approx(0.275)
