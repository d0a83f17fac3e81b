"""The fade-to-white augmentation (AugmentConfig.whiten) on hand-made images."""

import numpy as np
import pytest

from train_geometry.data import WHITEN_RANGE, AugmentConfig, color_jitter, whiten


def _image():
    # white background with a black square and a mid-grey square
    img = np.full((8, 8, 3), 255, np.uint8)
    img[1:4, 1:4] = 0
    img[5:7, 5:7] = (128, 64, 200)
    return img


def test_whiten_numbers():
    out = whiten(_image(), 0.25)
    assert (out[0, 0] == 255).all()                       # background stays white
    assert (out[2, 2] == round(255 - 0.25 * 255)).all()   # 191.25 -> 191
    assert out[5, 5].tolist() == [223, 207, 241]          # 255 - (127, 191, 55) / 4, rounded


def test_color_jitter_whiten_makes_the_object_pale_and_keeps_the_background():
    cfg = AugmentConfig(color_prob=0.0, whiten=1.0)       # only the fade
    lo, hi = WHITEN_RANGE
    ks = []
    for seed in range(20):
        out = color_jitter(_image(), np.random.default_rng(seed), cfg)
        assert (out[0] == 255).all() and (out[:, 0] == 255).all()
        k = (255 - float(out[2, 2, 0])) / 255             # the black square: 255 - k 255
        assert lo - 0.01 <= k <= hi + 0.01
        ks.append(k)
    assert max(ks) - min(ks) > 0.1                       # k is drawn, not fixed


def test_no_whiten_leaves_the_random_stream_as_before():
    # whiten 0 (the old configurations): the same image and the same draws as the colour
    # jitter alone, so runs configured before the option existed see the same samples
    from train_geometry.data import _jitter

    cfg0 = AugmentConfig(whiten=0.0)
    for seed in range(5):
        a, b = np.random.default_rng(seed), np.random.default_rng(seed)
        assert np.array_equal(color_jitter(_image(), a, cfg0), _jitter(_image(), b, cfg0))
        assert a.random() == b.random()
    a, b = np.random.default_rng(0), np.random.default_rng(0)
    color_jitter(_image(), a, AugmentConfig(whiten=0.5))
    _jitter(_image(), b, AugmentConfig(whiten=0.5))
    assert a.random() != b.random()                       # whiten > 0 draws


def test_whiten_is_a_probability():
    with pytest.raises(ValueError, match="probabilities"):
        AugmentConfig(whiten=1.5)
