"""TrainConfig: nested configs with a stable flat on-disk form, ``fit --config``, the
dataclass <-> argparse bridge (shards/cli.py), and a run written by the code before the
configs were nested (tests/data/legacy_run) resuming with the same numbers.

tests/data/legacy_run was written at commit 8d5009d (expected.json names it) by::

    data = write_fixture_shards(ROOT/"shards", {"train": (2, 16), "val": (1, 8)},
                                rgb_size=64, thick_size=76)
    fit(TrainConfig(data_dir=data, out_dir=ROOT/"run", backbone="test_resnet", input_size=32,
                    feature_index=0, head_channels=4, epochs=2, steps_per_epoch=4,
                    batch_size=4, lr=3e-3, warmup_steps=1, num_workers=0, shuffle_buffer=8,
                    threads=1, progress=False, log_every=1, tensorboard=False, stop_after=3,
                    aug=AugmentConfig(rotation=90.0, scale=(0.9, 1.0)), val_batch_size=8,
                    ema_decay=0.9))

and ``expected.json`` holds the history of resuming that run to the end with the same code.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import logging
import os
import shutil
from typing import Optional, Tuple

import pytest
import torch
import yaml

from shards import cli as shards_cli
from test_data import write_fixture_shards  # tests/ is on sys.path under pytest
from train_geometry import cli
from train_geometry.commands import fit as fit_command
from train_geometry.data import AugmentConfig, LoaderConfig, LoaderOptions
from train_geometry.model import ModelOptions, resolve_device
from train_geometry.train import TrainConfig, fit

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LEGACY = os.path.join(ROOT, "tests", "data", "legacy_run")


def _legacy_train_dict():
    with open(os.path.join(LEGACY, "config.yaml")) as f:
        return yaml.safe_load(f)["train"]


@pytest.fixture(scope="module")
def legacy_shards(tmp_path_factory):
    return write_fixture_shards(tmp_path_factory.mktemp("legacy_shards"),
                                {"train": (2, 16), "val": (1, 8)}, rgb_size=64, thick_size=76)


# ----------------------------------------------------------------------- flat on-disk form

#: augmentation options added after the legacy run was written, at their defaults
ADDED_AUG = {"whiten": 0.0, "background": 0.0}
#: TrainConfig fields added after the legacy run was written, at their defaults (they follow
#: the legacy keys)
ADDED = {"sum_weight": 0.0, "sum_kind": "o1", "head": "dense", "peak_weight": 0.0}


def test_old_config_yaml_and_checkpoint_load_to_the_same_flat_form():
    d = _legacy_train_dict()
    cfg = TrainConfig.read(os.path.join(LEGACY, "config.yaml"))
    assert cfg.model == ModelOptions(backbone="test_resnet", input_size=32, feature_index=0,
                                     head_channels=4)
    assert cfg.loader == LoaderOptions(aug=AugmentConfig(rotation=90.0, scale=(0.9, 1.0)),
                                       shuffle_buffer=8, num_workers=0)
    # same keys, same order; options added since (aug.whiten, aug.background, sum_weight,
    # sum_kind) follow at their defaults
    d = dict(d, **ADDED, aug=dict(d["aug"], **ADDED_AUG))
    assert cfg.to_dict() == d and list(cfg.to_dict()) == list(d)
    assert list(cfg.to_dict()["aug"]) == list(d["aug"])
    assert (yaml.safe_dump({"train": cfg.to_dict()}, sort_keys=False)
            == yaml.safe_dump({"train": d}, sort_keys=False))
    ck = torch.load(os.path.join(LEGACY, "last.pt"), map_location="cpu", weights_only=True)
    saved = ck["extra"]["train_config"]
    assert TrainConfig.from_dict(saved).to_dict() == dict(saved, **ADDED,
                                                          aug=dict(saved["aug"], **ADDED_AUG))
    # the options --resume compares: everything but the 13 runtime fields of the old code
    runtime = {"resume", "stop_after", "progress", "tensorboard", "threads", "log_every",
               "num_workers", "device", "out_dir", "data_dir", "overwrite", "max_bad_samples",
               "max_bad_fraction"}
    assert cfg.fingerprint() == {**{k: (dict(v, **ADDED_AUG) if k == "aug" else v)
                                    for k, v in saved.items() if k not in runtime}, **ADDED}


def test_old_run_resumes_with_the_same_numbers(legacy_shards, tmp_path, caplog):
    out = str(tmp_path / "run")
    os.makedirs(out)
    shutil.copy(os.path.join(LEGACY, "last.pt"), out)
    d = dict(_legacy_train_dict(), out_dir=out, data_dir=legacy_shards, resume=True,
             stop_after=None)
    with caplog.at_level(logging.WARNING, logger="train_geometry"):
        res = fit(TrainConfig.from_dict(d))
    assert "changed options" not in caplog.text          # same fingerprint as when saved
    with open(os.path.join(LEGACY, "expected.json")) as f:
        want = json.load(f)
    assert res.resumed_from_step == 3 and res.step == want["resumed_step"] == 8
    got = [{k: v for k, v in r.items() if k not in ("time_s", "images_per_s")}
           for r in res.history]
    assert [(r["step"], r["split"]) for r in got] == [(r["step"], r["split"])
                                                      for r in want["history"]]
    for g, w in zip(got, want["history"]):
        assert set(g) == set(w)
        for k, v in w.items():
            assert g[k] == (v if isinstance(v, str) else pytest.approx(v, rel=1e-5, abs=1e-7)), k
    assert res.best_val == pytest.approx(want["best_val"], rel=1e-5)


def test_run_config_yaml_loads_back_as_the_run_config(legacy_shards, tmp_path):
    out = str(tmp_path / "rt")
    args = ["fit", "--data", legacy_shards, "--out", out, "--backbone", "test_resnet",
            "--input-size", "32", "--feature-index", "0", "--head-channels", "4",
            "--epochs", "1", "--steps-per-epoch", "2", "--batch-size", "4", "--workers", "0",
            "--no-progress", "--no-tensorboard", "--threads", "1", "--val-split", "",
            "--aug-rotation", "45", "--aug-scale", "0.9", "1.0", "--aug-mirror", "0",
            "--no-resampled", "--ema", "0.5", "--val-metric", "fg_mae"]
    assert cli.main(args) == 0
    run_cfg = TrainConfig.read(os.path.join(out, "config.yaml"))
    ck = torch.load(os.path.join(out, "last.pt"), map_location="cpu", weights_only=True)
    assert run_cfg.to_dict() == ck["extra"]["train_config"]
    assert run_cfg == fit_command.config_from_args(_parse(args))
    assert run_cfg.val_split is None and run_cfg.ema_decay == 0.5
    assert run_cfg.loader.aug == AugmentConfig(rotation=45.0, scale=(0.9, 1.0), mirror=0.0)
    assert run_cfg.loader.resampled is False and run_cfg.val_metric == "fg_mae"
    # the run's own config.yaml is a --config: continue it, flags override the file
    assert cli.main(["fit", "--config", os.path.join(out, "config.yaml"), "--resume",
                     "--epochs", "2"]) == 0
    again = TrainConfig.read(os.path.join(out, "config.yaml"))
    assert again == dataclasses.replace(run_cfg, epochs=2, resume=True)
    with open(os.path.join(out, "metrics.csv")) as f:
        assert [line.split(",")[0] for line in f.read().split()[1:]] == ["2", "4"]


def _parse(argv):
    return shards_cli.build_parser(cli.COMMANDS, "train-geometry", "").parse_args(argv)


def test_config_file_defaults_and_flag_precedence(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"data_dir": "a", "out_dir": "o", "lr": 0.1,
                                    "backbone": "resnet18", "aug": {"rotation": 10.0}}))
    ns = _parse(["fit", "--config", str(path), "--lr", "0.5", "--aug-mirror", "0.25"])
    c = fit_command.config_from_args(ns)
    assert (c.lr, c.model.backbone, c.data_dir, c.out_dir) == (0.5, "resnet18", "a", "o")
    assert c.loader.aug == AugmentConfig(rotation=10.0, mirror=0.25)   # merged key by key
    assert c.epochs == TrainConfig.__dataclass_fields__["epochs"].default    # one default
    jpath = tmp_path / "c.json"
    jpath.write_text(json.dumps({"data_dir": ["a", "b:0.3"], "out_dir": "o", "grid": 9}))
    c = fit_command.config_from_args(_parse(["fit", "--config", str(jpath)]))
    assert c.data_dir == ("a", "b:0.3") and c.model.grid == 9
    bad = tmp_path / "bad.yaml"
    bad.write_text("data_dir: a\nout_dir: o\nbatchsize: 3\n")
    with pytest.raises(ValueError, match=r"bad.yaml: unknown TrainConfig fields: batchsize"):
        fit_command.config_from_args(_parse(["fit", "--config", str(bad)]))
    with pytest.raises(ValueError, match="--out is required"):
        fit_command.config_from_args(_parse(["fit", "--data", "a"]))


# ------------------------------------------------------------------------ the generic bridge

@dataclasses.dataclass(frozen=True)
class _Inner:
    size: int = shards_cli.opt(3, "a size")
    span: Tuple[float, float] = (0.5, 2.0)


@dataclasses.dataclass(frozen=True)
class _Part:
    name: str = "x"
    flag: bool = True


@dataclasses.dataclass(frozen=True)
class _Outer:
    path: str = shards_cli.opt(help="required path", flag="--out")
    limit: Optional[int] = None
    label: Optional[str] = "on"
    part: _Part = shards_cli.opt(default_factory=_Part, flat=True)
    inner: _Inner = dataclasses.field(default_factory=_Inner)
    mode: str = shards_cli.opt("a", choices=("a", "b"))


def test_bridge_prunes_unset_flags_and_round_trips_the_flat_form():
    p = argparse.ArgumentParser()
    shards_cli.add_dataclass_arguments(p, _Outer)
    assert shards_cli.dataclass_kwargs(p.parse_args([]), _Outer) == {}
    got = shards_cli.dataclass_kwargs(p.parse_args(
        ["--out", "q", "--limit", "4", "--label", "", "--no-flag", "--inner-span", "1", "3",
         "--mode", "b"]), _Outer)
    assert got == {"path": "q", "limit": 4, "label": None, "flag": False,
                   "inner": {"span": (1.0, 3.0)}, "mode": "b"}
    obj = shards_cli.unflatten(_Outer, got)
    assert obj == _Outer(path="q", limit=4, label=None, part=_Part(flag=False),
                         inner=_Inner(span=(1.0, 3.0)), mode="b")
    flat = shards_cli.flatten(obj)
    assert list(flat) == ["path", "limit", "label", "name", "flag", "inner", "mode"]
    assert flat["inner"] == {"size": 3, "span": [1.0, 3.0]}
    assert shards_cli.unflatten(_Outer, json.loads(json.dumps(flat))) == obj
    with pytest.raises(SystemExit):
        p.parse_args(["--mode", "c"])
    with pytest.raises(ValueError, match="unknown _Outer fields: nope"):
        shards_cli.unflatten(_Outer, {"path": "q", "nope": 1})


def test_every_train_config_field_has_a_flag_or_is_data_dir():
    p = argparse.ArgumentParser()
    fit_command.add_arguments(p)
    dests = {a.dest for a in p._actions}
    flat = set(shards_cli.flat_names(TrainConfig)) - {"aug"}
    assert flat - dests == {"data_dir"}       # --data (append) is the one hand-made flag
    aug = {f"aug_{f.name}" for f in dataclasses.fields(AugmentConfig)}
    assert aug <= dests


def test_loader_config_extends_the_options():
    opts = LoaderOptions(shuffle_buffer=5, num_workers=0, augment=False)
    lc = LoaderConfig.from_options(opts, input_size=32, grid=7, batch_size=3)
    assert (lc.shuffle_buffer, lc.num_workers, lc.augment, lc.input_size, lc.grid,
            lc.batch_size) == (5, 0, False, 32, 7, 3)
    assert isinstance(lc, LoaderOptions)


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cuda", local_rank=3) == torch.device("cuda", 3)
    assert resolve_device("cuda:1", local_rank=3) == torch.device("cuda", 1)
    with pytest.raises(ValueError, match="device must be"):
        resolve_device("gpu0")


# ----------------------------------------------------------------------------- code shape

def _functions(path):
    with open(path) as f:
        tree = ast.parse(f.read())
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node.name, node.end_lineno - node.lineno + 1


# train_geometry reads shards through shards/ only; the one import of thickgen left is the
# sample-metadata reader that the lead moves to shards/ with the thickgen/ changes
_THICKGEN_IMPORTS_LEFT: set = set()


def test_no_long_functions_and_no_thickgen_import_in_train_geometry():
    pkg = os.path.join(ROOT, "train_geometry")
    long, imports = [], set()
    for dirpath, _, files in os.walk(pkg):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(dirpath, name)
                long += [(path, fn, n) for fn, n in _functions(path) if n > 80]
                with open(path) as f:
                    tree = ast.parse(f.read())
                for node in ast.walk(tree):
                    mods = ([a.name for a in node.names] if isinstance(node, ast.Import)
                            else [node.module or ""] if isinstance(node, ast.ImportFrom)
                            else [])
                    imports |= {(os.path.relpath(path, pkg), m) for m in mods
                                if m == "thickgen" or m.startswith("thickgen.")}
    assert long == []
    assert imports <= _THICKGEN_IMPORTS_LEFT       # in particular no thickgen.cli
