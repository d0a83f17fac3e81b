"""Same seed, same bytes, every time: one generation repeated under CPU load.

A single pair of runs proves little: a byte that depends on the state of a process (memory
addresses, set order, thread timing) agrees by chance in many pairs. Here the same generation
runs five times, alternating one and two workers, while a busy process competes for the CPUs,
and every byte of every shard and of the manifest must be the same in all five.

The configuration is chosen to make such a dependence visible: at 1024 px a few lit pixels
per sample sit within an ulp of an 8-bit rounding boundary, and before lights were handed to
pyrender in a fixed order (see ``render.rgb._ordered_scene_class``) two of its four samples
changed from run to run (one channel of a few pixels off by 1).
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from test_generate import _assert_same, _tree_bytes  # noqa: E402
from thickgen.generate import generate  # noqa: E402
from thickgen.plan import GenerateConfig  # noqa: E402

CONFIG = dict(source="solids", num_samples=4, samples_per_shard=2, seed=1, rgb_size=1024,
              thickness_size=38, grid=19)
WORKERS = (1, 2, 1, 2, 1)


@pytest.fixture
def cpu_load():
    """A process spinning on one CPU for the duration of the test."""
    proc = subprocess.Popen([sys.executable, "-c", "while 1: pass"])
    try:
        yield proc
    finally:
        proc.kill()
        proc.wait()


@pytest.mark.slow
@pytest.mark.parametrize("antialias", ["auto", "ssaa2"])  # (auto: msaa4 for these solids)
def test_repeated_generation_is_byte_identical_under_load(tmp_path, cpu_load, antialias):
    runs = []
    for i, workers in enumerate(WORKERS):
        out = tmp_path / f"run{i}-w{workers}"
        cfg = GenerateConfig.from_dict(dict(CONFIG, out=str(out), antialias=antialias))
        summary = generate(cfg, workers=workers, progress=False)
        assert summary.written_samples == CONFIG["num_samples"] and summary.failed_models == 0
        runs.append(_tree_bytes(out))
    assert cpu_load.poll() is None, "the load process died early"
    assert len(runs[0]) == 3  # two shards and the manifest
    for i, got in enumerate(runs[1:], 1):
        try:
            _assert_same(got, runs[0])
        except AssertionError as exc:
            raise AssertionError(f"run {i} ({WORKERS[i]} workers) differs from run 0 "
                                 f"({WORKERS[0]} worker): {exc}") from None
