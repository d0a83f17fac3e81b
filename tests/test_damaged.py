"""Damaged data, full disks and existing runs (issue 11, items 6-11 and 18).

Shards come from the real generator (``thickgen generate solids``: Embree + pyrender) and are
damaged the ways disks and copies damage them: truncated, emptied, a member's bytes flipped, a
header overwritten (``tarfile`` then stops without an error), deleted, or replaced by a foreign
file. Every test knows from the tar layout exactly which samples the damage costs.
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import os
import shutil
import subprocess
import tarfile
import uuid
import zipfile

import pytest
# timm pulls in triton; importing it after an EGL context exists segfaults (stack notes)
import timm  # noqa: F401

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from shards.atomic import DiskFullError, append_bytes  # noqa: E402
from shards.reader import ShardError, iter_raw_samples  # noqa: E402
from thickgen import cli as thickgen_cli  # noqa: E402
from train_geometry import cli  # noqa: E402
from train_geometry.model import create_geometry_model, save_checkpoint  # noqa: E402
from train_geometry.skips import BadSampleBudget, TooManyBadSamples  # noqa: E402
from train_geometry.train import TrainConfig, fit  # noqa: E402

PER_SHARD = 4


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """16 train (4 shards) and 8 val (2 shards) samples of the built-in solids, 64 px."""
    from thickgen.generate import generate
    from thickgen.plan import GenerateConfig

    out = str(tmp_path_factory.mktemp("gen"))
    for split, n in (("train", 16), ("val", 8)):
        cfg = GenerateConfig.from_dict(dict(source="solids", source_options={"n": 8}, out=out,
                                            split=split, num_samples=n,
                                            samples_per_shard=PER_SHARD, rgb_size=64,
                                            thickness_size=38, grid=19, seed=3))
        s = generate(cfg, workers=1, progress=False)
        assert s.written_samples == n
    return out


@pytest.fixture(scope="module")
def checkpoint(generated, tmp_path_factory):
    res = fit(_config(generated, str(tmp_path_factory.mktemp("ck")), val_split=None,
                      steps_per_epoch=2))
    return res.last_checkpoint


def _config(data, out, **kw):
    base = dict(data_dir=data, out_dir=out, backbone="resnet18", input_size=64,
                head_channels=8, epochs=1, steps_per_epoch=3, batch_size=4, warmup_steps=0,
                num_workers=0, shuffle_buffer=0, threads=1, progress=False, log_every=1,
                tensorboard=False)
    base.update(kw)
    return TrainConfig.from_dict(base)


def _copy(src, dst):
    shutil.copytree(src, dst)
    return str(dst)


def _members(path):
    with tarfile.open(path) as tf:
        return [(t.name, t.offset, t.offset_data, t.size) for t in tf]


def _patch(path, offset, data):
    with open(path, "r+b") as f:
        f.seek(offset)
        f.write(data)


def garble_member(path, sample, field):
    """Flip the first 16 bytes of one member's data (the tar itself stays valid)."""
    for name, _, data_at, _ in _members(path):
        key = name.split(".", 1)[0]
        if key == sample and name.endswith("." + field):
            with open(path, "rb") as f:
                f.seek(data_at)
                b = f.read(16)
            _patch(path, data_at, bytes(x ^ 0xFF for x in b))
            return
    raise AssertionError(f"{path} has no {sample}.{field}")


def keys_of(path):
    return [r["__key__"] for r in iter_raw_samples(path)]


def damage(folder, shard, how):
    """Damage ``folder/shard``; returns (samples lost, the key concerned or None)."""
    path = os.path.join(folder, shard)
    keys = keys_of(path)
    ms = _members(path)
    if how == "truncated":           # cut inside the third sample's data
        third = [m for m in ms if m[0].startswith(keys[2] + ".")]
        with open(path, "r+b") as f:
            f.truncate(third[2][2] + 100)
        return 2, None
    if how == "zero":
        open(path, "wb").close()
        return PER_SHARD, None
    if how == "missing":
        os.remove(path)
        return PER_SHARD, None
    if how == "foreign":
        os.remove(path)
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("notes.txt", "not a shard")
        return PER_SHARD, None
    if how == "header":              # the third sample's first header: tarfile stops quietly
        first = [m for m in ms if m[0].startswith(keys[2] + ".")][0]
        _patch(path, first[1], b"\x55" * 512)
        return 2, None
    if how == "flip-json":
        garble_member(path, keys[1], "json")
        return 1, keys[1]
    if how == "flip-rgb":
        garble_member(path, keys[1], "rgb.png")
        return 1, keys[1]
    raise AssertionError(how)


# ------------------------------------------------------------------------ item 6: stats
STATS_REASONS = {"truncated": "corrupt tar (unexpected end of data)",
                 "zero": "not a readable tar (empty file)", "missing": "file is missing",
                 "foreign": "not a readable tar", "header": "2 samples, the manifest lists 4",
                 "flip-json": "json is not valid UTF-8 JSON"}


@pytest.mark.parametrize("how", sorted(STATS_REASONS))
def test_stats_names_the_damaged_shard(generated, tmp_path, capsys, how):
    d = _copy(generated, tmp_path / "d")
    lost, key = damage(d, "train-000001.tar", how)
    rc = thickgen_cli.main(["stats", d, "--json"])
    out, err = capsys.readouterr()
    assert rc == 1
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    path = os.path.join(os.path.abspath(d), "train-000001.tar")
    assert lines == [lines[0]] and lines[0].startswith(f"thickgen stats: damaged shard: {path}:")
    assert STATS_REASONS[how] in lines[0]
    if key:
        assert f"sample {key}" in lines[0]
    train = json.loads(out)["splits"][0]
    assert train["split"] == "train" and train["samples"] == 16
    assert train["samples_read"] == 16 - lost and sum(train["categories"].values()) == 16 - lost
    val = json.loads(out)["splits"][1]
    assert val["samples_read"] == 8 and not val["damaged"]


def test_stats_clean_folder_and_bad_arguments(generated, capsys):
    assert thickgen_cli.main(["stats", generated]) == 0
    out, err = capsys.readouterr()
    assert "train: 16 samples in 4 shards" in out and "damaged" not in out + err
    assert thickgen_cli.main(["stats", generated, "--max-shards", "0"]) == 2
    assert "max_shards must be >= 1" in capsys.readouterr().err
    assert thickgen_cli.main(["stats", generated, "--split", "nope"]) == 2
    assert "no split 'nope'" in capsys.readouterr().err


# ------------------------------------------------------------------------ item 7: eval
def test_eval_refuses_a_damaged_split_unless_skip_bad(generated, checkpoint, tmp_path, caplog,
                                                      capsys):
    d = _copy(generated, tmp_path / "d")
    lost_h, _ = damage(d, "val-000001.tar", "header")     # 2 samples gone without a tar error
    lost_r, key = damage(d, "val-000000.tar", "flip-rgb")  # 1 sample does not decode
    args = ["eval", "--checkpoint", checkpoint, "--data", d, "--workers", "2"]
    with caplog.at_level(logging.ERROR, logger="train_geometry"):
        assert cli.main(args) == 2
    msg = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(msg) == 1 and "--skip-bad" in msg[0] and "manifest lists 8 samples" in msg[0]
    assert "val-00000" in msg[0]
    caplog.clear()
    out = str(tmp_path / "eval.json")
    assert cli.main(args + ["--skip-bad", "--out", out, "--worst-k", "0"]) == 0
    with open(out) as f:
        res = json.load(f)
    assert res["manifest_samples"] == 8
    assert res["skipped_samples"] == lost_h + lost_r == 3
    assert res["num_samples"] == 8 - 3
    shards = {(os.path.basename(r["shard"]), r["key"]) for r in res["skipped"]}
    assert shards == {("val-000001.tar", None), ("val-000000.tar", key)}
    assert "skipped 3 damaged samples of the 8 the manifest lists" in capsys.readouterr().out


def test_eval_categories_applies_the_skip_policy_to_broken_json(generated, checkpoint,
                                                                 tmp_path, caplog):
    """--categories reads each sample's JSON before the transform: a sample whose JSON is
    garbled goes through the same error policy (refused without --skip-bad, skipped and
    counted with it), never an uncaught error out of the loader."""
    d = _copy(generated, tmp_path / "d")
    lost, key = damage(d, "val-000000.tar", "flip-json")
    cats = sorted({json.loads(r["json"])["category"]
                   for shard in ("val-000000.tar", "val-000001.tar")
                   for r in iter_raw_samples(os.path.join(generated, shard))})
    args = ["eval", "--checkpoint", checkpoint, "--data", d, "--workers", "0",
            "--categories", ",".join(cats)]
    with caplog.at_level(logging.ERROR, logger="train_geometry"):
        assert cli.main(args) == 2
    msg = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(msg) == 1 and "--skip-bad" in msg[0] and f"sample {key}" in msg[0]
    out = str(tmp_path / "eval.json")
    assert cli.main(args + ["--skip-bad", "--out", out, "--worst-k", "0"]) == 0
    with open(out) as f:
        res = json.load(f)
    assert res["skipped_samples"] == lost == 1
    assert res["num_samples"] == 8 - 1
    assert [(os.path.basename(r["shard"]), r["key"]) for r in res["skipped"]] == [
        ("val-000000.tar", key)]
    assert "not valid JSON" in res["skipped"][0]["reason"]


# ------------------------------------------------------------------------ item 8: fit
def test_budget_rule():
    b = BadSampleBudget(max_count=3, max_fraction=0.1)
    rec = {"shard": "s.tar", "key": "k", "reason": "bad", "lost": 1}
    b.add([rec] * 3, good=10)                       # 3 <= max(3, 0.1 * 13)
    b.add([], good=37)
    b.add([dict(rec, key="j", lost=2)], good=0)     # 5 <= max(3, 0.1 * 52)
    assert (b.count, b.seen) == (5, 47)
    with pytest.raises(TooManyBadSamples, match=r"6 damaged samples lost of 53 read.*s.tar"):
        b.add([dict(rec, key="i")], good=0)         # 6 > max(3, 5.3)
    with pytest.raises(TooManyBadSamples):
        BadSampleBudget(0, 0.0).add([rec], good=1000)


def test_fit_skips_counts_and_logs_bad_samples_from_workers(generated, tmp_path, caplog):
    d = _copy(generated, tmp_path / "d")
    lost_t, _ = damage(d, "train-000002.tar", "truncated")
    _, key = damage(d, "train-000001.tar", "flip-rgb")
    with caplog.at_level(logging.WARNING, logger="train_geometry"):
        res = fit(_config(d, str(tmp_path / "run"), val_split="val", num_workers=2,
                          resampled=False, steps_per_epoch=8, epochs=1))
    assert res.step == 8
    # worker 0 cycles shards 0 and 2 (6 good samples a cycle), worker 1 shards 1 and 3 (7);
    # each visit of a damaged shard costs 1 (shard 1) or 2 (shard 2) samples
    warned = [r.getMessage() for r in caplog.records if "skipped damaged train" in r.getMessage()]
    assert len(warned) == 2                         # once per damaged place, however often seen
    assert any(f"train-000001.tar: sample {key}: rgb image is not a decodable image" in w
               for w in warned)
    assert any("train-000002.tar: corrupt tar" in w and f"({lost_t} samples lost)" in w
               for w in warned)
    # each worker completes >= 2 and <= 3 cycles of its two shards in its 4 batches
    assert 2 * (1 + lost_t) <= res.bad_samples <= 3 * (1 + lost_t)
    import torch
    ex = torch.load(res.last_checkpoint, map_location="cpu", weights_only=True)["extra"]
    # 8 training batches of 4, and the 8 validation samples
    assert ex["bad_samples"] == res.bad_samples and ex["samples_read"] == 8 * 4 + 8


def test_fit_stops_past_the_threshold(generated, tmp_path, caplog):
    d = _copy(generated, tmp_path / "d")
    _, key = damage(d, "train-000000.tar", "flip-rgb")
    args = ["fit", "--data", d, "--out", str(tmp_path / "run"), "--backbone", "resnet18",
            "--input-size", "64", "--head-channels", "8", "--epochs", "1", "--steps-per-epoch",
            "3", "--batch-size", "4", "--workers", "1", "--no-resampled", "--no-progress",
            "--no-tensorboard", "--threads", "1", "--val-split", "", "--max-bad-samples", "0",
            "--max-bad-fraction", "0", "--shuffle-buffer", "0"]
    with caplog.at_level(logging.ERROR, logger="train_geometry"):
        assert cli.main(args) == 2
    err = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(err) == 1 and err[0].startswith("stopping: 1 damaged samples lost")
    assert f"train-000000.tar: sample {key}" in err[0]


# ------------------------------------------------------------------------ item 9: full disk
@contextlib.contextmanager
def small_disk(tmp_path, size):
    """A real filesystem of ``size`` bytes (tmpfs; needs root)."""
    d = tmp_path / f"disk-{uuid.uuid4().hex[:6]}"
    d.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)],
                       capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({p.stderr.strip()})")
    try:
        yield str(d)
    finally:
        subprocess.run(["umount", "-l", str(d)], check=False)


def _temporaries(d):
    return [f for f in os.listdir(d) if ".tmp" in f]


def test_full_disk_in_fit_says_so_and_leaves_no_temporaries(generated, tmp_path, caplog):
    model = create_geometry_model("resnet18", grid=19, input_size=64, head_channels=8)
    with small_disk(tmp_path, 64 * 1024) as disk:
        with pytest.raises(DiskFullError, match=f"^no space left on device: {disk}/m.pt$"):
            save_checkpoint(os.path.join(disk, "m.pt"), model)
        assert os.listdir(disk) == []
    with small_disk(tmp_path, 96 * 1024) as disk:
        out = os.path.join(disk, "run")
        args = ["fit", "--data", generated, "--out", out, "--backbone", "resnet18",
                "--input-size", "64", "--head-channels", "8", "--epochs", "1",
                "--steps-per-epoch", "2", "--batch-size", "4", "--workers", "0",
                "--no-progress", "--threads", "1", "--log-every", "1", "--val-split", ""]
        with caplog.at_level(logging.ERROR, logger="train_geometry"):
            assert cli.main(args) == 1
        err = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
        assert err == [f"no space left on device: {out}/last.pt"]
        assert _temporaries(out) == [] and not os.path.exists(os.path.join(out, "last.pt"))
        with open(os.path.join(out, "metrics.csv")) as f:
            rows = list(csv.DictReader(f))
        assert [int(r["step"]) for r in rows] == [1, 2] and all(r["loss"] for r in rows)



def test_full_disk_in_eval_says_so(generated, checkpoint, tmp_path, caplog):
    with small_disk(tmp_path, 8 * 1024) as disk:
        args = ["eval", "--checkpoint", checkpoint, "--data", generated, "--workers", "0",
                "--out", os.path.join(disk, "eval.json")]
        with caplog.at_level(logging.ERROR, logger="train_geometry"):
            assert cli.main(args) == 1
        err = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
        assert err == [f"no space left on device: {disk}/eval_worst.png"]
        assert _temporaries(disk) == []


def test_append_is_all_or_nothing_on_a_full_disk(tmp_path):
    with small_disk(tmp_path, 64 * 1024) as disk:
        log = os.path.join(disk, "metrics.csv")
        append_bytes(log, b"step,loss\n")
        with open(os.path.join(disk, "filler"), "wb", buffering=0) as f:
            with pytest.raises(OSError, match="No space left"):
                while True:
                    f.write(b"\0" * 4096)
        with pytest.raises(DiskFullError, match="metrics.csv"):
            append_bytes(log, b"1," + b"9" * 20000 + b"\n")
        with open(log, "rb") as f:
            assert f.read() == b"step,loss\n"


# ------------------------------------------------------------------------ items 10, 11, 18
def _run_args(data, out, *extra, steps="2"):
    return ["fit", "--data", data, "--out", out, "--backbone", "resnet18", "--input-size", "64",
            "--head-channels", "8", "--epochs", "1", "--steps-per-epoch", steps, "--batch-size",
            "4", "--workers", "0", "--no-progress", "--no-tensorboard", "--threads", "1",
            "--val-split", "", *extra]


@pytest.mark.parametrize("how", ["truncated", "garbage"])
def test_resume_from_a_corrupt_last_pt_names_it(generated, checkpoint, tmp_path, caplog, how):
    out = str(tmp_path / "run")
    os.makedirs(out)
    last = os.path.join(out, "last.pt")
    with open(checkpoint, "rb") as f:
        b = f.read()
    with open(last, "wb") as f:
        f.write(b[: len(b) // 2] if how == "truncated" else b"\x00garbage" * 100)
    with caplog.at_level(logging.ERROR, logger="train_geometry"):
        assert cli.main(_run_args(generated, out, "--resume")) == 2
    err = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(err) == 1 and "\n" not in err[0]
    assert err[0].startswith(f"checkpoint {last!r} cannot be read (truncated or corrupt?)")


def test_fit_refuses_an_existing_run_unless_resume_or_overwrite(generated, tmp_path, caplog):
    out = str(tmp_path / "run")
    assert cli.main(_run_args(generated, out)) == 0
    before = {f: open(os.path.join(out, f), "rb").read()
              for f in ("last.pt", "best.pt", "metrics.csv", "config.yaml")}
    with caplog.at_level(logging.ERROR, logger="train_geometry"):
        assert cli.main(_run_args(generated, out, "--lr", "0.5")) == 2
    err = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(err) == 1 and "already holds a run" in err[0] and "--overwrite" in err[0]
    after = {f: open(os.path.join(out, f), "rb").read() for f in before}
    assert after == before                                   # nothing was touched
    assert cli.main(_run_args(generated, out, "--overwrite", "--lr", "0.5")) == 0
    import yaml
    with open(os.path.join(out, "config.yaml")) as f:
        assert yaml.safe_load(f)["train"]["lr"] == 0.5
    with open(os.path.join(out, "metrics.csv")) as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [2]   # the new run's rows only
    with pytest.raises(ValueError, match="exclude each other"):
        _config(generated, out, resume=True, overwrite=True)


def test_zero_steps_per_epoch_is_an_error(generated, tmp_path, caplog):
    for opt in ("--steps-per-epoch", "--save-every", "--val-every", "--stop-after"):
        out = str(tmp_path / opt.strip("-"))
        args = (_run_args(generated, out, steps="0") if opt == "--steps-per-epoch"
                else _run_args(generated, out, opt, "0"))
        caplog.clear()
        with caplog.at_level(logging.ERROR, logger="train_geometry"):
            assert cli.main(args) == 2, opt
        name = opt.strip("-").replace("-", "_")
        assert any(f"{name} must be >= 1" in r.getMessage() for r in caplog.records), opt
        assert not os.path.exists(out)


def test_shard_error_pickles_with_its_fields():
    import pickle

    e = ShardError("/d/x.tar", "corrupt tar (boom)", key="k", lost=3)
    f = pickle.loads(pickle.dumps(e))
    assert (f.path, f.reason, f.key, f.lost, str(f)) == (
        "/d/x.tar", "corrupt tar (boom)", "k", 3, "/d/x.tar: sample k: corrupt tar (boom)")
