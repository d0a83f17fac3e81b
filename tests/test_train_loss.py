"""The grid losses of train_geometry.train on hand-made grids (numbers worked out by hand)."""

import math

import pytest
import torch

from train_geometry.train import LOG_L1_SCALE, grid_loss, log_l1

S = LOG_L1_SCALE  # 1/32


def _grids():
    # one 2x2 grid: background predicted 0.0625, a thin wall (0.02) predicted 0, a thick cell
    # (0.5) predicted 0.25, a foreground cell (0.25) predicted exactly
    pred = torch.tensor([[[0.0625, 0.0], [0.25, 0.25]]])
    target = torch.tensor([[[0.0, 0.02], [0.5, 0.25]]])
    return pred, target


def test_log_l1_per_cell_numbers():
    pred, target = _grids()
    e = log_l1(pred, target)[0]
    assert S == 1 / 32
    # S * |log(1 + p/S) - log(1 + t/S)|
    assert e[0, 0].item() == pytest.approx(S * math.log(3.0), rel=1e-6)        # 1 + 2 vs 1
    assert e[0, 1].item() == pytest.approx(S * math.log(1.64), rel=1e-6)       # 1 vs 1 + 0.64
    assert e[1, 0].item() == pytest.approx(S * math.log(17.0 / 9.0), rel=1e-6)  # 9 vs 17
    assert e[1, 1].item() == 0.0
    # thin cells cost about what L1 says, thick ones far less: 0.25 off a 0.5 cell costs less
    # than 0.0625 off the background (L1 says four times more)
    assert e[1, 0] < e[0, 0]
    assert abs(e[0, 1].item() - 0.02) < 0.005


def test_grid_loss_with_the_foreground_term():
    pred, target = _grids()
    # l1: mean |e| over 4 cells, plus fg_weight * mean over the foreground cells (> 1/32:
    # 0.5 and 0.25; the 0.02 wall is below the threshold)
    l1 = (0.0625 + 0.02 + 0.25 + 0.0) / 4
    assert grid_loss(pred, target, "l1").item() == pytest.approx(l1, rel=1e-6)
    assert grid_loss(pred, target, "l1", fg_weight=0.5).item() == pytest.approx(
        l1 + 0.5 * (0.25 + 0.0) / 2, rel=1e-6)
    mse = (0.0625 ** 2 + 0.02 ** 2 + 0.25 ** 2) / 4
    assert grid_loss(pred, target, "mse").item() == pytest.approx(mse, rel=1e-6)
    logs = S * (math.log(3.0) + math.log(1.64) + math.log(17.0 / 9.0)) / 4
    assert grid_loss(pred, target, "log_l1").item() == pytest.approx(logs, rel=1e-6)
    assert grid_loss(pred, target, "log_l1", fg_weight=1.0).item() == pytest.approx(
        logs + S * math.log(17.0 / 9.0) / 2, rel=1e-6)


def test_log_l1_gradient_falls_with_thickness_and_minimum_is_the_target():
    # d/dp at p: S / (S + p) (sign of p - t); L1's is 1 everywhere
    p = torch.tensor([0.0, 0.5], requires_grad=True)
    t = torch.tensor([0.25, 0.25])
    log_l1(p, t).sum().backward()
    assert p.grad[0].item() == pytest.approx(-1.0, rel=1e-6)
    assert p.grad[1].item() == pytest.approx(S / (S + 0.5), rel=1e-5)
    # the per-cell minimiser over a grid of candidates is the target itself
    cand = torch.linspace(0, 1, 1001)
    best = cand[log_l1(cand, torch.full_like(cand, 0.37)).argmin()]
    assert best.item() == pytest.approx(0.37, abs=1e-3)


def test_unknown_loss_is_refused_by_the_config(tmp_path):
    from train_geometry.train import TrainConfig

    with pytest.raises(ValueError, match="loss must be one of"):
        TrainConfig(data_dir=str(tmp_path), out_dir=str(tmp_path / "r"), loss="log")
    assert TrainConfig(data_dir=str(tmp_path), out_dir=str(tmp_path / "r"),
                       loss="log_l1").loss == "log_l1"


# ----------------------------------------------------------------- the volume term (sum_weight)

def _block(value=0.25, peak=None):
    """(1, 19, 19): a 4 x 6 block of ``value`` at rows 5-8, columns 3-8; ``peak`` at (6, 5)."""
    g = torch.zeros(1, 19, 19)
    g[0, 5:9, 3:9] = value
    if peak is not None:
        g[0, 6, 5] = peak
    return g


def test_volume_term_o1_matches_the_features_and_its_gradient_closes_the_gap():
    import numpy as np

    from train_geometry.features import geometric_features
    from train_geometry.train import volume_log_error

    target = _block()                       # a face-on box: o1 = 1
    pred = _block(peak=0.5).requires_grad_(True)
    # o1(pred) = S / (A * M) = (23 * 0.25 + 0.5) / (24 * 0.5) = 6.25 / 12 (the cells cancel)
    o1p = 6.25 / 12.0
    assert geometric_features(pred.detach()[0].numpy())["o1"] == pytest.approx(o1p, rel=1e-9)
    assert geometric_features(target[0].numpy())["o1"] == pytest.approx(1.0, rel=1e-9)
    err, ok = volume_log_error(pred, target, "o1")
    assert ok.tolist() == [True]
    assert err.item() == pytest.approx(abs(math.log(o1p)), rel=1e-5)
    err.sum().backward()
    g = pred.grad[0]
    # ln o1 = ln S - ln A - ln M: o1 too low, so descent raises every foreground cell by
    # 1 / S (S in image widths: 6.25) and lowers the maximum by 1 / M - 1 / S
    assert g[5, 3].item() == pytest.approx(-1 / 6.25, rel=1e-5)
    assert g[6, 5].item() == pytest.approx(1 / 0.5 - 1 / 6.25, rel=1e-5)
    assert g[0, 0].item() == 0.0 and g[4, 3].item() == 0.0      # background: no gradient
    with torch.no_grad():
        stepped = pred - 0.05 * pred.grad
    after = geometric_features(stepped[0].numpy())["o1"]
    assert o1p < after < 1.0
    assert np.isfinite(after)


def test_volume_term_sum_kind_and_which_images_count():
    from train_geometry.train import volume_log_error

    target = torch.cat([_block(), _block(), torch.zeros(1, 19, 19)])   # third: empty mask
    pred = torch.cat([_block(0.125), torch.zeros(1, 19, 19), _block()]).requires_grad_(True)
    err, ok = volume_log_error(pred, target, "sum")
    # an empty true mask does not count; an empty prediction does (its sum is ~0)
    assert ok.tolist() == [True, True, False]
    assert err[0].item() == pytest.approx(math.log(6.0 / 3.0), rel=1e-5)
    assert err[1].item() == pytest.approx(math.log(6.0 / 1e-6), rel=1e-4)
    assert err[2].item() == 0.0
    err[0].backward()
    # sum too low: descent raises every cell, background included, by 1 / sum
    assert torch.allclose(pred.grad[0], torch.full((19, 19), -1 / 3.0), rtol=1e-5)
    # o1 needs a foreground cell in both masks: only the first image counts
    e1, ok1 = volume_log_error(pred.detach(), target, "o1")
    assert ok1.tolist() == [True, False, False]
    assert e1[0].item() == pytest.approx(0.0, abs=1e-6)     # a uniformly thinner box: o1 = 1


def test_grid_loss_adds_the_volume_term_as_a_mean_over_the_images_that_count():
    from train_geometry.train import volume_log_error

    target = torch.cat([_block(), torch.zeros(1, 19, 19)])
    pred = torch.cat([_block(peak=0.5), _block()])
    base = grid_loss(pred, target, "l1", fg_weight=0.5).item()
    err, _ = volume_log_error(pred, target, "o1")
    assert grid_loss(pred, target, "l1", fg_weight=0.5, sum_weight=0.3).item() == pytest.approx(
        base + 0.3 * err[0].item(), rel=1e-6)
    # no image counts: the term is 0, not NaN
    assert grid_loss(pred, torch.zeros_like(target), "l1", sum_weight=1.0).item() == (
        pytest.approx(grid_loss(pred, torch.zeros_like(target), "l1").item(), rel=1e-7))


def test_volume_term_options_are_checked_by_the_config(tmp_path):
    from train_geometry.train import TrainConfig

    kw = dict(data_dir=str(tmp_path), out_dir=str(tmp_path / "r"))
    with pytest.raises(ValueError, match="sum_kind must be one of"):
        TrainConfig(**kw, sum_kind="volume")
    with pytest.raises(ValueError, match="sum_weight must be finite and >= 0"):
        TrainConfig(**kw, sum_weight=-1.0)
    c = TrainConfig(**kw, sum_weight=0.25, sum_kind="sum")
    d = c.to_dict()
    assert (d["sum_weight"], d["sum_kind"]) == (0.25, "sum")
    assert TrainConfig.from_dict(d) == c
    assert TrainConfig(**kw).sum_weight == 0.0            # off by default


def test_volume_term_o1_fg_reads_the_prediction_on_the_true_foreground():
    from train_geometry.train import volume_log_error

    target = _block()
    # a spurious cell outside the true mask and a peak inside it
    pred = _block(peak=0.5)
    pred[0, 12, 12] = 0.9
    pred.requires_grad_(True)
    err, ok = volume_log_error(pred, target, "o1_fg")
    assert ok.tolist() == [True]
    # S_p / S_t = 6.25 / 6, M_p / M_t = 0.5 / 0.25: the 0.9 outside does not count
    assert err.item() == pytest.approx(abs(math.log(6.25 / 6.0) - math.log(2.0)), rel=1e-5)
    err.sum().backward()
    g = pred.grad[0]
    assert g[12, 12].item() == 0.0 and g[0, 0].item() == 0.0
    assert g[5, 3].item() == pytest.approx(-1 / 6.25, rel=1e-5)       # raise the wall cells
    assert g[6, 5].item() == pytest.approx(1 / 0.5 - 1 / 6.25, rel=1e-5)  # lower the peak
    # an all-zero prediction gives a finite value (no NaN from ln 0)
    zero = torch.zeros(1, 19, 19, requires_grad=True)
    e0, ok0 = volume_log_error(zero, target, "o1_fg")
    assert ok0.tolist() == [True] and torch.isfinite(e0).all()


def test_peak_term_is_the_log_error_of_the_peak_on_images_with_a_mask(tmp_path):
    from train_geometry.train import TrainConfig, peak_log_error

    target = torch.zeros(3, 4, 4)
    target[0, 1, 1] = 0.4                        # peak 0.4
    target[1, 2, 2] = 0.02                       # below 1/32: no foreground, does not count
    target[2, 0, 0], target[2, 3, 3] = 0.1, 0.2  # peak 0.2
    peak = torch.tensor([0.2, 0.5, 0.2])
    err, ok = peak_log_error(peak, target)
    assert ok.tolist() == [True, False, True]
    assert err.tolist() == pytest.approx([math.log(2.0), 0.0, 0.0], abs=1e-6)
    pred = torch.full_like(target, 0.1)
    base = grid_loss(pred, target, "l1").item()
    # mean over the two images that count: ln 2 / 2
    assert grid_loss(pred, target, "l1", peak=peak, peak_weight=0.5).item() == pytest.approx(
        base + 0.5 * math.log(2.0) / 2, rel=1e-6)
    # without a head's peak, the grid's maximum (0.1 against 0.4 and 0.2: ln 4 and ln 2)
    assert grid_loss(pred, target, "l1", peak_weight=1.0).item() == pytest.approx(
        base + (math.log(4.0) + math.log(2.0)) / 2, rel=1e-6)
    # the gradient raises a low peak and lowers a high one
    p = torch.tensor([0.2, 0.5, 0.4], requires_grad=True)
    grid_loss(pred, target, "l1", peak=p, peak_weight=1.0).backward()
    assert p.grad[0] < 0 and p.grad[1] == 0 and p.grad[2] > 0
    kw = dict(data_dir=str(tmp_path), out_dir=str(tmp_path / "r"))
    with pytest.raises(ValueError, match="peak_weight must be finite and >= 0"):
        TrainConfig(**kw, peak_weight=-0.1)
    with pytest.raises(ValueError, match="head must be one of"):
        TrainConfig(**kw, head="split")
    c = TrainConfig(**kw, head="peak_shape", peak_weight=0.25)
    assert TrainConfig.from_dict(c.to_dict()) == c
    assert (TrainConfig(**kw).head, TrainConfig(**kw).peak_weight) == ("dense", 0.0)
