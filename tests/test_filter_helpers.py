"""The torch filter's public helpers beyond kalman_filter: the gains and Cholesky factors it
returns, gain, covariances, mean_update and steady_state, each held against the equations or
against the filter itself."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kalmanbc.filters import reference, torchkf
from kalmanbc.training.sysid import LinearGaussianModel


def _system(seed: int = 0, n: int = 4, m: int = 2, T: int = 30):
    g = torch.Generator().manual_seed(seed)

    def spd(k: int) -> torch.Tensor:
        A = torch.randn(k, k, generator=g, dtype=torch.float64)
        return A @ A.mT / k + 0.2 * torch.eye(k, dtype=torch.float64)

    F = 0.9 * torch.eye(n, dtype=torch.float64) + 0.1 * torch.randn(
        n, n, generator=g, dtype=torch.float64
    )
    H = torch.randn(m, n, generator=g, dtype=torch.float64)
    zs = torch.randn(3, T, m, generator=g, dtype=torch.float64)
    return zs, F, H, spd(n), spd(m), torch.zeros(n, dtype=torch.float64), spd(n)


def test_the_filter_returns_its_gains_and_the_cholesky_factors_of_s():
    """L_k L_kᵀ = H P⁻_k Hᵀ + R and K_k = P⁻_k Hᵀ S_k⁻¹ at every observed step, K_k = 0 where
    nothing is observed, and x_k = x⁻_k + K_k (z_k − H x⁻_k)."""
    zs, F, H, Q, R, x0, P0 = _system()
    zs[1, 7] = float("nan")  # one step missing in one sequence: covariances per sequence
    r = torchkf.kalman_filter(zs, F, H, Q, R, x0, P0)
    assert r.L.shape == (3, 30, 2, 2) and r.K.shape == (3, 30, 4, 2)
    S = reference.innovation_covariance(r.P_prior.numpy(), H.numpy(), R.numpy())
    np.testing.assert_allclose((r.L @ r.L.mT).numpy(), S, rtol=1e-13, atol=1e-13)
    K = r.P_prior @ H.mT @ torch.linalg.inv(torch.as_tensor(S))
    observed = ~torch.isnan(zs).all(-1)
    torch.testing.assert_close(r.K[observed], K[observed], rtol=1e-11, atol=1e-12)
    assert not r.K[1, 7].any()
    z = torch.nan_to_num(zs)
    x = torchkf.mean_update(r.x_prior, z, H, r.K)
    torch.testing.assert_close(x, r.x, rtol=1e-12, atol=1e-12)
    # The numpy reference's update gives the same gains, step by step.
    prior = (r.x_prior[0, 3].numpy(), r.P_prior[0, 3].numpy())
    ref = reference.update(*prior, zs[0, 3].numpy(), H.numpy(), R.numpy())
    np.testing.assert_allclose(r.K[0, 3].numpy(), ref.K, rtol=1e-12, atol=1e-13)


def test_gain_is_the_update_s_covariance_half():
    zs, _, H, _, R, x0, P0 = _system(1)
    g = torchkf.gain(P0, H, R)
    u = torchkf.update(x0, P0, zs[0, 0], H, R)
    for a, b in ((g.S, u.S), (g.K, u.K), (g.P, u.P)):
        assert torch.equal(a, b)
    torch.testing.assert_close(g.L @ g.L.mT, g.S, rtol=1e-14, atol=1e-14)
    with pytest.raises(ValueError, match="R: expected shape"):
        torchkf.gain(P0, H, torch.eye(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="not positive definite"):
        torchkf.gain(P0, H, -10.0 * torch.eye(2, dtype=torch.float64), validate=False)


def test_covariances_are_the_filter_s_covariance_pass():
    """The covariance pass alone equals the filter's, by the strategy the filter takes (the
    steady-state scan here) and by the loop."""
    zs, F, H, Q, R, x0, P0 = _system(2, T=200)
    r = torchkf.kalman_filter(zs, F, H, Q, R, x0, P0)
    assert torchkf.strategy(zs, F, H, Q, R, x0, P0).covariance == "steady_scan"
    c = torchkf.covariances(F, H, Q, R, P0, 200)
    for a, b in zip(c, (r.P_prior[0], r.P[0], r.L[0], r.K[0]), strict=True):
        assert torch.equal(a, b)
    with torchkf.forced(covariance="loop"):
        loop = torchkf.covariances(F, H, Q, R, P0, 200)
    for a, b in zip(c, loop, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    mask = torch.arange(200) % 4 != 0
    cm = torchkf.covariances(F, H, Q, R, P0, 200, mask=mask)
    assert not cm.K[::4].any() and torch.equal(cm.P[4], cm.P_prior[4])
    with pytest.raises(ValueError, match="T: expected a positive int"):
        torchkf.covariances(F, H, Q, R, P0, 0)


def test_steady_state_is_the_filter_s_fixed_point_and_warns_when_there_is_none():
    zs, F, H, Q, R, x0, P0 = _system(3, T=400)
    ss = torchkf.steady_state(F, H, Q, R, P0)
    assert ss.converged and 0 < ss.steps < 400
    r = torchkf.kalman_filter(zs, F, H, Q, R, x0, P0)
    torch.testing.assert_close(r.P_prior[0, -1], ss.P_prior, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(r.K[0, -1], ss.K, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(ss.L @ ss.L.mT, ss.S, rtol=1e-13, atol=1e-13)
    # An unobserved mode that grows: P⁻ grows without bound, no fixed point.
    F2 = torch.diag(torch.tensor([1.1, 0.5], dtype=torch.float64))
    H2 = torch.tensor([[0.0, 1.0]], dtype=torch.float64)
    eye2 = torch.eye(2, dtype=torch.float64)
    with pytest.warns(RuntimeWarning, match="did not converge in 50 steps"):
        out = torchkf.steady_state(F2, H2, eye2, eye2[:1, :1], eye2, max_steps=50)
    assert not out.converged and out.steps == 50
    # sysid's invariants use it, and warn the same way.
    model = LinearGaussianModel(
        F=F2.numpy(), H=H2.numpy(), Q=np.eye(2), R=np.eye(1), x0=np.zeros(2), P0=np.eye(2)
    )
    with pytest.warns(RuntimeWarning, match="did not converge"):
        model.steady_state(max_steps=50)
