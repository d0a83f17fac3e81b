"""Geometry model: shapes for the default and small backbones, level choice, checkpoints,
local pretrained weights."""

from __future__ import annotations

import pytest
import timm
import torch

from train_geometry.model import (GeometryConfig, create_geometry_model, load_checkpoint,
                                  save_checkpoint)


def test_xception41_default_is_stride16_19x19():
    torch.manual_seed(0)
    m = create_geometry_model()  # xception41, grid 19, input 299, random init
    c = m.config
    assert (c.backbone, c.input_size, c.feature_index, c.feature_reduction,
            c.feature_channels) == ("xception41", 299, 3, 16, 1024)
    m.eval()
    x = torch.randn(1, 3, 299, 299)
    with torch.no_grad():
        feat = m.backbone(x)[-1]
        y = m(x)
    assert feat.shape == (1, 1024, 19, 19)  # no pooling needed: the map is the grid
    assert y.shape == (1, 19, 19) and (y >= 0).all()
    # truncated: nothing past the stride-16 level is built
    assert len(m.backbone.feature_info.channels()) == 1


@pytest.mark.parametrize("name,size,grid", [("resnet18", 64, 19), ("mobilenetv3_small_050", 96, 19),
                                            ("efficientnet_b0", 64, 8)])
def test_small_backbones_any_grid(name, size, grid):
    m = create_geometry_model(name, grid=grid, input_size=size, head_channels=32).eval()
    red = m.config.feature_reduction
    # the chosen level is the one whose map is nearest the grid
    levels = timm.create_model(name, features_only=True).feature_info.reduction()
    best = min(abs(-(-size // r) - grid) for r in levels)
    assert abs(-(-size // red) - grid) == best
    with torch.no_grad():
        y = m(torch.randn(2, 3, size, size))
    assert y.shape == (2, grid, grid) and (y >= 0).all()
    assert m.config.mean == tuple(timm.create_model(name).pretrained_cfg["mean"])


def test_checkpoint_roundtrip(tmp_path):
    torch.manual_seed(1)
    m = create_geometry_model("resnet18", grid=19, input_size=64, head_channels=16,
                              activation="relu").eval()
    path = save_checkpoint(tmp_path / "c.pt", m, extra={"train_fg_mean": 0.21, "step": 3})
    m2, cfg, extra = load_checkpoint(path)
    assert cfg == m.config and isinstance(cfg, GeometryConfig)
    assert extra == {"train_fg_mean": 0.21, "step": 3}
    x = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(m2(x), m(x))
    assert GeometryConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a thickgen.geometry"):
        load_checkpoint(tmp_path / "other.pt")


def test_pretrained_file_loads_local_weights(tmp_path):
    # a "pretrained" classification checkpoint written here (nothing can be downloaded)
    torch.manual_seed(123)
    ref = timm.create_model("resnet18")
    with torch.no_grad():
        ref.conv1.weight.mul_(3.0)
    torch.save({"state_dict": ref.state_dict()}, tmp_path / "resnet18_local.pth")
    m = create_geometry_model("resnet18", input_size=64,
                              pretrained_file=str(tmp_path / "resnet18_local.pth"))
    torch.testing.assert_close(m.backbone.conv1.weight, ref.conv1.weight)
    torch.testing.assert_close(m.backbone.layer1[0].conv1.weight, ref.layer1[0].conv1.weight)
    fresh = create_geometry_model("resnet18", input_size=64)
    assert not torch.allclose(fresh.backbone.conv1.weight, ref.conv1.weight)
    with pytest.raises(ValueError, match="does not exist"):
        create_geometry_model("resnet18", pretrained_file=str(tmp_path / "nope.pth"))
    torch.save({"state_dict": timm.create_model("mobilenetv3_small_050").state_dict()},
               tmp_path / "wrong.pth")
    with pytest.raises(ValueError, match="wrong.pth"):
        create_geometry_model("resnet18", pretrained_file=str(tmp_path / "wrong.pth"))


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown timm backbone"):
        create_geometry_model("not_a_model")
    with pytest.raises(ValueError, match="grid"):
        create_geometry_model("resnet18", grid=0)
    with pytest.raises(ValueError, match="activation"):
        create_geometry_model("resnet18", activation="tanh")
