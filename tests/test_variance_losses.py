"""The variance critic's losses (``ppoc.variance_loss``): values by hand, their minimiser
E[y], a fit of a variance spanning three orders of magnitude, and the heads' names."""

from __future__ import annotations

import math

import pytest
import torch

from safeoc.deep.config import PPOCConfig
from safeoc.deep.ppoc import SIGMA_FLOOR, side_variance_loss, variance_loss
from safeoc.returns import VARIANCE_LOSSES, head_loss, head_name, head_target

Y = torch.tensor([1.0, 3.0])


def test_each_loss_by_hand() -> None:
    # sigma 2 at both rows, targets 1 and 3: mse = ((2-1)^2 + (2-3)^2) / 4 = 0.5; gamma =
    # mean(y / 2) + log 2 = 1 + log 2; beta-nll = 2^0.5 (1 + log 2) (the floor 1e-8 aside).
    sigma = torch.full((2,), 2.0)
    assert float(variance_loss(sigma, Y, "mse", 0.5)) == pytest.approx(0.5)
    assert float(variance_loss(sigma, Y, "gamma", 0.5)) == pytest.approx(1 + math.log(2))
    beta_nll = math.sqrt(2) * (1 + math.log(2))
    assert float(variance_loss(sigma, Y, "beta-nll", 0.5)) == pytest.approx(beta_nll)
    assert float(variance_loss(sigma, Y, "beta-nll", 0.0)) == pytest.approx(1 + math.log(2))
    with pytest.raises(ValueError, match="unknown variance loss 'l1'"):
        variance_loss(sigma, Y, "l1", 0.5)


@pytest.mark.parametrize("loss", VARIANCE_LOSSES)
@pytest.mark.parametrize("beta", [0.5, 1.0])
def test_each_loss_is_minimised_at_the_mean_target(loss: str, beta: float) -> None:
    # One sigma for targets 1 and 3: the gradient is zero at their mean 2 (less the floor),
    # negative below it and positive above it, so gradient descent goes to E[y].
    def slope(at: float) -> float:
        sigma = torch.tensor([at, at], requires_grad=True)
        variance_loss(sigma, Y, loss, beta).backward()
        assert sigma.grad is not None
        return float(sigma.grad.sum())

    assert slope(2.0 - (0.0 if loss == "mse" else SIGMA_FLOOR)) == pytest.approx(0.0, abs=1e-6)
    assert slope(1.5) < 0 < slope(2.5)


def fitted_over_true(loss: str, steps: int = 2000, seed: int = 0) -> torch.Tensor:
    """A 2x64 tanh network with a softplus head fitted by ``loss`` to y = v(x) z^2, z ~ N(0,
    1), so E[y | x] = v(x) = 10^(3x - 3) from 0.001 to 1; sigma / v on 101 points of [0, 1]."""
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    net = torch.nn.Sequential(
        torch.nn.Linear(1, 64), torch.nn.Tanh(), torch.nn.Linear(64, 64), torch.nn.Tanh()
    )
    net.append(torch.nn.Linear(64, 1))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(steps):
        x = torch.rand(64, 1, generator=g)
        y = 10 ** (3 * x[:, 0] - 3) * torch.randn(64, generator=g) ** 2
        opt.zero_grad()
        variance_loss(torch.nn.functional.softplus(net(x)[:, 0]), y, loss, 0.5).backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 0.5)
        opt.step()
    x = torch.linspace(0, 1, 101)[:, None]
    with torch.no_grad():
        return torch.nn.functional.softplus(net(x)[:, 0]) / 10 ** (3 * x[:, 0] - 3)


def test_the_scale_free_losses_fit_a_variance_over_three_orders_of_magnitude() -> None:
    # Single-sample targets y = v z^2 (chi-square noise around v, as (G - Q)^2 is around the
    # variance), v from 0.001 to 1. Measured (seed 0, 2,000 steps): gamma within x2
    # everywhere (median ratio 1.11; 1.05 at v = 0.001), beta-nll within x2 everywhere (median
    # 1.25; 1.78 at 0.001); the squared error 13x too large at v = 0.001 and within x2 at 60%
    # of the points only: its
    # gradient (sigma - y) is an absolute error that the largest variances dominate.
    torch.set_num_threads(1)
    for loss, median in (("gamma", 1.11), ("beta-nll", 1.25)):
        ratio = fitted_over_true(loss)
        assert ((ratio > 0.5) & (ratio < 2.0)).all(), (loss, ratio)
        assert float(ratio.median()) == pytest.approx(median, abs=0.1), loss
    mse = fitted_over_true("mse")
    assert float(mse[:10].min()) > 4.0  # far too large where the variance is small
    assert float(((mse > 0.5) & (mse < 2.0)).float().mean()) < 0.8


def test_side_heads_fit_each_by_its_own_loss() -> None:
    # The side heads' loss is the sum of each head's variance_loss, the squared-error ones as
    # before (one mean per column).
    side = torch.tensor([[1.0, 2.0, 4.0], [3.0, 2.0, 1.0]])
    y = torch.tensor([[2.0, 1.0, 3.0], [1.0, 3.0, 2.0]])
    losses = ("mse", "gamma", "beta-nll")
    want = sum(variance_loss(side[:, k], y[:, k], loss, 0.5) for k, loss in enumerate(losses))
    assert float(side_variance_loss(side, y, losses, 0.5)) == pytest.approx(float(want))
    mse = side_variance_loss(side, y, ("mse",) * 3, 0.5)
    assert torch.equal(mse, 0.5 * ((side - y) ** 2).mean(0).sum())


def test_the_heads_are_named_by_target_and_loss() -> None:
    assert head_name("deviation", "mse") == "deviation"  # as before the loss was a setting
    assert head_name("deviation", "gamma") == "deviation:gamma"
    assert (head_target("td:beta-nll"), head_loss("td:beta-nll")) == ("td", "beta-nll")
    assert (head_target("moment"), head_loss("moment")) == ("moment", "mse")
    cfg = PPOCConfig(variance_loss="gamma", side_variance_heads=True, side_variance_losses=True)
    assert cfg.variance_head == "deviation:gamma"
    assert cfg.side_targets == (
        "td:gamma",
        "dve:gamma",
        "moment:gamma",
        "deviation",
        "deviation:beta-nll",
    )
    assert PPOCConfig(side_variance_losses=True).side_targets == (
        "deviation:gamma",
        "deviation:beta-nll",
    )


def test_the_loss_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="variance_loss must be one of mse, gamma, beta-nll"):
        PPOCConfig(variance_loss="l2")
    with pytest.raises(ValueError, match="variance_loss_beta"):
        PPOCConfig(variance_loss_beta=3.0)
