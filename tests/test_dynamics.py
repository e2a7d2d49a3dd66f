"""The Neural-ODE covariance models: SPD by construction, zeroed field exact, solver consistency."""

from __future__ import annotations

import math

import pytest
import torch

from kalmanbc.dynamics import (
    CovarianceODE,
    cholesky_factor,
    covariance,
    normalised_innovation,
    num_params,
    params_from_covariance,
)


def _spd_report(C: torch.Tensor) -> tuple[float, float, int]:
    """(max asymmetry, min eigenvalue, number of failed Cholesky factorisations)."""
    asym = float((C - C.mT).abs().max())
    eig = float(torch.linalg.eigvalsh(C).min())
    fails = int((torch.linalg.cholesky_ex(C).info != 0).sum())
    return asym, eig, fails


# ------------------------------------------------------------------ the Cholesky map
@pytest.mark.parametrize("diagonal", [False, True])
def test_covariance_is_spd_for_any_parameters(diagonal: bool) -> None:
    g = torch.Generator().manual_seed(0)
    r, eps = 5, 1e-4
    theta = 20.0 * torch.randn(2000, num_params(r, diagonal), generator=g, dtype=torch.float64)
    C = covariance(theta, r, diagonal, eps)
    asym, eig, fails = _spd_report(C)
    assert asym == 0.0
    assert eig >= eps * (1 - 1e-6)
    assert fails == 0
    L = cholesky_factor(theta, r, diagonal)
    assert torch.equal(L, torch.tril(L))
    assert bool((torch.diagonal(L, dim1=-2, dim2=-1) > 0).all())
    if diagonal:
        assert torch.equal(C, torch.diag_embed(torch.diagonal(C, dim1=-2, dim2=-1)))


@pytest.mark.parametrize("diagonal", [False, True])
def test_params_from_covariance_inverts_the_map(diagonal: bool) -> None:
    g = torch.Generator().manual_seed(1)
    A = torch.randn(7, 4, 4, generator=g, dtype=torch.float64)
    C = A @ A.mT + 0.5 * torch.eye(4, dtype=torch.float64)
    if diagonal:
        C = torch.diag_embed(torch.diagonal(C, dim1=-2, dim2=-1))
    theta = params_from_covariance(C, diagonal, 1e-4)
    assert theta.shape == (7, num_params(4, diagonal))
    torch.testing.assert_close(covariance(theta, 4, diagonal, 1e-4), C, rtol=1e-12, atol=1e-12)


def test_first_use_under_inference_mode_does_not_break_autograd_later() -> None:
    # The map caches an index per size; built under inference_mode it must still be usable
    # by autograd afterwards (a size no other test uses, so the cache is cold here).
    with torch.inference_mode():
        covariance(torch.zeros(num_params(11)), 11)
    theta = torch.zeros(num_params(11), requires_grad=True)
    covariance(theta, 11).sum().backward()
    assert theta.grad is not None and torch.isfinite(theta.grad).all()


def test_cholesky_map_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match=r"theta: expected shape \(\.\.\., 10\)"):
        covariance(torch.zeros(3, 9), 4)
    with pytest.raises(ValueError, match="min_eigenvalue"):
        covariance(torch.zeros(10), 4, min_eigenvalue=0.0)
    with pytest.raises(ValueError, match="positive definite"):
        params_from_covariance(torch.zeros(3, 3))


# ------------------------------------------------------------------ the ODE model
def test_zeroed_vector_field_keeps_q_r_exactly_constant() -> None:
    for mode in ("autonomous", "innovation"):
        ode = CovarianceODE(
            4, 3, mode=mode, zero_init=False, seed=2, relaxation=0.3, time_input=True
        ).double()
        ode.zero_vector_field_()
        with torch.no_grad():
            ode.theta0.copy_(torch.randn(ode.p, dtype=torch.float64))
            Q0, R0 = ode.initial_covariances()
            if mode == "autonomous":
                theta = ode.trajectory(500, 0.2)
            else:
                theta = ode.theta0.expand(6, -1)
                for k in range(50):
                    c = 10 * torch.randn(6, 3, dtype=torch.float64)
                    theta = ode.advance(theta, 0.02, c=c, t=k * 0.02)
            Q, R = ode.covariances(theta)
        # θ bitwise: every solver step adds exactly zero. Q, R to rounding only (a batched matmul
        # may sum in another order than the unbatched one).
        assert torch.equal(theta, ode.theta0.detach().expand_as(theta))
        torch.testing.assert_close(Q, Q0.expand_as(Q), rtol=0, atol=1e-14)
        torch.testing.assert_close(R, R0.expand_as(R), rtol=0, atol=1e-14)


def test_zero_init_is_the_default_and_random_weights_move_theta() -> None:
    default = CovarianceODE(3, 2)
    assert torch.count_nonzero(default.net[-1].weight) == 0
    ode = CovarianceODE(3, 2, zero_init=False, seed=0)
    with torch.no_grad():
        theta = ode.trajectory(20, 0.2)
    assert float((theta[-1] - theta[0]).abs().max()) > 1e-3


def test_autonomous_grid_equals_chunks_and_stepwise_advance() -> None:
    ode = CovarianceODE(3, 2, zero_init=False, seed=3, time_input=True).double()
    with torch.no_grad():
        whole = ode.trajectory(30, 0.02)
        first = ode.trajectory(12, 0.02)
        rest = ode.trajectory(19, 0.02, theta_start=first[-1], start_step=11)
        chunked = torch.cat([first, rest[1:]])
        steps = [ode.theta0]
        for k in range(29):
            steps.append(ode.advance(steps[-1], 0.02, t=k * 0.02))
    assert torch.equal(whole, chunked)
    torch.testing.assert_close(torch.stack(steps), whole, rtol=0, atol=1e-13)


def test_innovation_mode_depends_on_the_innovation() -> None:
    ode = CovarianceODE(3, 2, mode="innovation", zero_init=False, seed=4)
    theta = ode.theta0.expand(2, -1)
    c = torch.tensor([[0.0, 0.0], [3.0, -3.0]])
    out = ode.advance(theta, 0.2, c=c)
    assert float((out[0] - out[1]).detach().abs().max()) > 1e-4
    with pytest.raises(ValueError, match="c: expected shape"):
        ode.advance(theta, 0.2)
    with pytest.raises(ValueError, match="trajectory: only for mode='autonomous'"):
        ode.trajectory(3, 0.2)


@pytest.mark.parametrize(
    "solver",
    [
        dict(method="euler"),
        dict(method="rk4", step_size=0.005),
        dict(method="dopri5", rtol=1e-8, atol=1e-10),
    ],
)
def test_solver_settings_agree_with_the_default(solver: dict) -> None:
    ref = CovarianceODE(3, 2, zero_init=False, seed=5, depth=2).double()
    ode = CovarianceODE(3, 2, zero_init=False, seed=5, depth=2, **solver).double()
    with torch.no_grad():
        a, b = ref.trajectory(11, 0.02), ode.trajectory(11, 0.02)
    # Different solvers of the same smooth ODE: equal to their truncation error, not exactly.
    torch.testing.assert_close(a, b, rtol=0, atol=1e-3 if solver["method"] == "euler" else 1e-8)


def test_gradients_reach_every_parameter() -> None:
    ode = CovarianceODE(3, 2, mode="innovation", zero_init=False, seed=6, depth=2)
    theta = ode.advance(ode.theta0.expand(4, -1), 0.2, c=torch.randn(4, 2))
    Q, R = ode.covariances(theta)
    (Q.sum() + R.sum()).backward()
    for name, p in ode.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert float(p.grad.abs().max()) > 0, name


def test_same_seed_same_weights() -> None:
    a = CovarianceODE(4, 2, zero_init=False, seed=7)
    b = CovarianceODE(4, 2, zero_init=False, seed=7)
    c = CovarianceODE(4, 2, zero_init=False, seed=8)
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)
    assert not torch.equal(a.net[0].weight, c.net[0].weight)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(mode="bogus"), "mode: expected one of"),
        (dict(depth=0), "depth"),
        (dict(method="nope"), "method"),
        (dict(method="dopri5", step_size=0.1), "step_size"),
        (dict(q_init=1e-5), "q_init"),
        (dict(relaxation=-1.0), "relaxation"),
        (dict(activation="gelu"), "activation"),
    ],
)
def test_bad_arguments_are_value_errors(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        CovarianceODE(3, 2, **kwargs)


def test_normalised_innovation_whitens() -> None:
    g = torch.Generator().manual_seed(9)
    A = torch.randn(3, 3, generator=g, dtype=torch.float64)
    S = A @ A.mT + torch.eye(3, dtype=torch.float64)
    y = torch.distributions.MultivariateNormal(torch.zeros(3, dtype=torch.float64), S).sample(
        (20000,)
    )
    e = normalised_innovation(y, S)
    torch.testing.assert_close(
        e.mT @ e / len(e), torch.eye(3, dtype=torch.float64), atol=0.05, rtol=0
    )
    nis = (y[:5] * torch.linalg.solve(S, y[:5].mT).mT).sum(-1)
    torch.testing.assert_close((e[:5] ** 2).sum(-1), nis)


# ------------------------------------------------------------------ long horizons
@pytest.mark.slow
@pytest.mark.parametrize("mode", ["autonomous", "innovation"])
def test_q_r_stay_spd_over_10000_steps_with_random_weights(mode: str) -> None:
    """Default settings (pure ODE, no relaxation), float64, random f_φ, Acrobot's dt = 0.2 s.

    θ drifts far (|θ| ~ 10³, Q entries ~ 10⁷ over 2000 s), yet every eigenvalue stays ≥ ε.
    """
    torch.manual_seed(10)
    ode = CovarianceODE(6, 4, mode=mode, zero_init=False, seed=10).double()
    eps = ode.min_eigenvalue
    with torch.no_grad():
        if mode == "autonomous":
            theta = ode.trajectory(10_000, 0.2)
        else:
            th, out = ode.theta0.expand(2, -1), []
            for _ in range(10_000):
                # Heavy-tailed innovations, as from a badly fitted filter.
                th = ode.advance(th, 0.2, c=3 * torch.randn(2, 4, dtype=torch.float64))
                out.append(th)
            theta = torch.stack(out)
        Q, R = ode.covariances(theta)
    assert torch.isfinite(theta).all() and torch.isfinite(Q).all() and torch.isfinite(R).all()
    assert float(theta.abs().max()) > 10  # the weights really were random: θ moved
    for C in (Q, R):
        asym, eig, fails = _spd_report(C)
        assert asym == 0.0 and fails == 0
        assert eig >= 0.99 * eps


@pytest.mark.slow
def test_relaxation_bounds_theta_so_float32_stays_spd() -> None:
    """float32 over 10,000 steps needs a bounded θ: κ > 0 keeps |θ - θ₀| ≤ sup|f| / κ."""
    ode = CovarianceODE(6, 4, zero_init=False, seed=11, relaxation=0.1)
    with torch.no_grad():
        theta = ode.trajectory(10_000, 0.2)
        Q, R = ode.covariances(theta)
    bound = float((theta - ode.theta0.detach()).abs().max())
    assert torch.isfinite(Q).all() and torch.isfinite(R).all()
    assert bound < 100.0
    for C in (Q, R):
        asym, _, fails = _spd_report(C)
        assert asym == 0.0 and fails == 0


def test_every_listed_method_runs_in_torchdiffeq() -> None:
    # METHODS is our copy of torchdiffeq's list (its own lives in a private module).
    from torchdiffeq import odeint

    from kalmanbc.dynamics.covariance_ode import FIXED_STEP_METHODS, METHODS

    y0 = torch.ones(1, dtype=torch.float64)
    t = torch.tensor([0.0, 0.1], dtype=torch.float64)
    for method in METHODS:
        options = {"step_size": 0.005} if method in FIXED_STEP_METHODS else None
        y = odeint(lambda _t, y: -y, y0, t, method=method, options=options)
        assert abs(float(y[-1, 0]) - math.exp(-0.1)) < 1e-3, method
    with pytest.raises(ValueError):
        odeint(lambda _t, y: -y, y0, t, method="not-a-method")


def test_one_ode_config_for_the_ode_and_the_dkf() -> None:
    from dataclasses import asdict, fields

    from kalmanbc.dynamics import ODEConfig
    from kalmanbc.policies import DKFPolicy, hyperparameters

    assert CovarianceODE(3, 2).config == ODEConfig()
    cfg = ODEConfig(depth=2, activation="relu", mode="innovation")
    assert CovarianceODE(3, 2, cfg).config == cfg
    assert CovarianceODE(3, 2, cfg, depth=3).config == ODEConfig(
        depth=3, activation="relu", mode="innovation"
    )
    # the DKF's ODE arguments are ODEConfig's fields with ODEConfig's defaults
    hp = hyperparameters("dkf")
    prefixed = {"hidden": "ode_hidden", "depth": "ode_depth", "activation": "ode_activation"}
    for f in fields(ODEConfig):
        assert hp[prefixed.get(f.name, f.name)] == f.default, f.name
    dkf = DKFPolicy(4, 2, dt=0.02, ode_depth=2, q_init=0.05)
    assert dkf.ode.config == ODEConfig(depth=2, q_init=0.05)
    assert {prefixed.get(k, k): v for k, v in asdict(dkf.ode.config).items()}.items() <= (
        dkf.config.items()
    )
    with pytest.raises(TypeError, match="unexpected keyword arguments"):
        DKFPolicy(4, 2, dt=0.02, hidden=3)
    with pytest.raises(ValueError, match="ODE settings: unknown"):
        CovarianceODE(3, 2, ode_hidden=3)


@pytest.mark.parametrize("method", ["euler", "rk4"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_direct_fixed_step_equals_odeint(method: str, dtype: torch.dtype) -> None:
    """advance() steps euler/rk4 itself: the same numbers as torchdiffeq's odeint, bit for bit,
    values and gradients (innovation mode, with a time input, so that every stage's t matters)."""
    ode = CovarianceODE(
        5, 3, mode="innovation", zero_init=False, seed=2, method=method, time_input=True
    ).to(dtype)
    theta = (ode.theta0 + 0.1 * torch.randn(4, ode.p, dtype=dtype)).detach().requires_grad_(True)
    c = torch.randn(4, 3, dtype=dtype)
    t = torch.tensor([0.0, 0.1, 0.7, 2.0], dtype=dtype)
    out = []
    for direct in (True, False):
        ode.fixed_step = direct
        y = ode.advance(theta, 0.05, c=c, t=t)
        grads = torch.autograd.grad(y.square().sum(), (theta, *ode.parameters()), allow_unused=True)
        out.append((y, grads))
    (y1, g1), (y2, g2) = out
    assert torch.equal(y1, y2)
    for a, b in zip(g1, g2, strict=True):
        assert (a is None and b is None) or torch.equal(a, b)


@pytest.mark.parametrize("method", ["euler", "rk4"])
def test_direct_trajectory_equals_odeint_and_extends_exactly(method: str) -> None:
    """The autonomous grid integrated step by step in one graph equals odeint over the grid (bit
    for bit; gradients to accumulation order), with a time input, and [0, K] then [K, K']
    equals [0, K']."""
    ode = CovarianceODE(4, 2, zero_init=False, seed=3, method=method, time_input=True).double()
    out = []
    for direct in (True, False):
        ode.fixed_step = direct
        theta = ode.trajectory(20, 0.05)
        grads = torch.autograd.grad(theta.square().sum(), list(ode.parameters()), allow_unused=True)
        out.append((theta, grads))
    assert torch.equal(out[0][0], out[1][0])
    for a, b in zip(out[0][1], out[1][1], strict=True):
        assert (a is None) == (b is None)
        if a is not None:
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    ode.fixed_step = True
    with torch.no_grad():
        whole = ode.trajectory(20, 0.05)
        head = ode.trajectory(8, 0.05)
        tail = ode.trajectory(13, 0.05, theta_start=head[-1], start_step=7)
    assert torch.equal(torch.cat([head, tail[1:]]), whole)
