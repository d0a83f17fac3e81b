"""shards/: schema, reproducible atomic tar writing, manifest (timm format), reader."""

from __future__ import annotations

import json
import os
import tarfile

import numpy as np
import pytest

from shards import manifest as mf
from shards.grid import area_average
from shards.reader import iter_raw_samples, iter_samples, open_split
from shards.schema import (SchemaError, decode_sample, encode_json, encode_npy,
                           encode_png, grid_field, grid_of_field, make_key, sanitize,
                           validate_sample)
from shards.verify import verify_split
from shards.writer import MTIME, ShardWriter, sha256_file, write_shard


def _sample(i, grid=4, size=8, rgb=12, key=None):
    rng = np.random.default_rng(i)
    thick = np.zeros((size, size), np.float32)
    thick[2:6, 1:7] = rng.uniform(0.1, 0.9, (4, 6)).astype(np.float32)
    t16 = thick.astype(np.float16)
    target = area_average(t16.astype(np.float32), grid).astype(np.float32)
    meta = {"model_id": f"m{i}", "category": "cat", "seed": {"sample": i}, "camera": {},
            "view": {}, "units": {}, "key": key or make_key("cat", f"m{i}", i % 3)}
    return {
        "__key__": key or make_key("cat", f"m{i}", i % 3),
        "rgb.png": encode_png(rng.integers(0, 255, (rgb, rgb, 3), dtype=np.uint8)),
        "mask.png": encode_png((rng.uniform(size=(rgb, rgb)) > 0.5).astype(np.uint8) * 255),
        "thick.npy": encode_npy(t16),
        grid_field(grid): encode_npy(target),
        "json": encode_json(meta),
    }


def _dataset(d, n_shards=3, per=4, split="train"):
    entries = []
    for s in range(n_shards):
        name = mf.shard_name(split, s)
        info = write_shard(os.path.join(d, name), [_sample(s * per + i) for i in range(per)])
        entries.append({"split": split, "name": name, "count": info.count,
                        "sha256": info.sha256, "size": info.size})
    m = mf.build_manifest(entries)
    m["splits"][split]["thickgen"] = {"grid": 4, "thickness_size": 8, "rgb_size": 12,
                                      "complete": True, "planned_shards": n_shards}
    mf.write_manifest(d, m)
    return m


# ---------------------------------------------------------------------------- keys/schema
def test_keys_are_sanitised_without_dots():
    assert sanitize("02691156/1a2b.obj") == "02691156-1a2b-obj"
    assert make_key("mug", "a.b c", 7) == "mug_a-b-c_007"
    assert make_key("x", "y", 1234) == "x_y_1234"
    with pytest.raises(ValueError):
        sanitize("...")
    with pytest.raises(ValueError):
        make_key("a", "b", -1)
    assert grid_field(19) == "thick19.npy" and grid_of_field("thick32.npy") == 32
    assert grid_of_field("thick.npy") is None


def test_area_average_is_exact():
    a = np.arange(36, dtype=np.float64).reshape(6, 6)
    g = area_average(a, 3)
    assert g[0, 0] == np.mean([0, 1, 6, 7]) and g.shape == (3, 3) and g.dtype == np.float64
    assert g.mean() == pytest.approx(a.mean())
    assert area_average(a.astype(np.float32), 3).dtype == np.float32
    rng = np.random.default_rng(0)
    for h, w, g in ((64, 64, 32), (101, 99, 19), (50, 37, 19), (10, 10, (3, 4))):
        a = rng.random((h, w))
        out = area_average(a, g)
        gh, gw = (g, g) if np.isscalar(g) else g
        assert out.shape == (gh, gw)
        # exact area average: brute force by supersampling by the grid size
        sup = np.repeat(np.repeat(a, gh, axis=0), gw, axis=1)
        brute = sup.reshape(gh, h, gw, w).mean(axis=(1, 3))
        np.testing.assert_allclose(out, brute, rtol=1e-5, atol=1e-6)
    for bad, grid in ((np.zeros((0, 4)), 2), (np.zeros(4), 2), (np.zeros((4, 4)), 0)):
        with pytest.raises(ValueError):
            area_average(bad, grid)


def test_validate_sample_accepts_good_and_names_the_problem():
    s = _sample(1)
    d = validate_sample(s, grid=4, thickness_size=8, rgb_size=12)
    assert d["thick"].dtype == np.float32 and d["target"].shape == (4, 4) and d["grid"] == 4
    assert d["rgb"].shape == (12, 12, 3) and d["mask"].shape == (12, 12)
    bad = dict(s, **{"thick4.npy": encode_npy(np.zeros((4, 4), np.float32) + 0.5)})
    with pytest.raises(SchemaError, match="area average"):
        validate_sample(bad)
    bad = dict(s, **{"thick.npy": encode_npy(np.zeros((8, 8), np.float32))})
    with pytest.raises(SchemaError, match="float16"):
        validate_sample(bad)
    with pytest.raises(SchemaError, match="bad sample key"):
        validate_sample(dict(s, __key__="cat_m1.x_001"))
    with pytest.raises(SchemaError, match="missing field 'json'"):
        validate_sample({k: v for k, v in s.items() if k != "json"})
    with pytest.raises(SchemaError, match="cannot decode"):
        validate_sample(dict(s, **{"rgb.png": b"not a png"}))
    with pytest.raises(SchemaError, match="expected \\(16, 16\\)"):
        validate_sample(s, rgb_size=16)


# ---------------------------------------------------------------------------- writer
def test_writer_is_reproducible_and_fixes_headers(tmp_path):
    samples = [_sample(i) for i in range(5)]
    a = write_shard(str(tmp_path / "a.tar"), samples)
    os.utime(tmp_path / "a.tar", (0, 0))
    b = write_shard(str(tmp_path / "b.tar"), samples)
    assert a.sha256 == b.sha256 == sha256_file(str(tmp_path / "b.tar"))
    assert a.count == 5 and a.size == os.path.getsize(tmp_path / "a.tar")
    with tarfile.open(tmp_path / "a.tar") as tf:
        members = tf.getmembers()
    assert [m.name for m in members[:6]] == [f"{samples[0]['__key__']}.{f}" for f in
                                             ["json", "mask.png", "rgb.png", "thick.npy",
                                              "thick4.npy"]] + [f"{samples[1]['__key__']}.json"]
    assert {(m.mtime, m.uid, m.gid, m.uname, m.gname, m.mode) for m in members} == {
        (MTIME, 0, 0, "thickgen", "thickgen", 0o444)}
    # a different order gives different bytes (order is part of the content)
    c = write_shard(str(tmp_path / "c.tar"), samples[::-1])
    assert c.sha256 != a.sha256


def test_writer_is_atomic(tmp_path):
    path = tmp_path / "s.tar"
    with pytest.raises(RuntimeError):
        with ShardWriter(str(path)) as w:
            w.write(_sample(0))
            assert not path.exists() and any(p.name.endswith(".tmp") for p in tmp_path.iterdir())
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    w = ShardWriter(str(path))
    w.write(_sample(0))
    with pytest.raises(ValueError, match="duplicate"):
        w.write(_sample(0))
    with pytest.raises(ValueError, match="bad sample key"):
        w.write({"__key__": "a.b", "json": b"{}"})
    with pytest.raises(ValueError, match="must be bytes"):
        w.write({"__key__": "k_000", "npy": np.zeros(3)})
    w.commit()
    assert [s["__key__"] for s in iter_raw_samples(str(path))] == [_sample(0)["__key__"]]


# ---------------------------------------------------------------------------- manifest/reader
def test_manifest_is_what_timm_reads(tmp_path):
    m = _dataset(str(tmp_path))
    on_disk = mf.read_manifest(str(tmp_path))
    assert on_disk == json.loads(json.dumps(m))
    info = on_disk["splits"]["train"]
    assert info["num_samples"] == 12 and info["shard_lengths"] == [4, 4, 4]
    assert info["filenames"] == ["train-000000.tar", "train-000001.tar", "train-000002.tar"]
    assert all(sha256_file(str(tmp_path / f)) == h for f, h in zip(info["filenames"], info["sha256"]))
    reader_wds = pytest.importorskip("timm.data.readers.reader_wds")
    si = reader_wds._parse_split_info("train", reader_wds._load_info(str(tmp_path)))
    assert si.num_samples == 12 and si.filenames == tuple(info["filenames"])
    assert si.shard_lengths == (4, 4, 4) and si.name == "train"
    with pytest.raises(ValueError, match="no split 'val'"):
        mf.split_info(str(tmp_path), "val")
    with pytest.raises(ValueError, match="split name"):
        mf.shard_name("tr-ain", 0)
    assert mf.parse_shard_name("val-000012.tar") == ("val", 12)


def test_reader_iterates_and_shuffles(tmp_path):
    _dataset(str(tmp_path))
    ordered = [s["__key__"] for s in iter_samples(str(tmp_path), "train")]
    assert len(ordered) == 12 and len(set(ordered)) == 12
    s = next(iter_samples(str(tmp_path), "train"))
    assert s["thick"].dtype == np.float32 and s["target"].shape == (4, 4)
    assert s["rgb"].dtype == np.uint8 and isinstance(s["meta"], dict)
    plain = [s["__key__"] for s in open_split(str(tmp_path), "train")]
    assert plain == ordered
    sh1 = [s["__key__"] for s in open_split(str(tmp_path), "train", shuffle=True, seed=5,
                                            shuffle_buffer=20)]
    sh2 = [s["__key__"] for s in open_split(str(tmp_path), "train", shuffle=True, seed=5,
                                            shuffle_buffer=20)]
    assert sh1 == sh2 and sorted(sh1) == sorted(ordered) and sh1 != ordered
    res = list(open_split(str(tmp_path), "train", resampled=True, epoch_length=30, seed=1))
    assert len(res) == 30 and {s["__key__"] for s in res} <= set(ordered)
    raw = next(iter(open_split(str(tmp_path), "train", decode=False)))
    assert isinstance(raw["thick.npy"], bytes)
    # a node splitter that keeps every other shard
    half = [s["__key__"] for s in open_split(
        str(tmp_path), "train", nodesplitter=lambda src: (u for i, u in enumerate(src) if i % 2 == 0))]
    assert half == ordered[:4] + ordered[8:]


def test_verify_finds_corruption(tmp_path):
    _dataset(str(tmp_path))
    assert verify_split(str(tmp_path), "train").ok
    p = tmp_path / "train-000001.tar"
    data = bytearray(p.read_bytes())
    data[700] ^= 0xFF
    p.write_bytes(bytes(data))
    rep = verify_split(str(tmp_path), "train")
    assert not rep.ok and any("sha256" in x for x in rep.problems)
    write_shard(str(tmp_path / "train-000001.tar"), [_sample(4 + i) for i in range(4)] + [_sample(0)])
    rep = verify_split(str(tmp_path), "train", checksum=False)
    assert any("duplicate key" in x for x in rep.problems)
    assert any("5 samples, manifest says 4" in x for x in rep.problems)
    write_shard(str(tmp_path / "train-000007.tar"), [_sample(99)])
    rep = verify_split(str(tmp_path), "train", checksum=False)
    assert any("train-000007.tar: shard file not in the manifest" in x for x in rep.problems)


def test_decode_sample_needs_fields():
    with pytest.raises(SchemaError, match="no rgb"):
        decode_sample({"__key__": "a_000"})


def test_atomic_file_commit_abort_and_json(tmp_path):
    """shards.atomic: the one atomic write (a held-open file, JSON form, unique temporaries)."""
    import json as _json

    from shards.atomic import AtomicFile, temp_path, write_json

    dest = tmp_path / "a.bin"
    dest.write_bytes(b"old")
    af = AtomicFile(dest)
    af.file.write(b"new")
    assert dest.read_bytes() == b"old" and os.path.exists(af.tmp)  # not visible before commit
    af.abort()
    assert dest.read_bytes() == b"old" and os.listdir(tmp_path) == ["a.bin"]
    af = AtomicFile(dest)
    af.file.write(b"new")
    af.commit()
    assert dest.read_bytes() == b"new" and os.listdir(tmp_path) == ["a.bin"]
    write_json(tmp_path / "c.json", {"b": 1, "a": [1, 2]}, end="\n")
    assert (tmp_path / "c.json").read_text() == _json.dumps({"a": [1, 2], "b": 1}, indent=1,
                                                            sort_keys=True) + "\n"
    assert temp_path(dest) == temp_path(dest) != temp_path(dest, unique=True)
    assert temp_path(dest, unique=True) != temp_path(dest, unique=True)
