"""``thickgen generate``'s flags come from the GenerateConfig fields (shards.cli's bridge, as
``train-geometry fit``'s do) and give the configurations the hand-written parser gave: same
flat on-disk form, same fingerprints, so existing output folders resume."""

from __future__ import annotations

import dataclasses
import json
import os

import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from shards.cli import build_parser, flat_names  # noqa: E402
from thickgen import cli  # noqa: E402
from thickgen.commands.generate import config_from_args  # noqa: E402
from thickgen.plan import GenerateConfig  # noqa: E402
from thickgen.sample import SampleConfig  # noqa: E402
from thickgen.views import ViewConfig  # noqa: E402


def _parse(*argv):
    return build_parser(cli.COMMANDS, "thickgen", "t").parse_args(["generate", *argv])


def _help(capsys):
    with pytest.raises(SystemExit):
        cli.main(["generate", "--help"])
    return " ".join(capsys.readouterr().out.split())


def test_every_config_field_has_a_flag_with_the_dataclass_default(capsys):
    text = _help(capsys)
    for f in dataclasses.fields(SampleConfig):
        if f.name != "view":
            assert f"--{f.name.replace('_', '-')} " in text, f.name
            default = (",".join(str(v) for v in f.default) if isinstance(f.default, tuple)
                       else f.default)   # ranges (--exposure LO,HI) print as LO,HI
            assert f"(default: {default})" in text, f.name
    for flag in ("--samples-per-shard", "--model-timeout", "--max-models", "--name",
                 "--view-distribution", "--azimuth LO,HI", "--elevation LO,HI", "--roll LO,HI",
                 "--fov LO,HI", "--orthographic-prob", "--fill LO,HI", "--allow-cutoff",
                 "--up X,Y,Z", "--source-option KEY=VALUE", "--strict-materials", "--workers",
                 "--shard-range", "--dry-run", "--no-progress", "--antialias {auto,ssaa2,msaa4}",
                 "examples:"):
        assert flag in text, flag
    lo, hi = ViewConfig().fov_range
    assert f"vertical field of view, degrees (default: {lo},{hi})" in text
    assert "--out OUT output folder (shards, _info.json, config, failures.jsonl) (required)" in text
    assert "[--num-samples NUM_SAMPLES | --views-per-model VIEWS_PER_MODEL]" in text


def test_flags_give_the_configs_the_hand_written_parser_gave():
    """Fingerprints computed with the hand-written parser (before the bridge), which rendered
    with pyrender's 4x MSAA: ``--antialias msaa4`` gives them (the default ``auto`` renders
    other images, so its fingerprints differ)."""
    args = ("solids:5", "--out", "/o", "--num-samples", "30", "--seed", "2", "--rgb-size", "64",
            "--thickness-size", "38")
    c = config_from_args(_parse(*args, "--antialias", "msaa4"))
    assert c.to_dict() == dict(GenerateConfig().to_dict(), source="solids:5", out="/o",
                               num_samples=30, seed=2, rgb_size=64, thickness_size=38,
                               antialias="msaa4")
    assert c.fingerprint() == "0b3d0ceaaea9fe1e637b1eb56ccafaf077776e2a94caf7ea5e20e5b5d35bae05"
    default = config_from_args(_parse(*args))
    assert default.sample.antialias == "auto" and default.fingerprint() != c.fingerprint()
    c = config_from_args(_parse(
        "meshes:/m", "--out", "/o", "--antialias", "msaa4", "--views-per-model", "3",
        "--max-models", "7", "--split",
        "val", "--source-split", "all", "--source-option", "n=5", "--strict-materials",
        "--image-format", "jpg", "--jpeg-quality", "80", "--samples-per-shard", "50",
        "--model-timeout", "12.5", "--view-distribution", "sphere", "--azimuth", "0,90",
        "--elevation=-5,45", "--fov", "30,40", "--orthographic-prob", "0.25", "--fill",
        "0.5,0.9"))
    view = dict(ViewConfig().to_dict(), distribution="sphere", azimuth_range=[0.0, 90.0],
                elevation_range=[-5.0, 45.0], fov_range=[30.0, 40.0], orthographic_prob=0.25,
                fill_range=[0.5, 0.9])
    assert c.to_dict() == dict(
        GenerateConfig().to_dict(), source="meshes:/m", out="/o", views_per_model=3,
        max_models=7, split="val", source_split=None,
        source_options={"n": 5, "prepare": {"strict_materials": True}}, image_format="jpg",
        jpeg_quality=80, samples_per_shard=50, model_timeout_s=12.5, view=view,
        antialias="msaa4")
    assert c.fingerprint() == "7ad887c7ae2f6bdec5f72d11c9d605fe59c644c2973eeafa4263a81aaa93420f"


def test_config_file_then_flags(tmp_path):
    """Defaults < --config < flags; a count flag replaces the file's other count; a view flag
    changes one view key of the file's; --source-option one key of the file's options."""
    conf = tmp_path / "gen.json"
    conf.write_text(json.dumps({"source": "solids", "out": "/f", "views_per_model": 4,
                                "view": {"roll_range": [-5, 5], "fov_range": [20, 30]},
                                "source_options": {"n": 6, "prepare": {"x": 1}}}))
    c = config_from_args(_parse("--config", str(conf), "--num-samples", "10", "--fov", "40,50",
                                "--source-option", "n=9", "--strict-materials"))
    assert (c.num_samples, c.views_per_model, c.out) == (10, None, "/f")
    assert c.sample.view.roll_range == (-5.0, 5.0) and c.sample.view.fov_range == (40.0, 50.0)
    assert c.source_options == {"n": 9, "prepare": {"x": 1, "strict_materials": True}}
    with pytest.raises(SystemExit):   # one count at a time on the command line
        _parse("solids", "--out", "/o", "--num-samples", "1", "--views-per-model", "1")
    with pytest.raises(ValueError, match="--out is required"):
        config_from_args(_parse("solids"))
    assert set(flat_names(GenerateConfig)) >= set(c.to_dict())


def test_a_runs_saved_config_runs_it_again(tmp_path, capsys):
    """Flags, then the run's own config-train.json: the second run is the same run (it resumes:
    every shard already done), so the saved flat form is the flags' config."""
    out = str(tmp_path / "o")
    argv = ["generate", "solids:4", "--out", out, "--views-per-model", "1", "--rgb-size", "32",
            "--thickness-size", "19", "--samples-per-shard", "2", "--fov", "30,40",
            "--workers", "1", "--no-progress"]
    assert cli.main(argv) == 0
    first = capsys.readouterr().out.strip().splitlines()[-1]
    n, k = int(first.split()[0]), int(first.split()[4])
    assert n >= 2 and k >= 1, first
    assert cli.main(["generate", "--config", os.path.join(out, "config-train.json"),
                     "--workers", "1", "--no-progress"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith(f"0 samples written in 0 shards, {n} skipped ({k} shards already "
                           "done)"), last
