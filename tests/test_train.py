"""End-to-end CPU training on analytic fixture shards: learning, baselines, resume, eval, DDP.

Small on purpose (resnet18 cut at stride 4, 76 px input = a 19 x 19 feature map, one thread):
the whole module takes well under a minute on an idle 2-core machine.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import subprocess
import sys

import pytest
import torch

from test_data import write_fixture_shards  # tests/ is on sys.path under pytest
from train_geometry import cli
from train_geometry.evaluate import METRICS, evaluate
from train_geometry.model import load_checkpoint
from train_geometry.train import TrainConfig, fit, lr_lambda

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def small_config(data, out, **kw):
    base = dict(data_dir=data, out_dir=out, backbone="resnet18", input_size=76, head_channels=32,
                epochs=2, steps_per_epoch=64, batch_size=16, lr=3e-3, warmup_steps=10,
                num_workers=0, shuffle_buffer=64, threads=1, progress=False, log_every=8,
                tensorboard=True)
    base.update(kw)
    return TrainConfig.from_dict(base)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return write_fixture_shards(tmp_path_factory.mktemp("train_shards"),
                                {"train": (4, 64), "val": (2, 24)}, rgb_size=64, thick_size=76)


@pytest.fixture(scope="module")
def trained(shards, tmp_path_factory):
    """Train 64 steps, stop (as a time-limited job would), resume for the other 64."""
    out = str(tmp_path_factory.mktemp("run"))
    first = fit(small_config(shards, out, stop_after=40))
    with open(os.path.join(out, "metrics.csv")) as f:
        rows_before = list(csv.DictReader(f))
    second = fit(small_config(shards, out, resume=True))
    return out, first, second, rows_before


def test_loss_decreases_and_model_beats_silhouette(trained, shards):
    out, first, second, _ = trained
    train_rows = [h for h in second.history if h["split"] == "train"]
    assert train_rows[-1]["loss"] < 0.5 * train_rows[0]["loss"]
    res = evaluate(second.best_checkpoint, shards, "val", num_workers=0,
                   out_json=os.path.join(out, "eval.json"),
                   worst_png=os.path.join(out, "worst.png"), worst_k=4)
    model, sil, zeros = res["model"], res["baselines"]["silhouette"], res["baselines"]["zeros"]
    assert res["num_samples"] == 48
    assert model["mae"] < sil["mae"] < zeros["mae"]
    assert model["fg_mae"] < 0.9 * sil["fg_mae"]
    assert model["iou"] > 0.85
    # the baseline thickness is the training set's mean foreground thickness
    _, _, extra = load_checkpoint(second.best_checkpoint)
    assert 0.1 < extra["train_fg_mean"] < 0.4
    assert 0.2 < extra["framing"]["fill"] <= 1  # read by train_geometry.predict
    assert res["train_fg_mean"] == pytest.approx(extra["train_fg_mean"])
    with open(os.path.join(out, "eval.json")) as f:
        saved = json.load(f)
    for part in (saved["model"], saved["baselines"]["zeros"], saved["baselines"]["silhouette"]):
        assert set(METRICS) <= set(part)
        assert all(part[m] == part[m] for m in METRICS)  # no NaN
    assert zeros["iou"] == 0 and zeros["sum_rel_err"] == pytest.approx(1.0)
    assert os.path.getsize(os.path.join(out, "worst.png")) > 1000


def test_resume_continues_where_it_stopped(trained):
    out, first, second, rows_before = trained
    assert first.step == 40 and first.epoch == 0
    assert second.resumed_from_step == 40 and second.step == 128 and second.epoch == 2
    assert second.steps_per_rank == [88]
    ck = torch.load(os.path.join(out, "last.pt"), map_location="cpu", weights_only=True)
    ex = ck["extra"]
    assert (ex["step"], ex["epoch"], ex["step_in_epoch"]) == (128, 2, 0)
    # optimizer and schedule state travelled: Adam's step count and the cosine position
    assert all(s["step"] == 128 for s in ex["optimizer"]["state"].values())
    assert ex["scheduler"]["last_epoch"] == 128
    with open(os.path.join(out, "metrics.csv")) as f:
        rows = list(csv.DictReader(f))
    steps = [int(r["step"]) for r in rows if r["split"] == "train"]
    assert steps == sorted(set(steps)) and steps[0] == 8 and steps[-1] == 128
    assert rows[:len(rows_before)] == rows_before
    lr_after = [float(r["lr"]) for r in rows if r["split"] == "train" and int(r["step"]) == 48][0]
    assert lr_after == pytest.approx(3e-3 * lr_lambda(48, 10, 128, 0.01), rel=1e-6)
    # the resumed run started from the saved weights, not from scratch
    loss = {int(r["step"]): float(r["loss"]) for r in rows if r["split"] == "train"}
    assert loss[48] < 0.7 * loss[8]
    assert [int(r["step"]) for r in rows if r["split"] == "val"] == [64, 128]
    for name in ("config.yaml", "best.pt", "last.pt"):
        assert os.path.exists(os.path.join(out, name))
    assert os.listdir(os.path.join(out, "tb"))
    import yaml
    with open(os.path.join(out, "config.yaml")) as f:
        cfg = yaml.safe_load(f)
    assert cfg["model"]["feature_reduction"] == 4 and cfg["resolved"]["steps_per_epoch"] == 64


def test_cli_eval_and_help(trained, shards, tmp_path, capsys):
    out = trained[0]
    path = str(tmp_path / "eval.json")
    rc = cli.main(["eval", "--checkpoint", os.path.join(out, "best.pt"), "--data", shards,
                   "--out", path, "--workers", "0", "--max-samples", "20"])
    assert rc == 0
    with open(path) as f:
        res = json.load(f)
    assert res["num_samples"] == 20 and set(METRICS) <= set(res["model"])
    assert os.path.exists(str(tmp_path / "eval_worst.png"))
    with pytest.raises(SystemExit):
        cli.main(["fit", "--help"])
    assert "--pretrained-file" in capsys.readouterr().out
    assert cli.main(["eval", "--checkpoint", str(tmp_path / "nope.pt"), "--data", shards]) == 2


def test_ddp_two_ranks_gloo_equal_steps(tmp_path):
    """torchrun, 2 CPU processes (gloo): unequal shards per rank, equal steps, no hang."""
    data = write_fixture_shards(str(tmp_path / "shards"), {"train": (3, 10), "val": (3, 4)},
                                rgb_size=32, thick_size=38)
    out = str(tmp_path / "ddp")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "train_geometry.cli", "fit", "--data", data, "--out", out,
           "--backbone", "resnet18", "--input-size", "76", "--head-channels", "16",
           "--epochs", "1", "--batch-size", "4", "--workers", "1", "--threads", "1",
           "--no-progress", "--no-tensorboard", "--warmup-steps", "1", "--log-every", "1"]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=ROOT)
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-4000:]
    # 30 samples // (2 ranks * 4) = 3 steps on each rank
    assert "steps per rank: [3, 3]" in p.stdout
    ck = torch.load(os.path.join(out, "last.pt"), map_location="cpu", weights_only=True)
    assert ck["extra"]["world_size"] == 2 and ck["extra"]["step"] == 3
    # the foreground statistics were summed over both ranks: 2 ranks x 3 steps x 4 samples
    assert ck["extra"]["fg_count"] > 0
    with open(os.path.join(out, "metrics.csv")) as f:
        val = [r for r in csv.DictReader(f) if r["split"] == "val"]
    assert len(val) == 1 and float(val[0]["mae"]) > 0


def test_ema_adadelta_without_validation(shards, tmp_path):
    res = fit(small_config(shards, str(tmp_path / "ema"), val_split=None, epochs=1,
                           steps_per_epoch=4, ema_decay=0.5, optimizer="adadelta", lr=1.0,
                           warmup_steps=0, log_every=2, tensorboard=False))
    assert res.step == 4 and res.best_val is None
    ck = torch.load(res.last_checkpoint, map_location="cpu", weights_only=True)
    raw, ema = ck["extra"]["raw_state_dict"], ck["state_dict"]
    k = "head.out.weight"
    assert not torch.equal(raw[k], ema[k])  # the saved model weights are the EMA
    model, _, _ = load_checkpoint(res.best_checkpoint)
    torch.testing.assert_close(model.state_dict()[k], ema[k])


@pytest.mark.slow
def test_fit_and_eval_on_generator_shards(tmp_path):
    """The real pipeline: `thickgen generate solids` shards -> fit -> eval."""
    data = str(tmp_path / "gen")
    env = dict(os.environ, PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", "egl"),
               PYTHONPATH=ROOT, OMP_NUM_THREADS="1")
    for split, n in (("train", 48), ("val", 16)):
        cmd = [sys.executable, "-m", "thickgen.cli", "generate", "solids", "--out", data,
               "--split", split, "--num-samples", str(n), "--rgb-size", "64",
               "--thickness-size", "76", "--workers", "1", "--no-progress"]
        p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-3000:]
    res = fit(small_config(data, str(tmp_path / "run"), epochs=1, steps_per_epoch=40))
    train_rows = [h for h in res.history if h["split"] == "train"]
    assert train_rows[-1]["loss"] < 0.7 * train_rows[0]["loss"]
    ev = evaluate(res.best_checkpoint, data, "val", num_workers=0)
    assert ev["num_samples"] == 16
    assert ev["model"]["mae"] < ev["baselines"]["zeros"]["mae"]
    assert 0 < ev["train_fg_mean"] < 1
    assert set(METRICS) <= set(ev["baselines"]["silhouette"])


def test_resume_follows_new_options_and_refuses_another_optimizer(shards, tmp_path, caplog):
    out = str(tmp_path / "r")
    kw = dict(val_split=None, epochs=2, steps_per_epoch=3, batch_size=4, warmup_steps=0,
              log_every=1, tensorboard=False, input_size=64, head_channels=8)
    fit(small_config(shards, out, stop_after=2, **kw))
    with caplog.at_level(logging.WARNING, logger="train_geometry.train"):
        res = fit(small_config(shards, out, resume=True, lr=0.02, weight_decay=0.1, **kw))
    assert res.resumed_from_step == 2 and res.step == 6
    # the saved optimizer/scheduler carried lr 3e-3 and weight decay 0.01: this run's win
    lr = {h["step"]: h["lr"] for h in res.history if h["split"] == "train"}
    assert lr[1] == pytest.approx(3e-3 * lr_lambda(1, 0, 6, 0.01))
    assert lr[3] == pytest.approx(0.02 * lr_lambda(3, 0, 6, 0.01))
    groups = torch.load(res.last_checkpoint, map_location="cpu",
                        weights_only=True)["extra"]["optimizer"]["param_groups"]
    assert [g["weight_decay"] for g in groups] == [0.1, 0.0]
    assert "lr: 0.003 -> 0.02" in caplog.text
    with pytest.raises(ValueError, match="optimizer 'adamw'.*'adadelta'"):
        fit(small_config(shards, out, resume=True, optimizer="adadelta", **kw))


def test_grid_defaults_to_the_shards_grid(tmp_path):
    data = write_fixture_shards(str(tmp_path / "g16"), {"train": (1, 8)}, rgb_size=32,
                                thick_size=48, grid=16)
    # the generator records its grid in the manifest (the fixture writer does not)
    path = os.path.join(data, "_info.json")
    with open(path) as f:
        info = json.load(f)
    info["splits"]["train"]["thickgen"] = {"grid": 16}
    with open(path, "w") as f:
        json.dump(info, f)
    kw = dict(val_split=None, epochs=1, steps_per_epoch=1, batch_size=4, input_size=64,
              head_channels=8, tensorboard=False)
    res = fit(small_config(data, str(tmp_path / "a"), **kw))
    assert load_checkpoint(res.best_checkpoint)[1].grid == 16
    res = fit(small_config(data, str(tmp_path / "b"), grid=19, **kw))   # explicit wins
    assert load_checkpoint(res.best_checkpoint)[1].grid == 19


def test_eval_without_worst_cases_and_bad_arguments(trained, shards, tmp_path):
    best = os.path.join(trained[0], "best.pt")
    png = str(tmp_path / "w.png")
    res = evaluate(best, shards, "val", num_workers=0, worst_png=png, worst_k=0, max_samples=8)
    assert res["num_samples"] == 8 and "worst_png" not in res and not os.path.exists(png)
    for kw in ({"worst_k": -1}, {"max_samples": 0}, {"batch_size": 0}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            evaluate(best, shards, "val", num_workers=0, **kw)


def test_fit_progress_in_a_log_is_lines_not_frames(shards, tmp_path):
    """Issue 11 item 18: with stderr not a terminal (SLURM output) the training progress is
    plain lines (one every few seconds and one at the end), no carriage-return frames."""
    cmd = [sys.executable, "-m", "train_geometry.cli", "fit", "--data", shards,
           "--out", str(tmp_path / "run"), "--backbone", "resnet18", "--input-size", "32",
           "--head-channels", "8", "--epochs", "2", "--batch-size", "4", "--workers", "0",
           "--threads", "1", "--no-tensorboard", "--warmup-steps", "1", "--val-split", ""]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=ROOT)
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-4000:]
    assert "\r" not in p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("fit: ")]
    assert 1 <= len(lines) <= 20 and "steps (100%)" in lines[-1], p.stderr[-2000:]


@pytest.mark.parametrize("head", ["peak_shape", "peak_norm", "dense_peak"])
def test_peak_shape_head_trains_saves_and_resumes(shards, tmp_path, head):
    out = str(tmp_path / "ps")
    kw = dict(head=head, peak_weight=0.25, epochs=1, steps_per_epoch=24,
              tensorboard=False, log_every=4)
    first = fit(small_config(shards, out, stop_after=12, **kw))
    second = fit(small_config(shards, out, resume=True, **kw))
    assert (first.step, second.resumed_from_step, second.step) == (12, 12, 24)
    rows = [h for h in second.history if h["split"] == "train"]
    assert rows[-1]["loss"] < 0.7 * rows[0]["loss"]
    model, cfg, extra = load_checkpoint(second.best_checkpoint)
    assert cfg.head == head and extra["train_config"]["peak_weight"] == 0.25
    x = torch.zeros(2, 3, cfg.input_size, cfg.input_size)
    with torch.no_grad():
        y, peak = model(x, with_peak=True)
    assert y.shape == (2, 19, 19) and (y >= 0).all() and (y <= peak[:, None, None] + 1e-6).all()
