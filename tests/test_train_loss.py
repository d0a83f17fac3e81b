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
