"""Mesh sources on miniature ShapeNetCore v2 / v1 trees and mesh folders built from real scans."""

import csv
import hashlib
import json
import os
import sys

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from test_meshes import axis_matrix, stl_to_obj, textured_obj, write_obj, ycb_mesh  # noqa: E402

from thickgen import cli  # noqa: E402
from thickgen.failures import FailureLog, MeshLoadError, append_denylist  # noqa: E402
from thickgen.sources import (MeshRecord, assign_split, open_source, parse_spec,  # noqa: E402
                              read_split_file, sanitize_id)

TAXONOMY = [  # as ShapeNetCore writes it: every synset, children listed by id
    {"synsetId": "03797390", "name": "mug", "children": [], "numInstances": 214},
    {"synsetId": "02876657", "name": "bottle", "children": ["02823428", "03983396"],
     "numInstances": 498},
    {"synsetId": "02823428", "name": "beer bottle", "children": [], "numInstances": 11},
    {"synsetId": "03983396", "name": "pop bottle,soda bottle", "children": [], "numInstances": 19},
    {"synsetId": "02946921", "name": "can,tin,tin can", "children": [], "numInstances": 108},
]


def mid(name):
    """A ShapeNet-like 32-hex model id."""
    return hashlib.md5(name.encode()).hexdigest()


def write_model_json(models_dir, model_id):
    """model_normalized.json as ShapeNetCore v2 writes it (id, numVertices, min, max, centroid)."""
    m = trimesh.load(os.path.join(models_dir, "model_normalized.obj"), force="mesh", process=False)
    info = {"max": m.bounds[1].tolist(), "centroid": m.vertices.mean(axis=0).tolist(),
            "id": model_id, "numVertices": int(len(m.vertices)), "min": m.bounds[0].tolist()}
    with open(os.path.join(models_dir, "model_normalized.json"), "w") as f:
        json.dump(info, f)


def nose_mesh():
    """A unit box with a pyramid nose to +X (tip at x = 2): v1's front direction."""
    box = trimesh.creation.box()
    tip = np.array([[2.0, 0.0, 0.0]])
    base = np.array([[0.5, -0.3, -0.3], [0.5, 0.3, -0.3], [0.5, 0.3, 0.3], [0.5, -0.3, 0.3]])
    nose = trimesh.convex.convex_hull(np.vstack([tip, base]))
    return trimesh.util.concatenate([box, nose])


@pytest.fixture(scope="session")
def v2_tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("ShapeNetCore.v2")
    (root / "taxonomy.json").write_text(json.dumps(TAXONOMY))

    def models(synset, name):
        d = root / synset / mid(name) / "models"
        d.mkdir(parents=True)
        return d

    for synset, name, scan in [("03797390", "mug_a", "025_mug"),
                               ("02876657", "bottle_a", "021_bleach_cleanser"),
                               ("02946921", "can_a", "002_master_chef_can")]:
        d = models(synset, name)
        stl_to_obj(scan, str(d / "model_normalized.obj"))
        write_model_json(str(d), mid(name))
    # textured, MTL -> ../images/texture0.png as ShapeNetCore v2 does
    d = models("03797390", "tex_b")
    textured_obj(str(d), name="model_normalized", tex_ref="../images/texture0.png",
                 tex_file=os.path.join("..", "images", "texture0.png"))
    write_model_json(str(d), mid("tex_b"))
    # MTL present, its texture missing: loads in the material's colour
    d = models("03797390", "notex_f")
    textured_obj(str(d), name="model_normalized", tex_ref="../images/texture9.jpg",
                 write_texture=False)
    # broken models
    (root / "03797390" / mid("empty_c")).mkdir()                       # empty model folder
    d = models("03797390", "garbage_d")
    (d / "model_normalized.obj").write_bytes(np.random.default_rng(0).bytes(3000))
    d = models("03797390", "nomtl_e")                                  # mtllib points at nothing
    write_obj(str(d / "model_normalized.obj"), [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]],
              mtllib="model_normalized.mtl", materials=[("m", slice(0, 1))])
    d = models("03797390", "zero_g")                                   # zero vertices
    (d / "model_normalized.obj").write_text("# exported empty\no nothing\n")
    return root


V1_FROM_V2 = axis_matrix("shapenet_v1").T  # v2 frame -> v1 frame (-Z front -> +X front)


@pytest.fixture(scope="session")
def v1_tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("ShapeNetCore.v1")
    (root / "taxonomy.json").write_text(json.dumps(TAXONOMY))
    d = root / "03797390" / mid("mug_a")
    d.mkdir(parents=True)
    stl_to_obj("025_mug", str(d / "model.obj"), rotation=V1_FROM_V2)  # same mug, v1 frame
    d = root / "03797390" / mid("nose")
    d.mkdir(parents=True)
    nose = nose_mesh()
    write_obj(str(d / "model.obj"), nose.vertices, nose.faces)
    with open(root / "03797390.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["fullId", "wnsynset", "wnlemmas", "up", "front", "name", "tags"])
        for name, title in (("mug_a", "coffee mug"), ("nose", "nose")):
            w.writerow([f"3dw.{mid(name)}", "n03797390", "mug", "0\\,1\\,0", "1\\,0\\,0", title, ""])
    return root


# --------------------------------------------------------------------------- shapenet

def test_v2_discovery_counts_categories_and_failures(v2_tree):
    src = open_source(f"shapenet:{v2_tree}")
    recs = src.records()
    assert len(recs) == 8 and len(src) == 8
    assert src.categories() == {"bottle": 1, "can": 1, "mug": 6}
    assert {r.source for r in recs} == {"shapenet-v2"}
    assert all(r.path.endswith(os.path.join("models", "model_normalized.obj")) for r in recs)
    assert [r.id for r in recs] == sorted(r.id for r in recs)
    assert all("." not in r.id and "." not in r.category for r in recs)
    r = src.get(mid("can_a"))
    assert r.meta["synset"] == "02946921" and r.meta["synset_name"] == "can,tin,tin can"
    [fail] = src.failures
    assert fail.id == mid("empty_c") and fail.stage == "discover" and "no model file" in fail.error


def test_v2_loading_good_and_broken_models(v2_tree):
    src = open_source(f"shapenet:{v2_tree}")
    tex = src.load(mid("tex_b"))
    assert tex.stats["textured_parts"] == 1 and tex.record.id == mid("tex_b")
    notex = src.load(mid("notex_f"))
    assert notex.stats["textured_parts"] == 0
    assert notex.stats["missing_files"] == ["../images/texture9.jpg"]
    errors = {}
    for name in ("garbage_d", "zero_g"):
        with pytest.raises(MeshLoadError) as exc:
            src.load(mid(name))
        errors[name] = exc.value
    assert "zero vertices" in errors["zero_g"].reason
    # a missing MTL keeps the geometry (default material), unless materials are strict
    nomtl = src.load(mid("nomtl_e"))
    assert nomtl.stats["faces"] > 0 and nomtl.stats["missing_files"]
    strict = open_source(f"shapenet:{v2_tree}", prepare={"strict_materials": True})
    with pytest.raises(MeshLoadError, match="missing MTL"):
        strict.load(mid("nomtl_e"))
    assert errors["garbage_d"].path.endswith("model_normalized.obj")
    can = src.load(mid("can_a"))
    assert can.stats["watertight"]
    assert np.linalg.norm(can.trace_mesh.vertices, axis=1).max() == pytest.approx(1)


def test_synset_selection_by_name_and_id(v2_tree):
    assert open_source(f"shapenet:{v2_tree}", synsets=("mug",)).categories() == {"mug": 6}
    two = open_source(f"shapenet:{v2_tree}", synsets="tin,02876657")
    assert two.categories() == {"bottle": 1, "can": 1}
    assert len(open_source(f"shapenet:{v2_tree}", synsets=["03797390", "Mug"])) == 6
    with pytest.raises(ValueError, match="no synset named 'sofa'"):
        open_source(f"shapenet:{v2_tree}", synsets=["sofa"])
    with pytest.raises(ValueError, match="synset 04256520 not found"):
        open_source(f"shapenet:{v2_tree}", synsets=["04256520"])


def test_v1_is_detected_and_turned_to_the_v2_frame(v1_tree, v2_tree):
    v1 = open_source(f"shapenet:{v1_tree}")
    assert {r.source for r in v1.records()} == {"shapenet-v1"} and v1.categories() == {"mug": 2}
    assert v1.get(mid("mug_a")).meta["v1_name"] == "coffee mug"
    # the same real mug stored in both frames loads identically
    a = v1.load(mid("mug_a")).trace_mesh.vertices
    b = open_source(f"shapenet:{v2_tree}").load(mid("mug_a")).trace_mesh.vertices
    assert a.shape == b.shape
    assert cKDTree(b).query(a)[0].max() < 1e-9
    # a nose pointing to v1's front (+X) ends up pointing to -Z
    loaded = v1.load(mid("nose"))
    v = loaded.trace_mesh.vertices
    tip = loaded.transform @ [2.0, 0.0, 0.0, 1.0]
    assert cKDTree(v).query(tip[:3])[0] < 1e-9
    assert tip[2] == pytest.approx(v[:, 2].min()) and abs(tip[0]) < 1e-9 and abs(tip[1]) < 1e-9
    assert np.median(v[:, 2]) > 0.1  # the bulk (the box) lies behind the nose, toward +Z


# --------------------------------------------------------------------------- splits

def test_model_level_splits_are_deterministic_and_stable():
    a = open_source("solids:200", split_seed=7)
    b = open_source("solids:200", split_seed=7)
    assert [(r.id, r.split) for r in a.records()] == [(r.id, r.split) for r in b.records()]
    counts = {s: len(a.records(s)) for s in ("train", "val", "test")}
    assert sum(counts.values()) == 200 and 130 <= counts["train"] <= 190 and counts["val"] > 5
    ids = {s: {r.id for r in a.records(s)} for s in counts}
    assert not (ids["train"] & ids["val"]) and not (ids["train"] & ids["test"])
    # one model's split depends on (seed, id) only: a smaller source agrees, another seed differs
    small = {r.id: r.split for r in open_source("solids:50", split_seed=7).records()}
    assert all(small[r.id] == r.split for r in a.records() if r.id in small)
    other = open_source("solids:200", split_seed=8)
    assert [r.split for r in other.records()] != [r.split for r in a.records()]
    assert assign_split("x", 0, {"train": 0.0, "test": 1.0}) == "test"


def test_split_files_csv_and_json(v2_tree, tmp_path):
    # ShapeNet's all.csv layout: id,synsetId,subSynsetId,modelId,split
    p = tmp_path / "all.csv"
    with open(p, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["id", "synsetId", "subSynsetId", "modelId", "split"])
        w.writerow([1, "03797390", "03797390", mid("mug_a"), "test"])
        w.writerow([2, "02946921", "02946921", mid("can_a"), "val"])
    src = open_source(f"shapenet:{v2_tree}", split_file=str(p))
    assert src.get(mid("mug_a")).split == "test" and src.get(mid("can_a")).split == "val"
    assert src.get(mid("bottle_a")).split == "unlisted"
    j = tmp_path / "split.json"
    j.write_text(json.dumps({"train": [mid("mug_a")], "test": [mid("can_a")]}))
    assert open_source(f"shapenet:{v2_tree}", split_file=str(j)).get(mid("can_a")).split == "test"
    assert read_split_file(str(p))[mid("mug_a")] == "test"
    with pytest.raises(ValueError, match="split fractions"):
        open_source("solids:10", split_fractions=(0.5, 0.6))


# --------------------------------------------------------------------------- folders, solids, denyl

def test_mesh_folder_categories_ids_and_manifest(tmp_path):
    root = tmp_path / "scans"
    stl_to_obj("013_apple", str(root / "fruit" / "apple.v2.obj"))      # dot in the name
    stl_to_obj("014_lemon", str(root / "fruit" / "deep" / "lemon.obj"))
    (root / "dish").mkdir()
    ycb_mesh("024_bowl").export(str(root / "dish" / "bowl.stl"))
    ycb_mesh("029_plate").export(str(root / "dish" / "bowl.ply"))      # same stem, other format
    (root / "notes.txt").write_text("not a mesh")
    src = open_source(f"meshes:{root}")
    assert src.categories() == {"dish": 2, "fruit": 2}
    ids = [r.id for r in src.records()]
    assert ids == sorted(["fruit_apple_v2", "fruit_deep_lemon", "dish_bowl_stl", "dish_bowl_ply"])
    parent = open_source(f"meshes:{root}", category_from="parent")
    assert parent.get("fruit_deep_lemon").category == "deep"
    manifest = tmp_path / "m.csv"
    manifest.write_text("path,category\nscans/fruit/apple.v2.obj,apple\nscans/missing.obj,ghost\n")
    m = open_source(f"meshes:{root}", manifest=str(manifest))
    assert m.categories() == {"apple": 1}
    assert m.failures[0].error == "file listed in manifest not found"
    # the plate was written +Y up: it lies flat (thin along Y); read as +Z up, Y turns into -Z
    up = open_source(f"meshes:{root}").load("dish_bowl_ply").trace_mesh.vertices
    assert 5 * np.ptp(up[:, 1]) < np.ptp(up[:, 0])
    turned = open_source(f"meshes:{root}", axes="z_up").load("dish_bowl_ply").trace_mesh.vertices
    assert 5 * np.ptp(turned[:, 2]) < np.ptp(turned[:, 0])
    assert cKDTree(turned).query(up @ axis_matrix("z_up").T)[0].max() < 1e-9


def test_solids_source_is_deterministic_per_model():
    src = open_source("solids:24", seed=3)
    recs = src.records()
    from thickgen.solids import KINDS
    assert set(src.categories()) == set(KINDS)
    assert recs[0].id.split("_")[-1].isdigit() and all(r.path == "" for r in recs)
    a = src.load(recs[5])
    again = open_source("solids:3000", seed=3).load(recs[5].id)  # other models play no part
    assert np.array_equal(a.trace_mesh.vertices, again.trace_mesh.vertices)
    assert a.stats["watertight"] == a.stats["solid"]["closed"]
    if a.stats["volume"] is not None:
        assert a.stats["volume"] == pytest.approx(a.stats["solid"]["volume_reference"], rel=0.05)
    assert np.linalg.norm(a.trace_mesh.vertices, axis=1).max() == pytest.approx(1.0)


def test_denylist_and_failures_log(v2_tree, tmp_path):
    deny = tmp_path / "denylist.txt"
    deny.write_text("# id reason\n")
    append_denylist(deny, mid("can_a"), "hollow scan, wrong thickness")
    deny.write_text(deny.read_text() + f"meshes/{mid('bottle_a')} only for mesh folders\n")
    src = open_source(f"shapenet:{v2_tree}", denylist=str(deny),
                      prepare={"strict_materials": True})
    assert len(src) == 7 and mid("bottle_a") in {r.id for r in src.records()}
    assert src.denied == {mid("can_a"): "hollow scan, wrong thickness"}
    with pytest.raises(KeyError, match="denylisted"):
        src.get(mid("can_a"))
    log = FailureLog(tmp_path / "run" / "failures.jsonl")
    for r in src.records():  # what the generator does
        try:
            src.load(r)
        except MeshLoadError as exc:
            log.record(r.id, exc.stage, exc, source=str(src))
    got = {f.id: f for f in log.read()}
    assert set(got) == {mid("garbage_d"), mid("nomtl_e"), mid("zero_g")}
    assert got[mid("zero_g")].error == "zero vertices" and got[mid("zero_g")].path.endswith(".obj")
    with open(log.path, "a") as f:
        f.write('{"id": "torn')  # a torn last line is skipped
    assert len(log.read()) == 3


def test_spec_parsing_and_sanitising():
    assert parse_spec("solids") == ("solids", None)
    assert parse_spec("meshes:C:\\x") == ("meshes", "C:\\x")
    for bad in ("", "objaverse:/x", "meshes:", "solids:abc"):
        with pytest.raises(ValueError):
            open_source(bad)
    assert sanitize_id("a.b c/d") == "a_b_c_d"
    r = MeshRecord("x", "y", "solids", "", "train", {"a": 1})
    with pytest.raises(AttributeError):
        r.id = "z"


# --------------------------------------------------------------------------- CLI

def test_cli_sources_json_and_inspect(v2_tree, capsys, tmp_path):
    assert cli.main(["sources", f"shapenet:{v2_tree}", "--json", "--check",
                     "--strict-materials"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["models"] == 5 and out["found"] == 9
    assert out["categories"] == {"bottle": 1, "can": 1, "mug": 3}
    assert sum(out["splits"].values()) == 5
    reasons = {f["id"]: f["error"] for f in out["failed"]}
    assert set(reasons) == {mid(n) for n in ("empty_c", "garbage_d", "nomtl_e", "zero_g")}
    failures = tmp_path / "failures.jsonl"
    assert cli.main(["sources", f"shapenet:{v2_tree}", "--json", "--check", "-j", "2",
                     "--failures", str(failures), "--strict-materials"]) == 0
    assert json.loads(capsys.readouterr().out) == out  # same answer with 2 processes
    broken = {mid(n) for n in ("garbage_d", "nomtl_e", "zero_g")}
    assert {f.id for f in FailureLog(failures).read()} == broken
    assert cli.main(["sources", f"shapenet:{v2_tree}", "--synsets", "mug"]) == 0
    text = capsys.readouterr().out
    assert "mug" in text and "bottle" not in text and "failed" in text
    assert cli.main(["inspect", f"shapenet:{v2_tree}", mid("can_a"), "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["watertight"] and stats["faces"] > 1000 and stats["category"] == "can"
    assert cli.main(["inspect", f"shapenet:{v2_tree}", mid("zero_g")]) == 1
    assert "zero vertices" in capsys.readouterr().out
    assert cli.main(["inspect", f"shapenet:{v2_tree}", "nope"]) == 2
    assert cli.main(["sources", "solids:20", "--synsets", "mug"]) == 2


def test_source_options_are_checked_and_prepare_takes_a_dict(tmp_path):
    """Options from JSON configs / --source-option: unknown names and bad values are clear
    errors; ``prepare`` may be a plain dict (as a config file gives it)."""
    with pytest.raises(ValueError, match="unknown option.*bogus"):
        open_source("solids:3", bogus=1)
    with pytest.raises(ValueError, match="unknown option.*synsets"):
        open_source(f"meshes:{tmp_path}", synsets="mug")
    with pytest.raises(ValueError, match="positive integer, got 'abc'"):
        open_source("solids", n="abc")
    root = tmp_path / "m"
    (root / "a").mkdir(parents=True)
    trimesh.creation.icosphere(subdivisions=3).export(str(root / "a" / "ball.stl"))  # 1280 faces
    src = open_source(f"meshes:{root}", prepare={"max_faces": 1000})
    with pytest.raises(MeshLoadError, match="1280 faces > max_faces 1000"):
        src.load(src.records()[0])
    src = open_source(f"meshes:{root}", prepare={"max_faces": 1000, "face_limit": "simplify"})
    assert src.load(src.records()[0]).stats["simplified"]["to"] <= 1000
    with pytest.raises(ValueError, match="unknown options.*max_face"):
        open_source(f"meshes:{root}", prepare={"max_face": 10})


def test_user_paths_in_options_are_expanded(tmp_path, monkeypatch):
    """``~`` in cache, split-file, denylist and manifest options (JSON configs and
    --source-option do not go through a shell) means the home folder, not a folder '~'."""
    monkeypatch.setenv("HOME", str(tmp_path))
    root = tmp_path / "m"
    (root / "a").mkdir(parents=True)
    trimesh.creation.box().export(str(root / "a" / "b.stl"))
    (tmp_path / "deny.txt").write_text("nothing here\n")
    (tmp_path / "split.csv").write_text("a_b,val\n")
    src = open_source("meshes:~/m", cache="~/cache", denylist="~/deny.txt",
                      split_file="~/split.csv")
    assert src.cache.root == str(tmp_path / "cache")
    assert [r.split for r in src.records()] == ["val"]
    src.load(src.records()[0])
    assert os.listdir(tmp_path / "cache")


def test_mesh_folder_follows_folder_links_without_looping(tmp_path):
    """A category folder that is a symbolic link is walked; a link back to an ancestor
    (a loop) is walked once, not forever."""
    data = tmp_path / "elsewhere" / "mugs"
    data.mkdir(parents=True)
    trimesh.creation.box().export(str(data / "m1.stl"))
    root = tmp_path / "root"
    (root / "boxes").mkdir(parents=True)
    trimesh.creation.box().export(str(root / "boxes" / "b1.stl"))
    os.symlink(str(data), str(root / "mugs"))
    os.symlink(str(root), str(root / "boxes" / "loop"))
    src = open_source(f"meshes:{root}")
    assert [(r.id, r.category) for r in src.records()] == [("boxes_b1", "boxes"),
                                                         ("mugs_m1", "mugs")]


def test_missing_mtl_or_broken_texture_keeps_the_geometry(tmp_path, caplog):
    """Item 16: a missing MTL or a texture that fails to decode renders with the default
    material (logged, recorded in the stats that go into every sample's JSON); strict
    materials restore the failure."""
    import logging

    from PIL import Image

    root = tmp_path / "m"
    (root / "obj").mkdir(parents=True)
    body = ("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nvt 0 0\nvt 1 0\nvt 0 1\nusemtl a\n"
            "f 1/1 3/3 2/2\nf 1/1 2/2 4/3\nf 1/1 4/3 3/2\nf 2/1 3/2 4/3\n")
    (root / "obj" / "nomtl.obj").write_text("mtllib gone.mtl\n" + body)
    (root / "obj" / "badtex.obj").write_text("mtllib t.mtl\n" + body)
    (root / "obj" / "t.mtl").write_text("newmtl a\nKd 1 0 0\nmap_Kd t.png\n")
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 64, 3), np.uint8)).save(
        root / "obj" / "t.png")
    data = (root / "obj" / "t.png").read_bytes()
    (root / "obj" / "t.png").write_bytes(data[: len(data) // 2])  # truncated: fails to decode
    src = open_source(f"meshes:{root}")
    with caplog.at_level(logging.WARNING):
        for r in src.records():
            loaded = src.load(r)
            assert loaded.stats["faces"] == 4 and loaded.stats["watertight"]
            assert len(loaded.stats["missing_files"]) == 1, loaded.stats["missing_files"]
    assert "unreadable material or texture" in src.load("obj_badtex").stats["missing_files"][0]
    assert src.load("obj_nomtl").stats["missing_files"] == ["gone.mtl"]
    assert "gone.mtl" in caplog.text and "image file is truncated" in caplog.text
    strict = open_source(f"meshes:{root}", prepare={"strict_materials": True})
    with pytest.raises(MeshLoadError, match="missing MTL"):
        strict.load("obj_nomtl")
    with pytest.raises(MeshLoadError, match="unreadable material or texture"):
        strict.load("obj_badtex")


def test_foreign_manifest_csv_is_ignored_and_ours_is_read(tmp_path, caplog):
    """Item 15: a mesh folder's own manifest.csv (another header) does not hide its meshes;
    a CSV whose header is exactly path,category is thickgen's manifest."""
    import logging

    root = tmp_path / "scans"
    (root / "cups").mkdir(parents=True)
    trimesh.creation.box().export(str(root / "cups" / "a.stl"))
    trimesh.creation.icosphere().export(str(root / "cups" / "b.stl"))
    (root / "manifest.csv").write_text("scan_id,date,operator\n17,2024-01-02,ann\n")
    with caplog.at_level(logging.WARNING):
        src = open_source(f"meshes:{root}")
        assert [(r.id, r.category) for r in src.records()] == [("cups_a", "cups"),
                                                             ("cups_b", "cups")]
    assert not src.failures and "manifest.csv" in caplog.text and "ignored" in caplog.text
    (root / "manifest.csv").write_text("path,category\ncups/b.stl,ball\n")
    assert [(r.id, r.category) for r in open_source(f"meshes:{root}").records()] == [
        ("cups_b", "ball")]
    # asked for explicitly, a headerless CSV is read as path,category
    other = tmp_path / "list.csv"
    other.write_text("scans/cups/a.stl,box\n")
    assert [r.category for r in open_source(f"meshes:{root}", manifest=str(other)).records()] == [
        "box"]


def test_links_never_lead_out_of_the_root(tmp_path):
    """Item 17: a link pointing up (``sub -> ..``) would pull in the root's siblings; it is
    not followed, while a linked dataset folder elsewhere still is."""
    sibling = tmp_path / "sibling" / "chairs"
    sibling.mkdir(parents=True)
    trimesh.creation.box().export(str(sibling / "c.stl"))
    data = tmp_path / "elsewhere" / "mugs"
    data.mkdir(parents=True)
    trimesh.creation.box().export(str(data / "m.stl"))
    root = tmp_path / "root"
    (root / "boxes").mkdir(parents=True)
    trimesh.creation.box().export(str(root / "boxes" / "b.stl"))
    os.symlink("..", str(root / "sub"))                  # up: out of the root
    os.symlink(str(data), str(root / "mugs"))           # a dataset linked in
    os.symlink("..", str(data / "up"))                  # up out of the linked dataset
    src = open_source(f"meshes:{root}")
    assert [r.id for r in src.records()] == ["boxes_b", "mugs_m"]
