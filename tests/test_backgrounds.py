"""Train-time background replacement (AugmentConfig.background, train_geometry.backgrounds).

Ground truth: the real renderer (pyrender, headless EGL) renders the same view on white, on a
colour and transparent; replacing the white of the first by that colour must give the second.
"""

from __future__ import annotations

import io
import json
import os

import cv2
import numpy as np
import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from render.camera import Camera, look_at  # noqa: E402
from render.rgb import RGBRenderer, SceneOptions  # noqa: E402
from thickgen import solids  # noqa: E402
from train_geometry.backgrounds import (BACKGROUND_KINDS, composite, over_white,  # noqa: E402
                                        random_background)
from train_geometry.data import (AugmentConfig, SampleTransform, color_jitter,  # noqa: E402
                                 sample_affine, warp_pair)

TEAL = (0.1, 0.6, 0.55)


@pytest.fixture(scope="module")
def renders():
    """A cup (anti-aliased rim and walls) rendered on white, on teal and transparent."""
    cup = solids.make_solid("cup", np.random.default_rng(3), color=(230, 228, 220, 255))
    cam = Camera.perspective(96, 96, np.radians(40), look_at([0.0, 1.6, 2.6]))
    with RGBRenderer() as r:
        out = {name: r.render(cup, cam, SceneOptions(background=bg), depth=False)
               for name, bg in (("white", (1.0, 1.0, 1.0)), ("teal", TEAL), ("clear", None))}
    return out


def _flat(rgb01, size):
    return np.full((size, size, 3), np.round(np.asarray(rgb01) * 255), np.uint8)


def test_composite_gives_the_render_on_that_background(renders):
    white, teal = renders["white"], renders["teal"]
    np.testing.assert_array_equal(white.mask, teal.mask)
    a = white.mask
    assert 0 < (a == 255).mean() < 0.8 and ((a > 0) & (a < 255)).sum() > 50  # edges exist
    out = composite(white.rgb, a, _flat(TEAL, 96))
    err = np.abs(out.astype(int) - teal.rgb.astype(int))
    assert err[a == 0].max() == 0          # background: exactly the colour
    assert err[a == 255].max() <= 1        # object: untouched (renderer rounding)
    assert err.max() <= 3                  # anti-aliased edges: a obj + (1 - a) bg
    # against leaving the white: the edge pixels would be far off
    edge = (a > 64) & (a < 192)
    assert np.abs(white.rgb.astype(int) - teal.rgb.astype(int))[edge].mean() > 40


def test_over_white_undoes_a_coloured_or_transparent_background(renders):
    white = renders["white"]
    for name, bg in (("teal", TEAL), ("clear", None)):
        back = over_white(renders[name].rgb, renders[name].mask, bg)
        err = np.abs(back.astype(int) - white.rgb.astype(int))
        assert err[white.mask == 0].max() == 0, name
        assert err.max() <= 3, name
    assert over_white(white.rgb, white.mask, (1.0, 1.0, 1.0)) is white.rgb


def test_random_background_kinds_and_determinism():
    seen = set()
    for seed in range(30):
        a = random_background(np.random.default_rng(seed), 40)
        b = random_background(np.random.default_rng(seed), 40)
        assert a.shape == (40, 40, 3) and a.dtype == np.uint8
        np.testing.assert_array_equal(a, b)
        spread = np.ptp(a.reshape(-1, 3).astype(int), axis=0).max()
        if spread == 0:
            seen.add("flat")
        else:
            rows = a.astype(float).mean(axis=2)
            seen.add("varied")
            assert rows.std() > 0
    assert seen == {"flat", "varied"}
    assert len(BACKGROUND_KINDS) == 3
    means = [random_background(np.random.default_rng(s), 8).mean() for s in range(200)]
    assert min(means) < 60 and max(means) > 195   # dark and pale backgrounds both occur
    with pytest.raises(TypeError):
        random_background(0, 8)


def _raw_sample(render, background, key="cup_000"):
    """A shard-style raw sample of a render (the fields the loader reads)."""
    def png(a):
        ok, buf = cv2.imencode(".png", a if a.ndim == 2 else cv2.cvtColor(a, cv2.COLOR_RGB2BGR))
        assert ok
        return buf.tobytes()
    thick = (render.mask.astype(np.float32) / 255.0 * 0.3).astype(np.float16)
    meta = {"key": key, "scene": {"background": None if background is None else list(background)}}
    return {"__key__": key, "__url__": "mem.tar", "rgb.png": png(render.rgb),
            "mask.png": png(render.mask), "thick.npy": _npy(thick),
            "json": json.dumps(meta).encode()}


def test_transform_replaces_the_background_and_keeps_object_and_target(renders):
    cfg0 = AugmentConfig(color_prob=0.0)
    cfg1 = AugmentConfig(color_prob=0.0, background=1.0)
    for name, bg in (("white", (1.0, 1.0, 1.0)), ("teal", TEAL), ("clear", None)):
        sample = _raw_sample(renders[name], bg)
        plain = SampleTransform(64, 19, cfg0)(_raw_sample(renders["white"], (1, 1, 1)),
                                              np.random.default_rng(5))
        out = SampleTransform(64, 19, cfg1)(sample, np.random.default_rng(5))
        np.testing.assert_allclose(out["target"], plain["target"], atol=1e-6)
        # the same affine was drawn first: warp the coverage with it to find object pixels
        A, zoom = sample_affine(np.random.default_rng(5), cfg1)
        m4, _ = warp_pair(np.dstack([renders["white"].rgb, renders["white"].mask]),
                          np.zeros((4, 4), np.float32), A, zoom, 64)
        cover = m4[:, :, 3]
        inside, outside = cover == 255, cover == 0
        assert inside.sum() > 100 and outside.sum() > 100
        d = np.abs(out["image"].astype(int) - plain["image"].astype(int))
        assert d[inside].max() <= 3, name                       # the object is kept
        assert (plain["image"][outside] == 255).all()           # white before
        assert (out["image"][outside] != 255).any(axis=1).mean() > 0.9, name  # replaced


def test_transform_is_deterministic_and_off_by_default(renders):
    sample = _raw_sample(renders["white"], (1.0, 1.0, 1.0))
    cfg = AugmentConfig(background=0.5)
    imgs = [SampleTransform(64, 19, cfg)(sample, np.random.default_rng(s))["image"]
            for s in range(12)]
    again = [SampleTransform(64, 19, cfg)(sample, np.random.default_rng(s))["image"]
             for s in range(12)]
    for a, b in zip(imgs, again):
        assert a.tobytes() == b.tobytes()
    corners = [img[0, 0].tolist() for img in imgs]
    assert any(c != [255, 255, 255] for c in corners)           # some replaced ...
    # background 0 (the default and every config saved before the option): no extra draw
    assert AugmentConfig().background == 0.0
    r0, r1 = np.random.default_rng(9), np.random.default_rng(9)
    SampleTransform(64, 19, AugmentConfig())(sample, r0)
    sample_affine(r1, AugmentConfig())
    color_jitter(np.zeros((2, 2, 3), np.uint8), r1, AugmentConfig())
    assert r0.random() == r1.random()


def test_bad_input():
    with pytest.raises(ValueError, match="probabilities"):
        AugmentConfig(background=1.5)
    img = np.full((8, 8, 3), 255, np.uint8)
    with pytest.raises(ValueError, match="mask must be uint8"):
        composite(img, np.zeros((4, 4), np.uint8), img)
    sample = {"__key__": "k", "__url__": "s.tar", "rgb.png": cv2.imencode(".png", img)[1].tobytes(),
              "thick.npy": _npy(np.zeros((8, 8), np.float16))}
    t = SampleTransform(8, 4, AugmentConfig(background=1.0))
    with pytest.raises(ValueError, match=r"s.tar:k: --aug-background needs mask.png"):
        t(sample, np.random.default_rng(0))


def _npy(a):
    b = io.BytesIO()
    np.save(b, a)
    return b.getvalue()
