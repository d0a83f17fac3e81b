"""Geometry model: shapes for the default and small backbones, level choice, checkpoints,
local pretrained weights."""

from __future__ import annotations

import logging
import math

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


def test_nhwc_feature_maps_are_permuted():
    # swin / mambaout / sequencer features come out (B, H, W, C) from timm's wrappers
    torch.manual_seed(0)
    m = create_geometry_model("mambaout_femto", grid=8, input_size=64, head_channels=8).eval()
    assert str(m.backbone.output_fmt.value) == "NHWC"
    x = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        y = m(x)
        f = m.backbone(x)[-1]
    assert y.shape == (2, 8, 8) and (y >= 0).all()
    assert f.shape[-1] == m.config.feature_channels       # channels last, as timm says


def test_pretrained_file_of_another_architecture_is_refused(tmp_path):
    # resnet34's first blocks have resnet18's shapes: timm would load them silently
    sd = timm.create_model("resnet18").state_dict()
    other = dict(sd)
    for k, v in sd.items():
        if k.startswith("layer1.1."):
            other[k.replace("layer1.1.", "layer1.2.")] = v.clone()
    torch.save(other, tmp_path / "resnet34ish.pth")
    with pytest.raises(ValueError, match="resnet34ish.pth.*another architecture"):
        create_geometry_model("resnet18", input_size=64,
                              pretrained_file=str(tmp_path / "resnet34ish.pth"))
    # the classification head of the same architecture is not "another architecture", even
    # when the features model has no such layers (mobilenetv3's conv_head)
    ref = timm.create_model("mobilenetv3_small_050")
    torch.save(ref.state_dict(), tmp_path / "mnv3.pth")
    m = create_geometry_model("mobilenetv3_small_050", input_size=64, head_channels=8,
                              pretrained_file=str(tmp_path / "mnv3.pth"))
    torch.testing.assert_close(m.backbone.conv_stem.weight, ref.conv_stem.weight)


def test_backbone_without_features_only_support_is_a_clear_error():
    # inception_v3 with its auxiliary classifier refuses features_only (an assert in timm)
    with pytest.raises(ValueError, match="inception_v3.*features_only"):
        create_geometry_model("inception_v3", aux_logits=True)


def test_pretrained_file_missing_a_kept_tensor_is_refused_whatever_timm_logs(tmp_path, caplog):
    # the check compares state-dict keys itself (timm only logs what it skipped, and its
    # features wrappers rename flattened modules: convnext's "stages.0" is "stages_0" there)
    name = "test_convnext"
    ref = timm.create_model(name)
    sd = ref.state_dict()
    kept = create_geometry_model(name, grid=4, input_size=32, feature_index=1, head_channels=4)
    assert any(k.startswith("stages_0.") for k in kept.backbone.state_dict())
    gap = {k: v for k, v in sd.items() if k != "stages.0.blocks.0.gamma"}
    torch.save(gap, tmp_path / "gap.pth")
    with caplog.at_level(logging.CRITICAL, logger="timm"):   # nothing for a log parser to see
        with pytest.raises(ValueError, match=r"gap.pth.*1 backbone tensors missing.*"
                                             r"stages.0.blocks.0.gamma"):
            create_geometry_model(name, grid=4, input_size=32, feature_index=1,
                                  head_channels=4, pretrained_file=str(tmp_path / "gap.pth"))
    # tensors beyond the truncation point (stage 3) may be absent: they are not used
    deep = {k: v for k, v in sd.items() if not k.startswith("stages.3.")}
    torch.save(deep, tmp_path / "deep.pth")
    m = create_geometry_model(name, grid=4, input_size=32, feature_index=1, head_channels=4,
                              pretrained_file=str(tmp_path / "deep.pth"))
    torch.testing.assert_close(m.backbone.state_dict()["stages_0.blocks.0.gamma"],
                               sd["stages.0.blocks.0.gamma"])


def test_peak_shape_head_is_the_peak_times_a_shape_in_0_1(tmp_path):
    torch.manual_seed(2)
    m = create_geometry_model("resnet18", grid=19, input_size=64, head_channels=16,
                              head="peak_shape").eval()
    assert m.config.head == "peak_shape"
    x = torch.randn(3, 3, 64, 64)
    with torch.no_grad():
        y, peak = m(x, with_peak=True)
        y0 = m(x)
    assert y.shape == (3, 19, 19) and peak.shape == (3,) and (y >= 0).all()
    torch.testing.assert_close(y0, y)
    # initialised as the dense head starts: peak 0.14, shape 0.5, 0.07 image widths everywhere
    torch.testing.assert_close(peak, torch.full((3,), 0.14), atol=2e-3, rtol=0)
    torch.testing.assert_close(y, torch.full_like(y, 0.07), atol=2e-3, rtol=0)
    assert (y <= peak[:, None, None] + 1e-7).all()   # shape <= 1: never above the peak
    # a shape that reaches 1 (saturated sigmoid) gives the peak M in every cell
    with torch.no_grad():
        m.head.out.weight.zero_()
        m.head.out.bias.fill_(4.0)            # sigmoid(10 * 4) = 1
        y, peak = m(x, with_peak=True)
    torch.testing.assert_close(y.amax(dim=(1, 2)), peak)
    torch.testing.assert_close(y, peak[:, None, None].expand_as(y))
    # ... and a peak of 0.5 (softplus, beta 10: pre-activation log(expm1(5)) / 10)
    with torch.no_grad():
        m.head.peak.weight.zero_()
        m.head.peak.bias.fill_(math.log(math.expm1(5.0)) / 10)
        y, peak = m(x, with_peak=True)
    torch.testing.assert_close(peak, torch.full((3,), 0.5))
    torch.testing.assert_close(y.amax(dim=(1, 2)), torch.full((3,), 0.5))
    # checkpoint round trip: the head kind and its peak layer come back
    path = save_checkpoint(tmp_path / "ps.pt", m, extra={})
    m2, cfg, _ = load_checkpoint(path)
    assert cfg.head == "peak_shape" and "head.peak.weight" in m2.state_dict()
    x = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(m2(x, with_peak=True), m(x, with_peak=True))
    with pytest.raises(ValueError, match="head must be one of"):
        create_geometry_model("resnet18", input_size=64, head="split")


def _small_head_model(head, seed):
    """A resnet18 geometry model at 64 px with a 16-channel head ``head`` and a batch of 3
    random images, seeded."""
    torch.manual_seed(seed)
    m = create_geometry_model("resnet18", grid=19, input_size=64, head_channels=16, head=head)
    return m, torch.randn(3, 3, 64, 64)


def test_peak_norm_head_peak_is_the_grid_maximum(tmp_path):
    m, x = _small_head_model("peak_norm", 4)
    with torch.no_grad():
        m.head.out.weight.normal_(std=0.1)       # a shape that varies over the grid
        y, peak = m.eval()(x, with_peak=True)
    assert y.shape == (3, 19, 19) and (y >= 0).all() and y.std() > 0
    torch.testing.assert_close(y.amax(dim=(1, 2)), peak)   # the shape's maximum is 1
    m2, cfg, _ = load_checkpoint(save_checkpoint(tmp_path / "pn.pt", m))
    assert cfg.head == "peak_norm" and m2.head.normalise
    with torch.no_grad():
        torch.testing.assert_close(m2(x), y)
    # initialised at 0.07 everywhere, as the dense head
    fresh = create_geometry_model("resnet18", input_size=64, head_channels=16,
                                  head="peak_norm").eval()
    with torch.no_grad():
        torch.testing.assert_close(fresh(x), torch.full_like(y, 0.07), atol=2e-3, rtol=0)


def test_dense_peak_head_is_the_dense_grid_rescaled_to_the_peak(tmp_path):
    m, x = _small_head_model("dense_peak", 5)
    # initialised at 0.07 everywhere, as the dense head (softplus(0) / 10 = 0.0693, M = 0.07)
    with torch.no_grad():
        y, peak = m.eval()(x, with_peak=True)
    torch.testing.assert_close(peak, torch.full((3,), 0.07), atol=5e-4, rtol=0)
    torch.testing.assert_close(y, torch.full_like(y, 0.07), atol=2e-3, rtol=0)
    with torch.no_grad():
        m.head.out.weight.normal_(std=0.1)       # a dense grid that varies over the cells
        m.head.peak.weight.zero_()
        m.head.peak.bias.fill_(math.log(math.expm1(5.0)) / 10)   # M = 0.5 (softplus, beta 10)
        y, peak = m(x, with_peak=True)
        h = m.head.body(m.backbone(x)[-1])
        dense = m.head._dense(h)                 # the dense head's own grid of the same layers
    assert y.shape == (3, 19, 19) and peak.shape == (3,) and (y >= 0).all() and y.std() > 0
    torch.testing.assert_close(peak, torch.full((3,), 0.5))
    torch.testing.assert_close(y.amax(dim=(1, 2)), peak)        # the grid's maximum is M
    # the profile is the dense grid's: y = dense * 0.5 / max(dense), cell for cell
    torch.testing.assert_close(y, dense * 0.5 / dense.amax(dim=(1, 2), keepdim=True))
    # the gradient reaches both the dense grid's layer and the peak's
    m.train()
    y, peak = m(x, with_peak=True)
    (y - 0.1).square().mean().backward()
    assert m.head.out.weight.grad.abs().sum() > 0 and m.head.peak.weight.grad.abs().sum() > 0
    m.eval()
    # checkpoint round trip: the head kind and its peak layer come back
    m2, cfg, _ = load_checkpoint(save_checkpoint(tmp_path / "dp.pt", m))
    assert cfg.head == "dense_peak" and type(m2.head).__name__ == "DensePeakHead"
    assert "head.peak.weight" in m2.state_dict()
    with torch.no_grad():
        torch.testing.assert_close(m2(x, with_peak=True), m(x, with_peak=True))


def test_checkpoint_without_head_field_loads_the_dense_head(tmp_path):
    torch.manual_seed(3)
    m = create_geometry_model("resnet18", grid=19, input_size=64, head_channels=16).eval()
    path = save_checkpoint(tmp_path / "c.pt", m)
    ck = torch.load(path, weights_only=True)
    del ck["model_config"]["head"]             # as written before the field existed
    torch.save(ck, tmp_path / "old.pt")
    m2, cfg, _ = load_checkpoint(tmp_path / "old.pt")
    assert cfg.head == "dense" and cfg == m.config
    x = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(m2(x), m(x))
        y, peak = m2(x, with_peak=True)             # the dense head's peak: the grid's maximum
    torch.testing.assert_close(peak, y.amax(dim=(1, 2)))
