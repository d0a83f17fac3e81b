"""Data tests for the geometry trainer: joint augmentation against analytic solids, loaders.

The fixture shards hold analytic solids drawn with numpy (ellipsoids, boxes and cylinders lying
in the image plane, shaded), so the thickness of every view, and of every transformed view, is
known in closed form. They are written with the real shard writer and manifest (shards/).
``write_fixture_shards`` is shared with tests/test_train.py.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

import webdataset as wds

from shards import manifest, schema, writer
from shards.grid import area_average
from train_geometry import data as D

KINDS = ("ellipsoid", "box", "cylinder")


# ----------------------------------------------------------------------------- analytic solids

def random_solid(rng: np.random.Generator, kind=None) -> dict:
    """Parameters of one solid, in image-width units about the image centre."""
    kind = kind or KINDS[int(rng.integers(len(KINDS)))]
    p = {"kind": kind, "cx": rng.uniform(-0.1, 0.1), "cy": rng.uniform(-0.1, 0.1),
         "phi": rng.uniform(0, math.pi), "color": rng.uniform(0.25, 0.9, size=3).tolist()}
    if kind == "ellipsoid":
        p["a"], p["b"] = rng.uniform(0.1, 0.3, size=2)
        p["c"] = math.sqrt(p["a"] * p["b"]) * rng.uniform(0.8, 1.2)
    elif kind == "box":
        p["a"], p["b"] = rng.uniform(0.08, 0.25, size=2)
        p["d"] = 2 * math.sqrt(p["a"] * p["b"]) * rng.uniform(0.7, 1.0)
    else:
        p["a"] = rng.uniform(0.15, 0.3)      # half length
        p["r"] = rng.uniform(0.05, 0.15)     # radius
    return p


def solid_fields(p: dict, u: np.ndarray, v: np.ndarray):
    """Closed-form thickness and a Lambertian shade at normalised points ``u, v``."""
    c, s = math.cos(p["phi"]), math.sin(p["phi"])
    x = c * (u - p["cx"]) + s * (v - p["cy"])
    y = -s * (u - p["cx"]) + c * (v - p["cy"])
    if p["kind"] == "ellipsoid":
        q = 1 - (x / p["a"]) ** 2 - (y / p["b"]) ** 2
        nz = np.sqrt(np.clip(q, 0, None))
        return 2 * p["c"] * nz, nz, q > 0
    if p["kind"] == "box":
        inside = (np.abs(x) < p["a"]) & (np.abs(y) < p["b"])
        return np.where(inside, p["d"], 0.0), np.full_like(u, 0.8), inside
    q = 1 - (y / p["r"]) ** 2
    inside = (np.abs(x) < p["a"]) & (q > 0)
    nz = np.sqrt(np.clip(q, 0, None))
    return np.where(inside, 2 * p["r"] * nz, 0.0), nz, inside


def pixel_points(n: int):
    """Normalised coordinates of the pixel centres of an (n, n) image: (u, v) each (n, n)."""
    c = (np.arange(n) + 0.5) / n - 0.5
    return np.meshgrid(c, c)


def render(p: dict, rgb_size: int, thick_size: int):
    u, v = pixel_points(rgb_size)
    _, shade, inside = solid_fields(p, u, v)
    col = np.asarray(p["color"])[None, None, :] * (0.35 + 0.65 * shade[..., None])
    rgb = np.where(inside[..., None], col, 1.0)
    rgb = np.clip(rgb * 255 + 0.5, 0, 255).astype(np.uint8)
    u, v = pixel_points(thick_size)
    thick = solid_fields(p, u, v)[0].astype(np.float32)
    return rgb, thick, (inside * 255).astype(np.uint8)


def write_fixture_shards(root, splits=None, rgb_size=64, thick_size=76, grid=19, seed=0):
    """Write ``splits`` = {name: (n_shards, samples_per_shard)} of analytic solids as real
    thickgen shards plus ``_info.json``; returns ``root``."""
    splits = splits or {"train": (2, 16), "val": (1, 8)}
    os.makedirs(root, exist_ok=True)
    rng = np.random.default_rng(seed)
    entries = []
    for split, (n_shards, per) in splits.items():
        for si in range(n_shards):
            name = manifest.shard_name(split, si)
            path = os.path.join(root, name)
            with writer.ShardWriter(path) as w:
                for j in range(per):
                    p = random_solid(rng)
                    rgb, thick, mask = render(p, rgb_size, thick_size)
                    t16 = thick.astype(np.float16)
                    key = schema.make_key(p["kind"], f"{split}{si}x{j}", j)
                    meta = {"model_id": key, "category": p["kind"], "seed": seed, "view": j,
                            "camera": {}, "units": "image_width", "params": p}
                    w.write({"__key__": key, "rgb.png": schema.encode_png(rgb),
                             "thick.npy": schema.encode_npy(t16),
                             schema.grid_field(grid): schema.encode_npy(
                                 area_average(t16.astype(np.float32), grid)
                                 .astype(np.float32)),
                             "mask.png": schema.encode_png(mask),
                             "json": schema.encode_json(meta)})
            entries.append({"split": split, "name": name, "count": w.info.count,
                            "sha256": w.info.sha256, "size": w.info.size})
    manifest.write_manifest(root, manifest.build_manifest(entries))
    return str(root)


@pytest.fixture(scope="module")
def shards_dir(tmp_path_factory):
    return write_fixture_shards(tmp_path_factory.mktemp("fixture_shards"),
                                {"train": (3, 8), "val": (2, 5)})


def analytic_target(p: dict, A: np.ndarray, zoom: float, grid: int, ss: int = 16) -> np.ndarray:
    """Exact-ish (``ss`` x ``ss`` samples per cell) grid of the transformed analytic thickness:
    g(p') = zoom * f(L^-1 (p' - t))."""
    u, v = pixel_points(grid * ss)
    L, t = A[:, :2], A[:, 2]
    Li = np.linalg.inv(L)
    pts = np.stack([u.ravel() - t[0], v.ravel() - t[1]])
    src = Li @ pts
    f = solid_fields(p, src[0].reshape(u.shape), src[1].reshape(u.shape))[0]
    return area_average(zoom * f, grid)


# ----------------------------------------------------------------------------- tests

@pytest.mark.parametrize("kind", KINDS)
def test_joint_augmentation_matches_analytic_transform(kind):
    rng = np.random.default_rng(3 + KINDS.index(kind))
    p = random_solid(rng, kind)
    rgb, thick, _ = render(p, 96, 152)
    cfg = D.AugmentConfig(color_prob=0.0)
    for trial in range(4):
        A, zoom = D.sample_affine(rng, cfg)
        img, t = D.warp_pair(rgb, thick, A, zoom, 80)
        got = area_average(t, 19)
        want = analytic_target(p, A, zoom, 19)
        peak = want.max()
        assert peak > 0.05
        # discretisation of the 152-px thickness is the only error source
        assert np.abs(got - want).mean() < 0.02 * peak, (kind, trial)
        assert abs(got.sum() - want.sum()) < 0.03 * want.sum()
        # the image moved with the thickness: silhouettes agree cell by cell
        sil = D.silhouette_grid(img, 19)
        u, v = pixel_points(19 * 8)
        src = np.linalg.inv(A[:, :2]) @ np.stack([u.ravel() - A[0, 2], v.ravel() - A[1, 2]])
        inside = solid_fields(p, src[0].reshape(u.shape), src[1].reshape(u.shape))[2]
        cover = area_average(inside.astype(np.float32), 19)
        assert np.abs(sil - cover).mean() < 0.03, (kind, trial)


def test_sample_transform_uses_one_affine_for_image_and_target():
    rng = np.random.default_rng(11)
    p = random_solid(rng, "ellipsoid")
    p.update(cx=0.08, cy=-0.05)
    rgb, thick, _ = render(p, 64, 76)
    sample = {"__key__": "ellipsoid_m_000", "rgb.png": schema.encode_png(rgb),
              "thick.npy": schema.encode_npy(thick.astype(np.float16))}
    cfg = D.AugmentConfig()
    tf = D.SampleTransform(64, 19, cfg)
    out = tf(sample, np.random.default_rng(5))
    A, zoom = D.sample_affine(np.random.default_rng(5), cfg)  # the transform's first draw
    want = analytic_target(p, A, zoom, 19)
    assert out["image"].shape == (64, 64, 3) and out["image"].dtype == np.uint8
    assert out["target"].shape == (19, 19) and out["target"].dtype == np.float32
    assert np.abs(out["target"] - want).mean() < 0.03 * want.max()
    # unaugmented statistics come from the original view
    base = area_average(thick, 19)
    assert out["fg_count"] == (base > D.FOREGROUND).sum()
    # colour shifts change the image only
    tf0 = D.SampleTransform(64, 19, D.AugmentConfig(color_prob=0.0))
    out0 = tf0(sample, np.random.default_rng(5))
    np.testing.assert_array_equal(out0["target"], out["target"])
    assert not np.array_equal(out0["image"], out["image"])


def test_mirror_and_identity_are_exact():
    rng = np.random.default_rng(2)
    p = random_solid(rng, "cylinder")
    p.update(cx=0.1)
    rgb, thick, _ = render(p, 64, 76)
    flip = D.AugmentConfig(rotation=0, translate=0, scale=(1, 1), mirror=1.0, color_prob=0)
    A, zoom = D.sample_affine(rng, flip)
    img, t = D.warp_pair(rgb, thick, A, zoom, 64)
    np.testing.assert_allclose(t, thick[:, ::-1], atol=1e-5)
    np.testing.assert_array_equal(img, rgb[:, ::-1])
    img0, t0 = D.warp_pair(rgb, thick, None, 1.0, 64)
    np.testing.assert_array_equal(img0, rgb)
    # zoom scales thickness values: a centred sphere grows by the zoom factor
    q = {"kind": "ellipsoid", "cx": 0.0, "cy": 0.0, "phi": 0.0, "a": 0.2, "b": 0.2, "c": 0.2,
         "color": [0.5, 0.5, 0.5]}
    rgb, thick, _ = render(q, 64, 152)
    A = np.array([[1.07, 0, 0], [0, 1.07, 0]])
    _, t = D.warp_pair(rgb, thick, A, 1.07, 64)
    assert abs(t.max() / thick.max() - 1.07) < 0.01
    assert abs(t.sum() / thick.sum() - 1.07 ** 3) < 0.01  # area x value


def test_white_fill_outside():
    rgb = np.zeros((32, 32, 3), np.uint8)
    thick = np.ones((38, 38), np.float32)
    A = np.array([[0.8, 0, 0], [0, 0.8, 0]])
    img, t = D.warp_pair(rgb, thick, A, 0.8, 32)
    assert (img[0, 0] == 255).all() and (img[16, 16] == 0).all()
    assert t[0, 0] == 0 and abs(t[19, 19] - 0.8) < 1e-6


def test_train_loader_batches_and_determinism(shards_dir):
    cfg = D.LoaderConfig(input_size=48, grid=19, batch_size=4, num_workers=0,
                         shuffle_buffer=8, seed=1)
    it = iter(D.make_train_loader(shards_dir, "train", cfg))
    b = next(it)
    assert b["image"].shape == (4, 48, 48, 3) and b["image"].dtype == torch.uint8
    assert b["target"].shape == (4, 19, 19) and b["target"].dtype == torch.float32
    assert (b["target"] >= 0).all() and b["target"].max() > 0.05
    assert len(b["key"]) == 4
    # infinite: more batches than the split holds
    n = sum(1 for _, _ in zip(range(10), it))
    assert n == 10
    again = next(iter(D.make_train_loader(shards_dir, "train", cfg)))
    assert again["key"] == b["key"]
    torch.testing.assert_close(again["image"], b["image"])
    other = next(iter(D.make_train_loader(shards_dir, "train", cfg, start_step=7)))
    assert other["key"] != b["key"] or not torch.equal(other["image"], b["image"])
    x = D.normalize_images(b["image"], (0.5,) * 3, (0.5,) * 3)
    assert x.shape == (4, 3, 48, 48) and x.is_contiguous(memory_format=torch.channels_last)
    assert float(x.max()) == pytest.approx(1.0)  # white background


def test_loaders_split_by_rank(shards_dir):
    cfg = D.LoaderConfig(input_size=32, grid=19, batch_size=3, num_workers=0, augment=False)
    keys = {}
    for rank in range(2):
        keys[rank] = [k for b in D.make_eval_loader(shards_dir, "train", cfg, rank=rank, world=2)
                      for k in b["key"]]
    assert not set(keys[0]) & set(keys[1])
    assert len(keys[0]) + len(keys[1]) == D.split_info(shards_dir, "train").num_samples
    # cycled (non-resampled) training shards: each rank reads only its own shards
    tcfg = D.LoaderConfig(input_size=32, grid=19, batch_size=4, num_workers=0,
                          resampled=False, shuffle_buffer=0)
    seen = [set(), set()]
    for rank in range(2):
        it = iter(D.make_train_loader(shards_dir, "train", tcfg, rank=rank, world=2))
        for _ in range(6):
            seen[rank].update(next(it)["key"])
    assert not seen[0] & seen[1]


def test_eval_loader_with_workers_reads_everything_once(shards_dir):
    cfg = D.LoaderConfig(input_size=32, grid=19, batch_size=4, num_workers=2, augment=False)
    batches = list(D.make_eval_loader(shards_dir, "val", cfg))
    keys = [k for b in batches for k in b["key"]]
    assert len(keys) == len(set(keys)) == 10
    b = batches[0]
    assert b["silhouette"].shape[1:] == (19, 19)
    assert 0 <= float(b["silhouette"].min()) and float(b["silhouette"].max()) <= 1
    # validation target is the stored area average (up to float16 rounding)
    from shards import reader
    stored = {s["__key__"]: s["target"] for s in reader.iter_samples(shards_dir, "val")}
    for bb in batches:
        for k, t in zip(bb["key"], bb["target"]):
            np.testing.assert_allclose(t.numpy(), stored[k], atol=2e-3)


def test_bad_inputs_name_the_problem(tmp_path, shards_dir):
    with pytest.raises(ValueError, match="_info.json|manifest"):
        D.split_info(str(tmp_path), "train")
    with pytest.raises(ValueError, match="no split"):
        D.split_info(shards_dir, "nope")
    tf = D.SampleTransform(32, 19)
    with pytest.raises(ValueError, match="thick.npy"):
        tf({"__key__": "x_y_000", "rgb.png": b"123"})
    with pytest.raises(ValueError, match="x_y_000.*decodable"):
        tf({"__key__": "x_y_000", "rgb.png": b"123", "thick.npy": schema.encode_npy(
            np.zeros((19, 19), np.float16))})


def test_measure_framing_of_known_spheres(tmp_path):
    root = str(tmp_path)
    path = os.path.join(root, manifest.shard_name("train", 0))
    with wds.TarWriter(path, mtime=946684800) as w:
        for i, r in enumerate((0.1, 0.2, 0.3)):
            p = {"kind": "ellipsoid", "cx": 0.0, "cy": 0.0, "phi": 0.0, "a": r, "b": r, "c": r,
                 "color": [0.3, 0.3, 0.3]}
            rgb, thick, _ = render(p, 100, 38)
            w.write({"__key__": f"sphere_r{i}_000", "rgb.png": schema.encode_png(rgb),
                     "thick.npy": schema.encode_npy(thick.astype(np.float16))})
    manifest.write_manifest(root, manifest.build_manifest(
        [{"split": "train", "name": os.path.basename(path), "count": 3, "sha256": "-",
          "size": os.path.getsize(path)}]))
    f = D.measure_framing(root, "train")
    assert f["samples"] == 3
    assert f["fill"] == pytest.approx(0.4, abs=0.021)      # median diameter / image side
    assert f["fill_p10"] < 0.3 < 0.5 < f["fill_p90"]
