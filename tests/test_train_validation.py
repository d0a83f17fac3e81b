"""Validation during ``fit`` reads the sources' manifests once per run (issue 13)."""

from __future__ import annotations

import collections

from test_data import write_fixture_shards  # tests/ is on sys.path under pytest
from train_geometry import data as D
from train_geometry.train import TrainConfig, fit


def test_validation_resolves_the_sources_once(tmp_path, monkeypatch):
    """Three validations in one run, the validation split of each folder resolved once (when
    the run is planned); the metrics still come from every validation sample."""
    a = write_fixture_shards(tmp_path / "a", {"train": (2, 8), "val": (1, 6)}, rgb_size=32,
                             thick_size=38)
    b = write_fixture_shards(tmp_path / "b", {"train": (2, 8), "val": (1, 5)}, rgb_size=32,
                             thick_size=38)
    reads = collections.Counter()
    real = D._manifest.split_urls

    def counting(data_dir, split):   # the real manifest read (one per data.split_info), counted
        reads[split] += 1
        return real(data_dir, split)

    monkeypatch.setattr(D._manifest, "split_urls", counting)
    cfg = TrainConfig.from_dict(dict(
        data_dir=(a, b), out_dir=str(tmp_path / "run"), backbone="resnet18", input_size=32,
        head_channels=8, epochs=1, steps_per_epoch=3, val_every=1, batch_size=4,
        warmup_steps=0, num_workers=0, shuffle_buffer=0, threads=1, progress=False,
        log_every=1, tensorboard=False))
    res = fit(cfg)
    assert res.step == 3
    with open(tmp_path / "run" / "metrics.csv") as f:
        val_steps = [line.split(",")[0] for line in f if ",val," in line]
    assert val_steps == ["1", "2", "3"]
    assert reads["val"] == 2, reads          # one per folder, not one per folder and validation
