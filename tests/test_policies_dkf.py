"""The DKF policy: the exact filter it runs, its ODE time, gradients, streaming cache, stability."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kalmanbc.dynamics import CovarianceODE
from kalmanbc.filters import reference
from kalmanbc.policies import DKFPolicy, dkf_regression_check, make_policy


def test_zeroed_field_dkf_equals_reference_and_filterpy() -> None:
    report = dkf_regression_check(n_cases=12, seed=1, max_length=40)
    assert report["passed"], report
    for key, value in report.items():
        if key.startswith("max_err_"):
            assert value <= 1e-10, (key, value)


def test_regression_check_detects_a_non_zero_field(monkeypatch) -> None:
    # Negative control: if the field is not zeroed, Q(t) ≠ Q(0) and the check must fail.
    monkeypatch.setattr(CovarianceODE, "zero_vector_field_", lambda self: self)
    report = dkf_regression_check(n_cases=12, seed=1, max_length=40)
    assert not report["passed"]
    assert report["max_err_P_reference"] > 1e-6


def _linear_and_nonlinear_dkf(
    filt: str, seed: int, control: bool, dynamics: str = "mlp"
) -> tuple[DKFPolicy, DKFPolicy]:
    """A random linear DKF (random F, H, B, x0, P0 and a non-zero covariance ODE, so Q(t), R(t)
    vary) and the same model with non-linear ``dynamics``: random hidden layers, last layer
    zeroed (the Neural ODE over the step by RK4 in two steps)."""
    kw = {"dt": 0.2, "latent_dim": 4, "window": 6, "control": control, "zero_init": False}
    kw["head_inputs"] = ["mean", "logvar", "prediction", "obs"]
    linear = DKFPolicy(3, 3, seed=seed, **kw).double()
    solver = {"dynamics_solver": "rk4", "dynamics_steps": 2} if dynamics == "ode" else {}
    nonlinear = DKFPolicy(3, 3, seed=seed, dynamics=dynamics, filter=filt, **kw, **solver)
    nonlinear = nonlinear.double()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        F = torch.randn(4, 4, generator=g, dtype=torch.float64)
        linear.F.copy_(0.9 * F / torch.linalg.eigvals(F).abs().max())
        linear.H.copy_(torch.randn(3, 4, generator=g, dtype=torch.float64))
        linear.x0.copy_(torch.randn(4, generator=g, dtype=torch.float64))
        linear.ode.theta0.copy_(0.5 * torch.randn(linear.ode.p, generator=g, dtype=torch.float64))
        if control:
            linear.B.copy_(torch.randn(4, 3, generator=g, dtype=torch.float64))
        for p in nonlinear.drift.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=torch.float64))
    nonlinear.load_state_dict({**nonlinear.state_dict(), **linear.state_dict()})
    nonlinear.drift.zero_last_layer_()
    return linear, nonlinear


@pytest.mark.parametrize("dynamics", ["mlp", "ode"])
@pytest.mark.parametrize("filt", ["ekf", "ukf"])
@pytest.mark.parametrize("control", [False, True])
def test_zeroed_drift_nonlinear_dkf_equals_the_linear_dkf(
    filt: str, control: bool, dynamics: str
) -> None:
    """The classical check, extended: with g_θ's last layer zeroed, the non-linear DKF (EKF and
    UKF) is the linear DKF to 1e-10 in float64 (and so, by the check above, the classical
    filter), in windows with padding, on whole episodes and streamed; with g_θ ≠ 0 it is not."""
    linear, nonlinear = _linear_and_nonlinear_dkf(filt, 5, control, dynamics)
    obs, mask, _ = _random_window(5, 6, 3, seed=2)
    g = torch.Generator().manual_seed(3)
    prev = torch.randint(-1, 3, (5, 6), generator=g)
    episodes = torch.randn(2, 9, 3, generator=g, dtype=torch.float64)
    prev_ep = torch.randint(0, 3, (2, 9), generator=g)

    def outputs(policy: DKFPolicy) -> list[torch.Tensor]:
        with torch.no_grad():
            window = policy.filter_window(obs, mask, prev)
            whole = policy.filter_sequence(episodes, prev_ep)
            policy.reset(2)
            streamed = [policy.step(episodes[:, t], prev_ep[:, t]) for t in range(9)]
            return [
                *window,
                policy(obs, mask, prev),
                whole.x,
                whole.P,
                whole.log_likelihoods,
                policy.forward_sequence(episodes, prev_ep)[0],
                torch.stack(streamed, 1),
            ]

    want = outputs(linear)
    for got, ref in zip(outputs(nonlinear), want, strict=True):
        assert got.shape == ref.shape
        assert float((got - ref).abs().max()) <= 1e-10 * max(1.0, float(ref.abs().max()))
    with torch.no_grad():
        nonlinear.drift.last.weight.normal_(generator=g)
    assert float((outputs(nonlinear)[0] - want[0]).abs().max()) > 1e-3


def _random_window(B: int, L: int, m: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    pads = torch.randint(0, L, (B,), generator=g)
    pads[0] = 0
    mask = torch.arange(L)[None] >= pads[:, None]
    obs = torch.where(mask[..., None], torch.randn(B, L, m, generator=g, dtype=torch.float64), 0)
    return obs, mask, pads


def test_autonomous_window_uses_q_r_at_the_real_step_times() -> None:
    """A live (random) field: step j of the real steps uses Q(j·dt), R(j·dt), whatever the
    padding; checked against the numpy reference filter with time-varying Q, R."""
    policy = make_policy("dkf", 3, 2, dt=0.2, latent_dim=4, zero_init=False, seed=2).double()
    with torch.no_grad():
        policy.ode.net[-1].weight.mul_(30.0)  # make Q(t) move visibly over the window
        obs, mask, pads = _random_window(4, 9, 3, seed=3)
        out = policy.filter_window(obs, mask)
        Q, R = (a.numpy() for a in policy.ode.covariances(policy.ode.trajectory(9, 0.2)))
        args = [a.detach().numpy() for a in (policy.F, policy.H, policy.x0, policy.P0())]
    assert np.abs(Q[-1] - Q[0]).max() > 1e-3  # the field is live
    for b in range(4):
        T = 9 - int(pads[b])
        ref = reference.kalman_filter(
            obs[b, int(pads[b]) :].numpy(), args[0], args[1], Q[:T], R[:T], args[2], args[3]
        )
        np.testing.assert_allclose(out.x[b, int(pads[b]) :].numpy(), ref.x, rtol=0, atol=1e-11)
        np.testing.assert_allclose(out.P[b, int(pads[b]) :].numpy(), ref.P, rtol=0, atol=1e-11)
        np.testing.assert_allclose(
            out.log_likelihoods[b, int(pads[b]) :].numpy(), ref.log_likelihoods, rtol=0, atol=1e-10
        )


def test_innovation_window_is_driven_by_the_previous_normalised_innovation() -> None:
    """The innovation mode against a numpy loop: reference predict/update, with θ advanced by
    the ODE from c = L_S⁻¹ y of the previous update (c is only used from the second step)."""
    policy = make_policy(
        "dkf", 3, 2, dt=0.2, latent_dim=4, mode="innovation", zero_init=False, seed=4
    ).double()
    with torch.no_grad():
        policy.ode.net[-1].weight.mul_(30.0)
        obs, mask, pads = _random_window(3, 7, 3, seed=5)
        out = policy.filter_window(obs, mask)
        F, H, x0, P0 = (a.detach().numpy() for a in (policy.F, policy.H, policy.x0, policy.P0()))
        for b in range(3):
            x, P = x0, P0
            theta = policy.ode.theta0.detach()
            c = None
            for k, i in enumerate(range(int(pads[b]), 7)):
                if k > 0:
                    theta = policy.ode.advance(theta, 0.2, c=c, t=(k - 1) * 0.2)
                Q, R = (a.numpy() for a in policy.ode.covariances(theta))
                x, P = reference.predict(x, P, F, Q)
                up = reference.update(x, P, obs[b, i].numpy(), H, R)
                x, P = up.x, up.P
                Lc = np.linalg.cholesky(up.S)
                c = torch.from_numpy(np.linalg.solve(Lc, up.y))
                np.testing.assert_allclose(out.x[b, i].numpy(), x, rtol=0, atol=1e-11)
                np.testing.assert_allclose(out.P[b, i].numpy(), P, rtol=0, atol=1e-11)
                np.testing.assert_allclose(
                    float(out.log_likelihoods[b, i]), up.log_likelihood, rtol=0, atol=1e-10
                )


@pytest.mark.parametrize("mode", ["autonomous", "innovation"])
def test_gradients_reach_every_parameter(mode: str) -> None:
    policy = make_policy(
        "dkf",
        4,
        3,
        dt=0.02,
        latent_dim=5,
        mode=mode,
        zero_init=False,
        control=True,
        head_inputs=["mean", "logvar", "prediction"],
        seed=6,
    )
    g = torch.Generator().manual_seed(7)
    obs = torch.randn(8, 6, 4, generator=g)
    mask = torch.ones(8, 6, dtype=torch.bool)
    mask[:3, :2] = False
    prev = torch.randint(-1, 3, (8, 6), generator=g)
    loss = torch.nn.functional.cross_entropy(
        policy(obs, mask, prev), torch.randint(0, 3, (8,), generator=g)
    )
    loss.backward()
    for name, p in policy.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert float(p.grad.abs().max()) > 0, name


def test_default_zero_init_still_trains_the_ode() -> None:
    policy = make_policy("dkf", 4, 2, dt=0.02, latent_dim=4, seed=8)
    obs = torch.randn(8, 5, 4)
    loss = policy(obs, torch.ones(8, 5, dtype=torch.bool)).logsumexp(-1).sum()
    loss.backward()
    assert float(policy.ode.net[-1].weight.grad.abs().max()) > 0  # the way out of zero
    assert float(policy.ode.theta0.grad.abs().max()) > 0


def test_covariance_cache_follows_weight_updates() -> None:
    """Without autograd the Q(t), R(t) grid is cached; an in-place weight update (an optimiser
    step) must invalidate it."""
    policy = make_policy("dkf", 4, 2, dt=0.02, latent_dim=4, zero_init=False, seed=9)
    obs = torch.randn(3, 6, 4)
    mask = torch.ones(3, 6, dtype=torch.bool)
    with torch.no_grad():
        before = policy(obs, mask)
        policy.ode.theta0.add_(0.5)
        policy.ode.net[-1].bias.add_(0.5)
        after = policy(obs, mask)
        clone = make_policy("dkf", 4, 2, dt=0.02, latent_dim=4, zero_init=False, seed=0)
        clone.load_state_dict(policy.state_dict())
        expected = clone(obs, mask)
    assert float((after - before).abs().max()) > 1e-3
    torch.testing.assert_close(after, expected, rtol=0, atol=0)
    with torch.enable_grad():  # with autograd the grid is recomputed, equal to the cached one
        torch.testing.assert_close(policy(obs, mask).detach(), expected, rtol=0, atol=1e-6)


def test_long_streaming_stays_finite_in_float32() -> None:
    """A 500-step episode (CartPole-v1's longest) at n=32: default initialisation is stable."""
    policy = make_policy("dkf", 4, 2, dt=0.02, latent_dim=32, seed=10)
    g = torch.Generator().manual_seed(10)
    with torch.inference_mode():
        policy.reset(8)
        for _ in range(500):
            logits = policy.step(torch.randn(8, 4, generator=g))
        P = policy._state["P"]
    assert torch.isfinite(logits).all()
    assert float(torch.linalg.eigvalsh(P[0].double()).min()) > 0


def test_dkf_specific_bad_arguments() -> None:
    with pytest.raises(ValueError, match="head_inputs: expected distinct names"):
        make_policy("dkf", 4, 2, dt=0.02, head_inputs=["mean", "mean"])
    with pytest.raises(ValueError, match="latent_dim: expected a positive int"):
        make_policy("dkf", 4, 2, dt=0.02, latent_dim=0)
    with pytest.raises(ValueError, match="mode: expected one of"):
        make_policy("dkf", 4, 2, dt=0.02, mode="adaptive")
    with pytest.raises(ValueError, match="dt: expected the environment's time step"):
        DKFPolicy(4, 2, dt=-0.1)


def _stream_with_restarts(
    policy: DKFPolicy, obs: torch.Tensor, prev: torch.Tensor, starts: list[int]
) -> list[torch.Tensor]:
    """The logits of every step of obs (B, T, d) streamed from a reset, environment i restarted
    (reset_where) at step starts[i] (0: never)."""
    B, T = obs.shape[:2]
    policy.reset(B)
    outs = []
    for t in range(T):
        done = torch.tensor([t == s and s > 0 for s in starts])
        if done.any():
            policy.reset_where(done)
        outs.append(policy.step(obs[:, t], prev[:, t]))
    return outs


def test_desynchronised_streams_read_the_gain_of_their_step_count() -> None:
    """After reset_where, autonomous streams at different steps take their covariance and gain
    from one cached pass by step count (extended past its first 64 steps): the logits equal
    each episode streamed alone, and the cache follows a change of the weights."""
    policy = make_policy(
        "dkf", 3, 2, dt=0.05, latent_dim=4, zero_init=False, control=True, seed=1,
        head_inputs=("mean", "logvar"),
    ).double()  # fmt: skip
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(4, 90, 3, generator=g, dtype=torch.float64)
    prev = torch.randint(-1, 2, (4, 90), generator=g)
    starts = [0, 10, 25, 40]  # env i restarts (a new episode from its data) at starts[i]
    with torch.no_grad():
        outs = _stream_with_restarts(policy, obs, prev, starts)
        assert policy._gain_cache is not None and policy._gain_cache["P"].shape[0] >= 80
        for i, s in enumerate(starts):
            policy.reset(1)
            for t in range(s, 90):
                ref = policy.step(obs[i : i + 1, t], prev[i : i + 1, t])
                torch.testing.assert_close(outs[t][i : i + 1], ref, rtol=1e-10, atol=1e-10)
        policy.reset(2)
        policy.step(obs[:2, 0], prev[:2, 0])
        policy.reset_where(torch.tensor([True, False]))
        before = policy.step(obs[:2, 1], prev[:2, 1])
        policy.H.add_(0.1)  # a weight changes: the cached pass must not be reused
        policy.reset(2)
        policy.step(obs[:2, 0], prev[:2, 0])
        policy.reset_where(torch.tensor([True, False]))
        after = policy.step(obs[:2, 1], prev[:2, 1])
        policy.reset(1)
        policy.step(obs[1:2, 0], prev[1:2, 0])
        ref = policy.step(obs[1:2, 1], prev[1:2, 1])
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after[1:2], ref, rtol=1e-10, atol=1e-10)


def test_window_memory_penalty_is_the_closed_loop_norm_and_trains_it_down() -> None:
    torch.manual_seed(0)
    p = DKFPolicy(2, 2, dt=0.1, latent_dim=4, window=5, memory_weight=0.5, seed=1)
    obs = torch.randn(8, 5, 2)
    mask = torch.ones(8, 5, dtype=torch.bool)
    p.eval()
    p(obs, mask)
    assert p.training_penalty() is None  # only a training forward with autograd has one
    p.train()
    p(obs, mask)
    penalty = p.training_penalty()
    assert penalty is not None and p.training_penalty() is None  # handed over once
    # by hand: the gain of step L - 1 from the (exact, separately computed) covariance pass
    with torch.no_grad():
        p.eval()
        _, K = p.gain_grid(5)
        A = (torch.eye(4) - K[4] @ p.H) @ p.F
        expected = 0.5 * torch.linalg.matrix_power(A, 5).square().sum()
    torch.testing.assert_close(penalty.detach(), expected, rtol=1e-5, atol=1e-7)
    # the penalty alone, minimised, lowers the memory (its gradient reaches F, H and the ODE)
    p.train()
    opt = torch.optim.Adam(p.parameters(), lr=0.05)
    first = float(penalty.detach())
    for _ in range(30):
        p(obs, mask)
        loss = p.training_penalty()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.5 * first
    with pytest.raises(ValueError, match="memory_weight"):
        DKFPolicy(2, 2, dt=0.1, memory_weight=-1.0)
    with pytest.raises(ValueError, match="memory_weight: needs mode='autonomous'"):
        DKFPolicy(2, 2, dt=0.1, memory_weight=0.1, mode="innovation")


def test_streams_on_the_grid_keep_step_counts_not_covariances() -> None:
    """Desynchronised autonomous streams keep their step counts, not a (B, n, n) P: the state
    has no P, and the covariance read from the grid by step count equals each episode's own,
    streamed alone."""
    policy = make_policy(
        "dkf", 3, 2, dt=0.05, latent_dim=4, zero_init=False, control=True, seed=2
    ).double()
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(3, 30, 3, generator=g, dtype=torch.float64)
    prev = torch.randint(-1, 2, (3, 30), generator=g)
    starts = [7, 12, 0]  # env i restarts at starts[i] (0: never)

    def alone(i: int) -> tuple[torch.Tensor, torch.Tensor]:
        policy.reset(1)
        for t in range(starts[i], 30):
            ref = policy.step(obs[i : i + 1, t], prev[i : i + 1, t])
        assert policy._state is not None
        return ref, policy._state_covariance(policy._state)[0]

    with torch.no_grad():
        out = _stream_with_restarts(policy, obs, prev, starts)
        assert policy._state is not None and "P" not in policy._state
        P = policy._state_covariance(policy._state)
        assert P.shape == (3, 4, 4)
        for i in range(3):
            ref, P_ref = alone(i)
            torch.testing.assert_close(out[-1][i : i + 1], ref, rtol=1e-10, atol=1e-10)
            torch.testing.assert_close(P[i], P_ref, rtol=1e-10, atol=1e-12)


def test_the_ode_config_given_whole_or_by_flat_names_builds_the_same_policy(tmp_path) -> None:
    from kalmanbc.dynamics import ODEConfig
    from kalmanbc.policies import load_policy
    from kalmanbc.policies.dkf_modes import AutonomousMode, InnovationMode

    cfg = ODEConfig(mode="innovation", hidden=8, depth=2, q_init=0.05)
    whole = DKFPolicy(3, 2, dt=0.02, latent_dim=4, ode=cfg)
    flat = make_policy("dkf", 3, 2, dt=0.02, latent_dim=4, mode="innovation", ode_hidden=8,
                       ode_depth=2, q_init=0.05)  # fmt: skip
    assert whole.ode.config == flat.ode.config == cfg and whole.config == flat.config
    assert isinstance(whole.ode_mode, InnovationMode)
    assert isinstance(DKFPolicy(3, 2, dt=0.02).ode_mode, AutonomousMode)
    # flat names apply over ``ode``; the stored config is flat, and loads
    over = DKFPolicy(3, 2, dt=0.02, latent_dim=4, ode=cfg, ode_depth=1)
    assert over.ode.config == ODEConfig(mode="innovation", hidden=8, depth=1, q_init=0.05)
    assert "ode" not in whole.config and whole.config["ode_hidden"] == 8
    whole.save(tmp_path / "p.pt")
    again = load_policy(tmp_path / "p.pt")
    assert again.config == whole.config and again.ode.config == cfg
    with pytest.raises(TypeError, match="ode: expected an ODEConfig"):
        DKFPolicy(3, 2, dt=0.02, ode={"mode": "innovation"})
