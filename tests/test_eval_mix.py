"""Training on a mix of shard folders and the evaluation report (per category, volume metric).

The evaluation shards are drawn by hand on the 19 x 19 grid (4 thickness pixels per cell), so
the occupancy o1 of every true mask is known: a face-on box fills its box (o1 = 1), a
two-level step fills 3/4 of it (o1 = 0.75), a plate is thinner than 1/32 everywhere (empty
true mask). Each sample's JSON records the object's extents and volume as
``thickgen.sample`` writes them (or, for the "cup", only the older ``mesh.solid`` record),
so the calibrated volume errors of the true masks and of L*W*H alone are hand-computable.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml

from shards import manifest, schema, writer
from shards.grid import area_average
from train_geometry import cli
from train_geometry import mixing
from train_geometry.data import FOREGROUND, LoaderConfig, make_eval_loader
from train_geometry.evaluate import evaluate
from train_geometry.features import geometric_features
from train_geometry.metrics import EvalReport
from train_geometry.train import TrainConfig, fit
from shards.objects import is_hollow, object_volume, read_object

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
T = 76            # thickness side: 4 pixels per grid cell
G = 19
SPHERE_R = 0.35   # image widths


def thickness(shape: str) -> np.ndarray:
    t = np.zeros((T, T), np.float32)
    if shape == "box":          # rows 4..12, columns 5..15 of the grid, 0.3 thick
        t[16:48, 20:60] = 0.3
    elif shape == "step":       # 8 x 12 cells, left half 0.3, right half 0.15: o1 = 0.75
        t[16:48, 16:40] = 0.3
        t[16:48, 40:64] = 0.15
    elif shape == "sphere":     # orthographic sphere, analytic thickness at pixel centres
        c = (np.arange(T) + 0.5) / T - 0.5
        u, v = np.meshgrid(c, c)
        t = (2 * np.sqrt(np.clip(SPHERE_R ** 2 - u ** 2 - v ** 2, 0, None))).astype(np.float32)
    elif shape == "plate":      # thinner than 1/32 everywhere
        t[16:56, 12:64] = 0.02
    else:
        raise AssertionError(shape)
    return t


# category -> (shape, extents L, W, H, true volume V)
OBJECTS = {
    "box": ("box", (2.0, 1.0, 0.5), 1.0),
    "step": ("step", (1.5, 1.0, 1.0), 0.75 * 1.5),
    "sphere": ("sphere", (1.0, 1.0, 1.0), math.pi / 6),
    "plate": ("plate", (1.0, 1.0, 0.05), 0.05),
    "cup": ("step", (1.2, 1.0, 1.0), 0.75 * 1.2),
}


def write_folder(root, per_split, prefix="", turn=0):
    """``per_split`` = {split: [category, ...]} -> real shards (2 per split) + ``_info.json``;
    ``turn``: quarter turns (``np.rot90``) of every image, thickness map, grid and mask."""
    os.makedirs(root, exist_ok=True)
    entries = []
    for split, cats in per_split.items():
        halves = (cats[: (len(cats) + 1) // 2], cats[(len(cats) + 1) // 2:])
        for si, part in enumerate(halves):
            name = manifest.shard_name(split, si)
            with writer.ShardWriter(os.path.join(root, name)) as w:
                for j, cat in enumerate(part):
                    shape, ext, vol = OBJECTS[cat]
                    t = np.ascontiguousarray(np.rot90(thickness(shape), turn))
                    rgb = np.full((T, T, 3), 255, np.uint8)
                    rgb[t > 0] = (90, 120, 200)
                    key = schema.make_key(f"{prefix}{cat}", f"{split}{si}m{j}", j)
                    meta = {"model_id": key, "category": cat, "seed": 0, "view": j,
                            "camera": {}, "units": "image_width"}
                    if cat == "cup":   # shards written before volume_world: mesh.solid only
                        meta["object"] = {"extents_world": list(ext)}
                        meta["mesh"] = {"solid": {"kind": "cup", "volume_reference": vol,
                                                  "closed": True}}
                    else:
                        meta["object"] = {"extents_world": list(ext), "volume_world": vol,
                                          "hollow": False}
                    w.write({"__key__": key, "rgb.png": schema.encode_png(rgb),
                             "thick.npy": schema.encode_npy(t.astype(np.float16)),
                             schema.grid_field(G): schema.encode_npy(
                                 area_average(t.astype(np.float16).astype(np.float32),
                                                     G).astype(np.float32)),
                             "mask.png": schema.encode_png(((t > 0) * 255).astype(np.uint8)),
                             "json": schema.encode_json(meta)})
            entries.append({"split": split, "name": name, "count": w.info.count,
                            "sha256": w.info.sha256, "size": w.info.size})
    manifest.write_manifest(root, manifest.build_manifest(entries))
    return str(root)


A_VAL = ["box", "box", "box", "step", "step", "sphere", "sphere", "plate", "plate", "cup"]
B_VAL = ["box", "box", "sphere"]


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("mix")
    a = write_folder(str(root / "a"), {"train": ["box", "step", "sphere"] * 16, "val": A_VAL},
                     prefix="srcA-")
    b = write_folder(str(root / "b"), {"train": ["box", "sphere"] * 8, "val": B_VAL},
                     prefix="srcB-")
    return a, b


def sphere_o1() -> float:
    t = area_average(thickness("sphere").astype(np.float16).astype(np.float32), G)
    return geometric_features(t)["o1"]


def calibrated(values) -> float:
    """Mean |r - median(r)| of ln(V / V_hat) values, by hand."""
    r = np.asarray(values, dtype=np.float64)
    return float(np.mean(np.abs(r - np.median(r))))


def small(data, out, **kw):
    base = dict(data_dir=data, out_dir=out, backbone="resnet18", input_size=64, head_channels=8,
                epochs=2, batch_size=16, lr=3e-3, warmup_steps=2, num_workers=0,
                shuffle_buffer=32, threads=1, progress=False, log_every=1, tensorboard=False)
    base.update(kw)
    return TrainConfig.from_dict(base)


# ----------------------------------------------------------------------------- object info

def test_object_volume_and_hollow_rules():
    assert object_volume({"solid": {"kind": "box", "volume_reference": 2.5}}) == (2.5, "exact")
    closed = {"volume": 1.5, "watertight": True, "winding_consistent": True, "bodies": 1}
    assert object_volume(closed) == (1.5, "mesh")
    for bad in ({"watertight": False}, {"bodies": 2}, {"winding_consistent": False}):
        assert object_volume({**closed, **bad}) == (None, None)
    assert object_volume(None) == (None, None)
    assert is_hollow("box", {"solid": {"kind": "cup"}}) is True
    assert is_hollow("cup", {"solid": {"kind": "sphere"}}) is False   # the solid kind decides
    assert is_hollow("coffee_mug") and is_hollow("Bowls") and is_hollow("storage-container")
    assert is_hollow("chair") is None and is_hollow(None) is None
    # new fields win; old shards fall back to mesh statistics
    assert read_object({"category": "x", "object": {"extents_world": [1, 2, 3],
                                                      "volume_world": None, "hollow": None},
                        "mesh": closed}) == {"category": "x", "extents": (1.0, 2.0, 3.0),
                                             "volume": None, "hollow": None}
    assert read_object({"category": "mug", "object": {"extents_world": [1, 2, 3]},
                        "mesh": closed})["volume"] == 1.5
    assert read_object({})["extents"] is None


def test_traced_volume_for_meshes_that_are_not_watertight():
    import trimesh
    from render.raycast import Tracer
    from thickgen.meshes import mesh_stats
    from thickgen.object_info import object_fields

    sphere = trimesh.creation.icosphere(4, radius=0.8)
    holed = sphere.copy()
    holed.update_faces(np.arange(len(holed.faces)) != 5)   # one triangle missing
    holed.remove_unreferenced_vertices()
    far = sphere.copy()
    far.apply_translation([2.0, 0.0, 0.0])
    pair = trimesh.util.concatenate([sphere, far])           # watertight, two bodies
    sheet = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]])
    for mesh, want in ((holed, sphere.volume), (pair, 2 * sphere.volume), (sheet, None)):
        stats = mesh_stats(mesh)
        assert stats["volume"] is None or stats["bodies"] != 1
        tracer = Tracer(mesh)
        got = object_fields("thing", stats, tracer)
        if want is None:   # a sheet is a shell: no volume
            assert (got["volume_world"], got["volume_method"]) == (None, None)
        else:
            assert got["volume_method"] == "traced"
            assert got["volume_world"] == pytest.approx(want, rel=2e-4)
        assert object_fields("thing", stats, tracer) == got   # cached per tracer
    # a watertight one-body mesh keeps its enclosed volume; without a tracer nothing is traced
    assert object_fields("x", mesh_stats(sphere), Tracer(sphere))["volume_method"] == "mesh"
    assert object_fields("x", mesh_stats(holed))["volume_world"] is None


@pytest.fixture(scope="module")
def solids_shards(tmp_path_factory):
    """Real generator shards: 10 built-in solids (one of each kind), 2 views each."""
    out = str(tmp_path_factory.mktemp("gen"))
    env = dict(os.environ, PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", "egl"),
               PYTHONPATH=ROOT, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "thickgen.cli", "generate", "solids:10", "--out", out,
           "--split", "val", "--source-split", "all", "--views-per-model", "2",
           "--rgb-size", "64",
           "--thickness-size", "76", "--workers", "1", "--no-progress"]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    return out


def test_generator_records_exact_volume_and_hollow(solids_shards):
    from shards.reader import iter_samples

    closed_form = {  # independent of Solid.volume: the textbook formulas, source units
        "box": lambda p: p["width"] * p["height"] * p["depth"],
        "sphere": lambda p: 4 / 3 * math.pi * p["radius"] ** 3,
        "cylinder": lambda p: math.pi * p["radius"] ** 2 * p["height"],
        "cone": lambda p: math.pi * p["radius"] ** 2 * p["height"] / 3,
        "torus": lambda p: 2 * math.pi ** 2 * p["major_radius"] * p["minor_radius"] ** 2,
        "shell": lambda p: 4 / 3 * math.pi * (p["radius"] ** 3
                                               - (p["radius"] - p["thickness"]) ** 3),
    }
    kinds = {}
    for s in iter_samples(solids_shards, "val"):
        m = s["meta"]
        obj, solid = m["object"], m["mesh"]["solid"]
        kind = solid["kind"]
        kinds[kind] = kinds.get(kind, 0) + 1
        scale = m["units"]["source_units_per_normalized_unit"]
        assert obj["volume_method"] == "exact"
        assert obj["hollow"] is (kind in ("tube", "cup", "bowl", "shell"))
        if kind in closed_form:
            assert obj["volume_world"] == pytest.approx(
                closed_form[kind](solid["params"]) / scale ** 3, rel=1e-9)
        if kind == "box":  # the object's own box: L * W * H is the volume
            assert np.prod(obj["extents_world"]) == pytest.approx(obj["volume_world"], rel=1e-6)
        if kind == "sphere":
            assert np.prod(obj["extents_world"]) * math.pi / 6 == pytest.approx(
                obj["volume_world"], rel=2e-3)  # tessellated extents vs exact radius
        assert read_object(m)["volume"] == obj["volume_world"]
    assert kinds == {k: 2 for k in ("box", "sphere", "cylinder", "cone", "torus", "capsule",
                                    "tube", "cup", "bowl", "shell")}


# ----------------------------------------------------------------------------- mixing

def test_mix_probabilities_semantics():
    np.testing.assert_allclose(mixing.mix_probabilities([None, None], [48, 16]), [0.75, 0.25])
    np.testing.assert_allclose(mixing.mix_probabilities([None, 0.3], [48, 16]), [0.7, 0.3])
    np.testing.assert_allclose(mixing.mix_probabilities([None, None, 0.2], [30, 10, 5]),
                               [0.6, 0.2, 0.2])
    np.testing.assert_allclose(mixing.mix_probabilities([2, 1], [1, 100]), [2 / 3, 1 / 3])
    with pytest.raises(ValueError, match="leaving nothing"):
        mixing.mix_probabilities([None, 1.0], [5, 5])
    assert mixing.parse_source("/d/x:0.25") == mixing.DataSource("/d/x", 0.25)
    assert mixing.parse_source("/d/x:v2") == mixing.DataSource("/d/x:v2", None)
    for bad in ("/d/x:0", "/d/x:-1", "/d/x:nan"):
        with pytest.raises(ValueError, match="positive"):
            mixing.parse_source(bad)
    with pytest.raises(ValueError, match="same folder"):
        mixing.parse_sources(["/d/x", "/d/./x:0.5"])


def _keys(loader, n):
    out, it = [], iter(loader)
    while len(out) < n:
        out += next(it)["key"]
    return out[:n]


def test_mix_stream_proportions_and_determinism(folders):
    a, b = folders
    cfg = LoaderConfig(input_size=32, grid=G, batch_size=50, num_workers=0, shuffle_buffer=64,
                       augment=False, seed=5)
    n = 3000
    for specs, p_b in (([a, f"{b}:0.3"], 0.3), ([a, b], 16 / 64), ([f"{a}:1", f"{b}:3"], 0.75)):
        mix = mixing.resolve_mix(specs, "train")
        keys = _keys(mixing.make_train_loader(mix, "train", cfg), n)
        share = np.mean([k.startswith("srcB") for k in keys])
        sigma = math.sqrt(p_b * (1 - p_b) / n)
        assert abs(share - p_b) < 4 * sigma, (specs, share)
    mix = mixing.resolve_mix([a, f"{b}:0.3"], "train")
    first = _keys(mixing.make_train_loader(mix, "train", cfg), 300)
    assert _keys(mixing.make_train_loader(mix, "train", cfg), 300) == first
    other = dataclasses.replace(cfg, seed=6)
    assert _keys(mixing.make_train_loader(mix, "train", other), 300) != first
    # resumed streams start from their step: deterministic, and not a replay of step 0
    later = _keys(mixing.make_train_loader(mix, "train", cfg, start_step=7), 300)
    assert later == _keys(mixing.make_train_loader(mix, "train", cfg, start_step=7), 300)
    assert later != first
    # loader worker processes: same proportions, same batches run to run
    cfg2 = dataclasses.replace(cfg, num_workers=2)
    k2 = _keys(mixing.make_train_loader(mix, "train", cfg2), 1000)
    assert k2 == _keys(mixing.make_train_loader(mix, "train", cfg2), 1000)
    assert abs(np.mean([k.startswith("srcB") for k in k2]) - 0.3) < 4 * math.sqrt(.21 / 1000)


def test_fit_on_a_mix_records_sources_and_resumes(folders, tmp_path, caplog):
    a, b = folders
    out = str(tmp_path / "run")
    first = fit(small((a, f"{b}:0.3"), out, stop_after=3))
    assert first.step == 3 and first.steps_per_epoch == (48 + 16) // 16
    second = fit(small((a, f"{b}:0.3"), out, resume=True))
    assert second.resumed_from_step == 3 and second.step == 8
    with open(os.path.join(out, "config.yaml")) as f:
        cfg = yaml.safe_load(f)
    assert cfg["train"]["data_dir"] == [a, f"{b}:0.3"]
    src = cfg["resolved"]["sources"]
    assert [s["path"] for s in src] == [os.path.abspath(a), os.path.abspath(b)]
    assert [s["weight"] for s in src] == [None, 0.3]
    assert [s["probability"] for s in src] == pytest.approx([0.7, 0.3])
    assert [s["samples"] for s in src] == [48, 16]
    # an epoch draws 4 steps x 16 = 64 samples: 0.7 * 64 / 48 and 0.3 * 64 / 16 passes
    assert [s["passes_per_epoch"] for s in src] == pytest.approx([0.7 * 64 / 48, 0.3 * 64 / 16])
    assert cfg["resolved"]["train_samples"] == 64
    ck = torch.load(second.last_checkpoint, map_location="cpu", weights_only=True)
    assert [s["probability"] for s in ck["extra"]["data_sources"]] == pytest.approx([0.7, 0.3])
    assert TrainConfig.from_dict(ck["extra"]["train_config"]).data_dir == (a, f"{b}:0.3")
    # validation read both folders' val splits: 10 + 3 samples
    assert [h for h in second.history if h["split"] == "val"][-1]["samples"] == 13
    with caplog.at_level(logging.WARNING, logger="train_geometry.train"):
        fit(small((a, f"{b}:0.5"), out, resume=True, epochs=3))
    assert "another data mix" in caplog.text


# ----------------------------------------------------------------------------- report

def _report(folders, predict, categories=None):
    """EvalReport over the real eval loader of both folders with ``predict(batch)``."""
    cfg = LoaderConfig(input_size=32, grid=G, batch_size=4, num_workers=0, augment=False)
    rep = EvalReport(worst_k=2)
    for batch in make_eval_loader(list(folders), "val", cfg, with_meta=True,
                                  categories=categories):
        pred = predict(batch)
        rep.update(batch, pred, batch["silhouette"] * 0.2, [0.0] * len(pred))
    return rep.result()


def fill_boxes(batch):
    """0.2 over the bounding rectangle of each true mask (o1 = 1)."""
    out = torch.zeros_like(batch["target"])
    for i, t in enumerate(batch["target"]):
        rows, cols = np.nonzero(t.numpy() > FOREGROUND)
        if len(rows):
            out[i, rows.min():rows.max() + 1, cols.min():cols.max() + 1] = 0.2
    return out


def test_volume_metric_on_hand_computable_masks(folders):
    oracle = _report(folders, lambda b: b["target"].clone())
    s = math.log(math.pi / 6 / sphere_o1())
    # views with a volume and a non-empty true mask: 5 boxes, 2 steps, 1 cup, 3 spheres
    vol = oracle["volume"]
    assert vol["views"] == 11
    assert vol["excluded"] == {"empty_true": 2, "empty_model": 0, "no_volume": 0}
    lwh = [0.0] * 5 + [math.log(0.75)] * 3 + [math.log(math.pi / 6)] * 3
    true = [0.0] * 8 + [s] * 3
    assert vol["error"]["lwh"] == pytest.approx(calibrated(lwh), abs=1e-12)
    assert vol["error"]["lwh"] == pytest.approx(
        (5 * -math.log(0.75) + 3 * abs(math.log(math.pi / 6) - math.log(0.75))) / 11)
    assert vol["error"]["true"] == pytest.approx(calibrated(true), abs=1e-12)
    assert vol["log_scale"]["lwh"] == pytest.approx(math.log(0.75))
    assert vol["error"]["model"] == vol["error"]["true"] and vol["gap_closed"] == 1.0
    assert abs(sphere_o1() / (math.pi / 6) - 1) < 0.1   # the 19-cell sphere is near pi/6
    # a prediction that fills each box uniformly is L*W*H again: it closes none of the gap
    flat = _report(folders, fill_boxes)
    assert flat["volume"]["error"]["model"] == pytest.approx(vol["error"]["lwh"])
    assert flat["volume"]["gap_closed"] == pytest.approx(0.0, abs=1e-12)
    # groups use the global calibration: the steps have no error with either mask
    step = oracle["categories"]["step"]["volume"]
    assert step["views"] == 2 and step["error"]["true"] == 0.0
    assert step["error"]["lwh"] == pytest.approx(0.0, abs=1e-12)
    box = oracle["categories"]["box"]["volume"]
    assert box["error"]["lwh"] == pytest.approx(-math.log(0.75))
    # counts per category, hollow (the cup, known from its solid kind) and thin (the plates)
    assert {c: g["num_samples"] for c, g in oracle["categories"].items()} == {
        "box": 5, "step": 2, "sphere": 3, "plate": 2, "cup": 1}
    assert oracle["hollow"]["num_samples"] == 1 and oracle["thin"]["num_samples"] == 2
    assert oracle["thin"]["volume"] is None   # an empty true mask has no volume estimate
    assert oracle["masks"]["nonempty_true"] == 11 and oracle["masks"]["empty_true"] == 2
    assert oracle["masks"]["model"] == {"empty_pred_share": 0.0, "false_fg_share": 0.0}
    assert oracle["categories"]["box"]["model"]["mae"] == 0.0


def test_empty_masks_are_counted_not_scored(folders):
    def no_spheres(b):
        keep = torch.tensor([m["category"] != "sphere" for m in b["meta"]], dtype=torch.float32)
        p = b["target"] * keep[:, None, None]
        p[[m["category"] == "plate" for m in b["meta"]]] = 0.1   # thin objects made thick
        return p
    rep = _report(folders, no_spheres)
    assert rep["masks"]["model"]["empty_pred_share"] == pytest.approx(3 / 11)
    assert rep["masks"]["model"]["false_fg_share"] == 1.0
    assert rep["volume"]["views"] == 8
    assert rep["volume"]["excluded"]["empty_model"] == 3
    assert rep["categories"]["sphere"]["masks"]["model"]["empty_pred_share"] == 1.0
    assert rep["categories"]["sphere"]["volume"] is None
    assert rep["thin"]["masks"]["model"]["false_fg_share"] == 1.0
    assert rep["thin"]["model"]["max_err"] == pytest.approx(0.1 - 0.02, abs=1e-3)
    only = _report(folders, lambda b: b["target"].clone(), categories=["cup", "plate"])
    assert sorted(only["categories"]) == ["cup", "plate"]
    assert only["hollow"]["num_samples"] == 1 and only["thin"]["num_samples"] == 2


@pytest.fixture(scope="module")
def checkpoint(folders, tmp_path_factory):
    a, b = folders
    res = fit(small((a, b), str(tmp_path_factory.mktemp("ck")), epochs=1, steps_per_epoch=40,
                    val_split=None, log_every=10))
    return res.best_checkpoint


def test_evaluate_several_folders_and_categories(checkpoint, folders, tmp_path):
    a, b = folders
    png = str(tmp_path / "worst.png")
    res = evaluate(checkpoint, [a, b], "val", num_workers=0, worst_png=png, worst_k=2,
                   categories=["box", "sphere"])
    assert res["num_samples"] == 8 and res["data"] == [a, b]
    assert res["categories_filter"] == ["box", "sphere"]
    assert {c: g["num_samples"] for c, g in res["categories"].items()} == {"box": 5,
                                                                           "sphere": 3}
    for cat in ("box", "sphere"):
        path = res["categories"][cat]["worst_png"]
        assert path == str(tmp_path / f"worst_{cat}.png") and os.path.getsize(path) > 1000
    # the true-mask and L*W*H errors do not depend on the model: recompute them by hand
    # from the views that entered (a view the model predicts empty is left out)
    v = {c: (res["categories"][c]["volume"] or {}).get("views", 0) for c in ("box", "sphere")}
    assert res["volume"]["views"] == sum(v.values())
    assert res["volume"]["excluded"]["empty_model"] == 8 - sum(v.values())
    s = math.log(math.pi / 6 / sphere_o1())
    assert res["volume"]["error"]["true"] == pytest.approx(
        calibrated([0.0] * v["box"] + [s] * v["sphere"]), abs=1e-9)
    assert res["volume"]["error"]["lwh"] == pytest.approx(
        calibrated([0.0] * v["box"] + [math.log(math.pi / 6)] * v["sphere"]), abs=1e-9)
    e = res["volume"]["error"]
    if e["lwh"] > e["true"]:
        assert res["volume"]["gap_closed"] == pytest.approx(
            (e["lwh"] - e["model"]) / (e["lwh"] - e["true"]))
    # every view once: both folders, no filter
    full = evaluate(checkpoint, [a, b], "val", num_workers=0)
    assert full["num_samples"] == 13 and full["thin"]["num_samples"] == 2
    assert sum(g["num_samples"] for g in full["categories"].values()) == 13
    with pytest.raises(ValueError, match="no samples of categories"):
        evaluate(checkpoint, [a], "val", num_workers=0, categories=["chair"])


def test_evaluate_tta_is_the_paper_median_and_exactly_equivariant(checkpoint, tmp_path,
                                                                  capsys):
    # the same views turned a quarter: with the median over the 8 flips/rotations the
    # predicted grids turn with the images (the 8 inputs are the same set), so every metric
    # is the same; one forward pass is not equivariant and scores them differently
    cats = {"val": ["box", "step", "step", "cup"]}
    plain = write_folder(str(tmp_path / "plain"), cats)
    turned = write_folder(str(tmp_path / "turned"), cats, turn=1)
    keys = ("mae", "fg_mae", "iou", "sum_rel_err", "max_err")
    res = {(d, tta): evaluate(checkpoint, d, "val", num_workers=0, tta=tta)
           for d in (plain, turned) for tta in (None, "median")}
    a, b = res[plain, "median"], res[turned, "median"]
    assert a["tta"] == "median" and res[plain, None]["tta"] is None
    for k in keys:
        assert a["model"][k] == pytest.approx(b["model"][k], abs=1e-6), k
    # baselines and targets are not transformed: the same with and without TTA
    assert a["baselines"] == res[plain, None]["baselines"]
    assert max(abs(res[plain, None]["model"][k] - res[turned, None]["model"][k])
               for k in keys) > 1e-4
    # the median of 8 differs from one pass (the model is not equivariant by itself)
    assert abs(a["model"]["mae"] - res[plain, None]["model"]["mae"]) > 1e-6
    # the CLI flag: --tta alone is the median, recorded in the JSON
    out = str(tmp_path / "tta.json")
    assert cli.main(["eval", "--checkpoint", checkpoint, "--data", plain, "--out", out,
                     "--workers", "0", "--worst-k", "0", "--tta"]) == 0
    assert "TTA (median of 8 flips/rotations)" in capsys.readouterr().out
    with open(out) as f:
        js = json.load(f)
    assert js["tta"] == "median" and js["model"]["mae"] == pytest.approx(a["model"]["mae"])
    with pytest.raises(ValueError, match="tta must be"):
        evaluate(checkpoint, plain, "val", num_workers=0, tta="max")


def test_evaluate_generator_shards(checkpoint, solids_shards):
    res = evaluate(checkpoint, solids_shards, "val", num_workers=0)
    assert res["num_samples"] == 20
    assert {c: g["num_samples"] for c, g in res["categories"].items()} == {
        k: 2 for k in ("box", "sphere", "cylinder", "cone", "torus", "capsule", "tube", "cup",
                       "bowl", "shell")}
    assert res["hollow"]["num_samples"] == 8
    vol = res["volume"]
    ex = vol["excluded"]
    assert ex["no_volume"] == 0 and vol["views"] + ex["empty_true"] + ex["empty_model"] >= 20
    for k in ("model", "true", "lwh"):
        assert 0 <= vol["error"][k] < 2
    json.dumps(res)  # serialisable as written by --out


def test_cli_fit_mix_and_eval_categories(folders, tmp_path, capsys):
    a, b = folders
    out = str(tmp_path / "cli")
    rc = cli.main(["fit", "--data", a, "--data", f"{b}:0.3", "--out", out, "--backbone",
                   "resnet18", "--input-size", "64", "--head-channels", "8", "--epochs", "1",
                   "--steps-per-epoch", "2", "--batch-size", "8", "--workers", "0",
                   "--threads", "1", "--no-progress", "--no-tensorboard", "--val-split", ""])
    assert rc == 0
    with open(os.path.join(out, "config.yaml")) as f:
        src = yaml.safe_load(f)["resolved"]["sources"]
    assert [s["probability"] for s in src] == pytest.approx([0.7, 0.3])
    path = str(tmp_path / "e.json")
    rc = cli.main(["eval", "--checkpoint", os.path.join(out, "best.pt"), "--data", a,
                   "--data", b, "--categories", "box,step", "--workers", "0", "--out", path])
    assert rc == 0
    text = capsys.readouterr().out
    assert "volume, calibrated mean |ln V_hat/V|" in text and "  box" in text
    with open(path) as f:
        res = json.load(f)
    assert res["num_samples"] == 7 and sorted(res["categories"]) == ["box", "step"]
    assert os.path.exists(str(tmp_path / "e_worst_box.png"))
    assert cli.main(["eval", "--checkpoint", os.path.join(out, "best.pt"), "--data",
                     f"{a}:0.5"]) == 2
