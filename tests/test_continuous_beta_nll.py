"""The β-NLL training loss of the squashed-Gaussian head (``TrainConfig.nll_beta``)."""

from __future__ import annotations

import pytest
import torch

from kalmanbc.data import WindowDataset
from kalmanbc.data.dataset import synthetic_dataset
from kalmanbc.policies.ff import FFPolicy
from kalmanbc.policies.gaussian import SquashedGaussian
from kalmanbc.training import TrainConfig
from kalmanbc.training.fit import fit

BOX = {"kind": "box", "shape": [2], "low": [-2.0, -1.0], "high": [2.0, 3.0]}


def _out_and_action(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    out = torch.randn(7, 4, generator=g, dtype=torch.float64)
    out[:, 2:] = out[:, 2:].clamp(-3.0, 1.5)  # inside the log-std clamp, so it has gradients
    low, high = torch.tensor(BOX["low"]), torch.tensor(BOX["high"])
    action = low + (high - low) * torch.rand(7, 2, generator=g, dtype=torch.float64)
    return out, action


def test_beta_zero_is_the_plain_nll() -> None:
    head = SquashedGaussian(BOX)
    out, action = _out_and_action()
    plain = -head.log_prob(out, action).mean()
    assert torch.equal(head.nll(out, action, 0.0), plain)
    assert torch.equal(head.nll(out, action), plain)


@pytest.mark.parametrize("beta", [0.5, 1.0])
def test_beta_scales_each_mean_gradient_by_sigma_to_the_two_beta(beta: float) -> None:
    # d L_β / d mu_ij = sg(σ_ij^{2β}) d L_0 / d mu_ij: with β = 1 the squared-error gradient
    # (mu - u) / B, whatever σ.
    head = SquashedGaussian(BOX)
    out, action = _out_and_action(1)
    o0 = out.clone().requires_grad_(True)
    head.nll(o0, action, 0.0).backward()
    ob = out.clone().requires_grad_(True)
    head.nll(ob, action, beta).backward()
    sigma = torch.exp(out[:, 2:])
    assert o0.grad is not None and ob.grad is not None
    torch.testing.assert_close(
        ob.grad[:, :2], sigma ** (2 * beta) * o0.grad[:, :2], rtol=1e-12, atol=0
    )
    if beta == 1.0:
        v = (action - torch.tensor(BOX["low"], dtype=torch.float64)) / torch.tensor(
            [4.0, 4.0], dtype=torch.float64
        )
        u = 0.5 * torch.log(v / (1 - v))
        torch.testing.assert_close(ob.grad[:, :2], (out[:, :2] - u) / 7, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("beta", [-0.1, 1.5])
def test_beta_outside_zero_one_is_refused(beta: float) -> None:
    head = SquashedGaussian(BOX)
    out, action = _out_and_action()
    with pytest.raises(ValueError, match="beta"):
        head.nll(out, action, beta)
    with pytest.raises(ValueError, match="nll_beta"):
        TrainConfig(nll_beta=beta)


def test_nll_beta_on_a_discrete_policy_is_refused(tmp_path) -> None:
    w = WindowDataset(synthetic_dataset([5, 6]), 1)
    with pytest.raises(ValueError, match=r"nll_beta=0.5.*discrete"):
        fit(FFPolicy(3, 2), w, w, TrainConfig(nll_beta=0.5, epochs=1), tmp_path / "run")


def test_the_default_beta_is_half_for_continuous_actions_and_none_for_discrete() -> None:
    from kalmanbc.policies import make_policy
    from kalmanbc.training.config import DEFAULT_NLL_BETA
    from kalmanbc.training.losses import resolve_nll_beta

    continuous = make_policy("ff", obs_dim=3, n_actions=2, action_space=BOX)
    assert TrainConfig().nll_beta is None and DEFAULT_NLL_BETA == 0.5
    assert resolve_nll_beta(continuous, None) == 0.5
    assert resolve_nll_beta(continuous, 0.0) == 0.0  # the plain NLL, asked for
    assert resolve_nll_beta(FFPolicy(3, 2), None) == 0.0
    assert resolve_nll_beta(FFPolicy(3, 2), 0.0) == 0.0
    with pytest.raises(ValueError, match="nll_beta: expected a number in"):
        TrainConfig(nll_beta=True)
