"""scripts/o1_factors.py: the factors of o1 and the gap table on hand-made grids."""

import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                "scripts"))
import o1_factors as of  # noqa: E402

from train_geometry.features import geometric_features  # noqa: E402


def test_factors_of_a_box_and_a_peaked_prediction():
    t = np.zeros((19, 19))
    t[5:9, 3:9] = 0.25                      # 4 x 6 cells, a face-on box: o1 = 1
    p = t.copy()
    p[6, 5] = 0.5                            # a peak inside
    p[12, 12] = 0.9                          # a spurious cell outside the true mask
    (sp, ap, mp), (st, at, mt), (sf, mf) = of.factors(p, t)
    assert (st, at, mt) == (pytest.approx(6.0), pytest.approx(24.0), 0.25)
    assert sp == pytest.approx(6.0 + 0.25 + 0.9) and mp == 0.9
    assert ap == pytest.approx(geometric_features(p)["rect_area"])
    # S / (A M) in image widths and cells is o1 itself (the factors G cancel)
    assert sp / (ap * mp) == pytest.approx(geometric_features(p)["o1"], rel=1e-9)
    assert (sf, mf) == (pytest.approx(6.25), 0.5)      # read on the true foreground only
    assert of.factors(np.zeros((19, 19)), t) is None


def test_gap_table_scores_the_truth_as_one_and_the_box_as_zero():
    rng = np.random.default_rng(0)
    n = 40
    true = np.stack([rng.uniform(2, 8, n), rng.uniform(10, 40, n), rng.uniform(0.2, 0.6, n)], 1)
    # the object's volume: exactly o1_true * box for half the views, 20 % off for the rest
    log_box = rng.uniform(0, 3, n)
    log_v = np.log(true[:, 0] / (true[:, 1] * true[:, 2])) + log_box
    log_v[::2] += math.log(1.2)
    model = true * np.array([1.0, 1.0, 1.5])           # the model's peak 50 % high: o1 / 1.5
    table, _ = of.gap_table(log_v, log_box, model, true, true[:, [0, 2]])
    assert table["true"][1] == pytest.approx(1.0) and table["lwh"][1] == pytest.approx(0.0)
    # a constant factor is calibrated away: the model scores as the truth
    assert table["model"][0] == pytest.approx(table["true"][0], abs=1e-12)
    assert table["model A"][0] == pytest.approx(table["true"][0], abs=1e-12)
    assert table["o1_fg (model on the true fg)"][1] == pytest.approx(1.0)
