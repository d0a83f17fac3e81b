"""``thickgen validate``: rows against the closed form, exit status, heatmaps."""

import json

import pytest

from thickgen import cli
from thickgen.validate import (ValidationRow, format_table, parse_trace_options, validate,
                               write_heatmaps)


def test_validate_rows_pass_and_are_reproducible():
    kinds = ("box", "cup", "torus")
    rows = validate(kinds=kinds, size=40, poses=1, seed=3)
    assert [(r.kind, r.camera) for r in rows] == [(k, c) for k in kinds
                                                  for c in ("ortho", "persp")]
    for r in rows:
        assert isinstance(r, ValidationRow)
        assert r.passed, (r.kind, r.camera, r.reason)
        assert r.interior > 0.3 * r.pixels > 0
        assert 0 <= r.median_error <= r.max_error <= 1e-4
        assert r.error_map.shape == (40, 40) and r.interior_map.shape == (40, 40)
        if r.camera == "ortho":
            # volume identity: traced and closed-form sums agree far closer than the grid
            # discretisation (which is what is left of volume_error)
            assert abs(r.volume_error - r.volume_grid_error) < 1e-3
            assert abs(r.volume_error) < 0.02
        else:
            assert r.volume_error is None
    again = validate(kinds=kinds, size=40, poses=1, seed=3)
    assert [r.to_dict() for r in again] == [r.to_dict() for r in rows]
    table = format_table(rows)
    assert "torus" in table and "6/6 rows passed" in table


def test_validate_fails_beyond_tolerance():
    # the coarse dataset tessellation is not accurate to 1e-6 x size: rows must fail
    rows = validate(kinds=("sphere",), size=32, poses=1, cameras=("ortho",),
                    resolution="data", tolerance=1e-6)
    assert len(rows) == 1 and not rows[0].passed
    assert "max error" in rows[0].reason and rows[0].max_error > 1e-6
    # a tiny image has no interior pixels left: fail with a reason, not a crash
    rows = validate(kinds=("tube",), size=8, poses=1, cameras=("persp",), margin=0.3)
    assert not rows[0].passed and "interior" in rows[0].reason


def test_validate_bad_arguments():
    with pytest.raises(ValueError, match="kind"):
        validate(kinds=("pyramid",))
    with pytest.raises(ValueError, match="camera"):
        validate(cameras=("fisheye",))
    with pytest.raises(ValueError, match="unknown trace option"):
        parse_trace_options(["speed=3"])
    with pytest.raises(ValueError, match="max_hits"):
        parse_trace_options(["max_hits=2.5"])
    opts = parse_trace_options(["step=1e-5", "threads=2", "robust=true"])
    assert opts.step == 1e-5 and opts.threads == 2 and opts.robust is True


def test_cli_validate(tmp_path, capsys):
    out = tmp_path / "maps" / "validate.png"
    rc = cli.main(["validate", "--size", "32", "--poses", "1", "--kinds", "sphere,cone",
                   "--camera", "ortho", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "sphere" in text and "cone" in text and "2/2 rows passed" in text
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rc = cli.main(["validate", "--size", "32", "--poses", "1", "--kinds", "box",
                   "--camera", "persp", "--json", "--resolution", "data",
                   "--tolerance", "1e-9", "--trace-option", "threads=2"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert rc == 1  # the box is exact but float32 rays are not that exact
    row = json.loads(lines[0])
    assert row["kind"] == "box" and row["camera"] == "persp" and row["passed"] is False
    assert cli.main(["validate", "--trace-option", "nope=1"]) == 2
    with pytest.raises(SystemExit):
        cli.main(["validate", "--kinds", "pyramid"])


def test_write_heatmaps_rejects_empty(tmp_path):
    with pytest.raises(ValueError):
        write_heatmaps(str(tmp_path / "x.png"), [])
