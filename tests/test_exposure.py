"""The scene exposure range of generation (``thickgen generate --exposure LO,HI``).

A white object lit by the default scenes (exposure 0.9-1.1) renders partly as pure white, the
colour of the background; a lower range keeps its shading. Checked on real generated shards
of pale solids: same seed, same geometry and draws, only the lights scaled.
"""

from __future__ import annotations

import json
import os
import tarfile

import cv2
import numpy as np
import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from thickgen.generate import generate  # noqa: E402
from thickgen.plan import GenerateConfig  # noqa: E402
from thickgen.sample import SampleConfig  # noqa: E402

CONFIG = dict(source="solids:6", source_options={"pale": 1.0}, num_samples=6,
              samples_per_shard=6, seed=2, rgb_size=64, thickness_size=38, grid=19)


def _samples(folder):
    out = {}
    for tar in sorted(f for f in os.listdir(folder) if f.endswith(".tar")):
        with tarfile.open(os.path.join(folder, tar)) as tf:
            for m in tf.getmembers():
                key, field = m.name.split(".", 1)
                out.setdefault(key, {})[field] = tf.extractfile(m).read()
    return out


def _white_share(s):
    rgb = cv2.imdecode(np.frombuffer(s["rgb.png"], np.uint8), cv2.IMREAD_COLOR)
    mask = cv2.imdecode(np.frombuffer(s["mask.png"], np.uint8), cv2.IMREAD_GRAYSCALE)
    return float((rgb.min(axis=2) > 247)[mask == 255].mean())


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("exposure")
    out = {}
    for name, extra in (("default", {}), ("low", {"exposure": [0.6, 0.7]}),
                        ("low_again", {"exposure": [0.6, 0.7]})):
        folder = str(root / name)
        generate(GenerateConfig.from_dict(dict(CONFIG, out=folder, **extra)), workers=1,
                 progress=False)
        out[name] = folder
    return out


def test_low_exposure_keeps_geometry_and_draws_and_darkens_white(runs):
    d, lo = _samples(runs["default"]), _samples(runs["low"])
    assert sorted(d) == sorted(lo) and len(d) == 6
    shares_d, shares_lo = [], []
    for key in d:
        for field in ("thick.npy", "thick19.npy", "mask.png"):
            assert d[key][field] == lo[key][field], (key, field)   # geometry unchanged
        jd, jl = json.loads(d[key]["json"]), json.loads(lo[key]["json"])
        ed, el = jd["scene"]["exposure"], jl["scene"]["exposure"]
        assert 0.9 <= ed <= 1.1 and 0.6 <= el <= 0.7
        assert (el - 0.6) / 0.1 == pytest.approx((ed - 0.9) / 0.2, abs=1e-9)  # same draw
        sd, sl = dict(jd["scene"]), dict(jl["scene"])
        sd.pop("exposure"), sl.pop("exposure")
        assert sd == sl                                  # every other scene value the same
        shares_d.append(_white_share(d[key]))
        shares_lo.append(_white_share(lo[key]))
    # pale solids: the default lights push part of them to the background's white
    assert np.mean(shares_d) > 0.05
    assert np.mean(shares_lo) < 0.2 * np.mean(shares_d)


def test_exposure_is_recorded_and_reproducible(runs):
    with open(os.path.join(runs["low"], "config-train.json")) as f:
        assert json.load(f)["exposure"] == [0.6, 0.7]
    with open(os.path.join(runs["default"], "config-train.json")) as f:
        assert json.load(f)["exposure"] == [0.9, 1.1]
    a, b = _samples(runs["low"]), _samples(runs["low_again"])
    assert a == b                                       # same seed, same bytes


def test_bad_exposure():
    for bad in ((0.0, 1.0), (1.2, 1.0), (float("nan"), 1.0)):
        with pytest.raises(ValueError, match="exposure"):
            SampleConfig(exposure=bad)
    assert SampleConfig().exposure == (0.9, 1.1)


def test_fingerprint_unchanged_at_the_default_exposure():
    # folders generated before the option existed keep their hash (and resume); they were
    # rendered with 4x MSAA, before the antialias key (whose default is now 'auto')
    base = GenerateConfig(source="solids", out="/x").with_(antialias="msaa4")
    assert base.fingerprint() == \
        "4ebe0061dc2c74e0350998149ce2f1073f79c3d257aa2a8204c91117c360827a"
    assert base.with_(exposure=(0.9, 1.1)).fingerprint() == base.fingerprint()
    assert base.with_(exposure=(0.6, 0.7)).fingerprint() != base.fingerprint()
    assert base.to_dict()["exposure"] == [0.9, 1.1]
    auto = GenerateConfig(source="solids", out="/x")
    assert auto.with_(exposure=(0.9, 1.1)).fingerprint() == auto.fingerprint()
