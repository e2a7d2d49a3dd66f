"""The non-linear DKF (dynamics='mlp' | 'ode', filter='ekf' | 'ukf'): streaming against windows,
files, gradients, bad arguments and the command line. Its equality with the linear DKF when the
drift is zero is in tests/test_policies_dkf.py, beside the linear DKF's classical check."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from kalmanbc.policies import DKFPolicy, load_policy, make_policy

FILTERS = ["ekf", "ukf"]
#: (filter, the dynamics' arguments): the drift as one Euler step, and as a Neural ODE over the step
VARIANTS = [
    *[(f, {"dynamics": "mlp"}) for f in FILTERS],
    *[(f, {"dynamics": "ode", "dynamics_solver": "rk4", "dynamics_steps": 2}) for f in FILTERS],
]
VARIANT_IDS = ["mlp-ekf", "mlp-ukf", "ode-ekf", "ode-ukf"]


def _policy(filt: str, seed: int = 0, **kw) -> DKFPolicy:
    """A float64 non-linear DKF whose drift is far from zero (its last layer drawn at random)."""
    kw = {"dt": 0.2, "latent_dim": 4, "window": 5, "control": True, "zero_init": False, **kw}
    kw.setdefault("dynamics", "mlp")
    policy = DKFPolicy(3, 2, seed=seed, filter=filt, **kw).double()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        policy.drift.last.weight.copy_(torch.randn(4, 32, generator=g, dtype=torch.float64))
        policy.drift.last.bias.copy_(torch.randn(4, generator=g, dtype=torch.float64))
    return policy


def _episodes(B: int, T: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(B, T, 3, generator=g, dtype=torch.float64)
    prev = torch.randint(0, 2, (B, T), generator=g)
    prev[:, 0] = -1
    return obs, prev


@pytest.mark.parametrize(("filt", "dyn"), VARIANTS, ids=VARIANT_IDS)
def test_streaming_equals_the_left_padded_windows(filt: str, dyn: dict) -> None:
    """Streaming the first k ≤ L steps gives forward's logits on the left-padded window, and
    forward_sequence equals the step loop (also after reset_where desynchronises streams)."""
    policy = _policy(filt, head_inputs=["mean", "logvar", "prediction", "obs"], **dyn)
    B, L = 3, policy.window
    obs, prev = _episodes(B, L, seed=1)
    with torch.no_grad():
        policy.reset(B)
        for k in range(1, L + 1):
            streamed = policy.step(obs[:, k - 1], prev[:, k - 1])
            window = torch.zeros(B, L, 3, dtype=torch.float64)
            window[:, L - k :] = obs[:, :k]
            pw = torch.full((B, L), -1)
            pw[:, L - k :] = prev[:, :k]
            mask = torch.arange(L).expand(B, L) >= L - k
            torch.testing.assert_close(streamed, policy(window, mask, pw), rtol=0, atol=1e-10)
        whole, state = policy.forward_sequence(obs, prev)
        policy.reset(B)
        loop = torch.stack([policy.step(obs[:, t], prev[:, t]) for t in range(L)], 1)
        torch.testing.assert_close(whole, loop, rtol=0, atol=1e-12)
        torch.testing.assert_close(state["P"], policy._state["P"], rtol=0, atol=1e-12)
        # Stream 0 restarted at step 2: it must then equal a fresh stream of its new episode,
        # while stream 1 goes on (Q(t_k), R(t_k) at each stream's own step count).
        policy.reset(2)
        out = []
        for t in range(L):
            if t == 2:
                policy.reset_where(torch.tensor([True, False]))
            out.append(policy.step(obs[:2, t], prev[:2, t]))
        policy.reset(1)
        fresh = [policy.step(obs[:1, t], prev[:1, t]) for t in range(2, L)]
    torch.testing.assert_close(torch.stack(out[2:])[:, 0], torch.cat(fresh), rtol=0, atol=1e-12)
    policy.reset(2)
    with torch.no_grad():
        ref = torch.stack([policy.step(obs[:2, t], prev[:2, t]) for t in range(L)])
    torch.testing.assert_close(torch.stack(out)[:, 1], ref[:, 1], rtol=0, atol=1e-12)


@pytest.mark.parametrize(("filt", "dyn"), VARIANTS, ids=VARIANT_IDS)
def test_save_load_round_trip(filt: str, dyn: dict, tmp_path) -> None:
    policy = _policy(filt, seed=2, dynamics_hidden=32, **dyn).float()  # files: float32 weights
    policy.save(tmp_path / "p.pt")
    loaded = load_policy(tmp_path / "p.pt")
    assert loaded.config["filter"] == filt
    assert all(loaded.config[k] == v for k, v in dyn.items())
    assert type(loaded) is DKFPolicy and type(loaded.drift) is type(policy.drift)
    obs, prev = _episodes(2, 5, seed=3)
    obs, mask = obs.float(), torch.ones(2, 5, dtype=torch.bool)
    with torch.no_grad():
        a, b = policy(obs, mask, prev), loaded(obs, mask, prev)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    # The linear DKF's file holds no drift, and its config the defaults.
    linear = DKFPolicy(3, 2, dt=0.2)
    assert linear.drift is None
    assert not any(k.startswith("drift") for k in linear.state_dict())
    assert (linear.config["dynamics"], linear.config["filter"]) == ("linear", "ekf")
    hp = DKFPolicy.hyperparameters()
    assert (hp["dynamics"], hp["filter"], hp["dynamics_hidden"]) == ("linear", "ekf", 32)
    assert (hp["dynamics_solver"], hp["dynamics_steps"]) == ("rk4", 1)


@pytest.mark.parametrize(("filt", "dyn"), VARIANTS, ids=VARIANT_IDS)
def test_gradient_reaches_the_drift_and_the_linear_part(filt: str, dyn: dict) -> None:
    """Windows and whole episodes (with the identification term): every parameter of g_θ, F, H
    and the ODE gets a finite gradient, non-zero for g_θ's. At initialisation (last layer zero)
    the last layer's gradient is non-zero, so training leaves the linear model."""
    policy = _policy(filt, nll_weight=1.0, **dyn)
    obs, prev = _episodes(3, 5, seed=4)
    mask = torch.ones(3, 5, dtype=torch.bool)
    mask[1, :2] = False
    logits, _, aux = policy.forward_sequence_aux(obs, prev)
    (policy(obs, mask, prev).square().sum() + logits.square().sum() + aux.sum()).backward()
    for name, p in policy.named_parameters():
        if name.startswith(("drift", "F", "H", "ode")):
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
        if name.startswith("drift"):
            assert float(p.grad.abs().max()) > 0, name
    fresh = DKFPolicy(3, 2, dt=0.2, latent_dim=4, window=5, filter=filt, **dyn)
    fresh(obs[:, :5].float(), mask, prev).square().sum().backward()
    assert float(fresh.drift.last.weight.grad.abs().max()) > 0


def test_closed_form_jacobian_equals_torch_func() -> None:
    """The EKF's ∂f/∂x = F + dt ∂g/∂x in closed form equals torch.func's forward mode."""
    from kalmanbc.filters.torchkf.nonlinear import value_and_jacobian
    from kalmanbc.policies.dkf_nonlinear import transition, transition_jacobian

    for control in (False, True):
        policy = _policy("ekf", control=control)
        x = torch.randn(3, 2, 4, dtype=torch.float64)
        u = torch.eye(2, dtype=torch.float64)[torch.tensor([[0, 1], [1, 1], [0, 0]])]
        u = u if control else None
        value, J = value_and_jacobian(lambda a, b=None, p=policy: transition(p, a, b), x, u)
        torch.testing.assert_close(value, transition(policy, x, u), rtol=0, atol=1e-13)
        torch.testing.assert_close(transition_jacobian(policy, x, u), J, rtol=0, atol=1e-13)


@pytest.mark.parametrize("solver", ["euler", "midpoint", "rk4"])
def test_the_ode_flow_jacobian_is_the_discrete_maps_exact_jacobian(solver: str) -> None:
    """dynamics='ode': ∂f/∂x from the variational equation stepped beside the state equals
    autograd's Jacobian of the solver's own map (not only of the exact flow) to 1e-13, with
    and without control; the increment is the flow minus x (not the Euler step dt·g)."""
    from kalmanbc.policies.dkf_nonlinear import LatentFlow, transition, transition_jacobian

    for control in (False, True):
        dyn = {"dynamics": "ode", "dynamics_solver": solver, "dynamics_steps": 3}
        policy = _policy("ekf", control=control, **dyn)
        assert isinstance(policy.drift, LatentFlow)
        x = torch.randn(4, 4, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
        u = torch.eye(2, dtype=torch.float64)[torch.tensor([0, 1, 1, 0])] if control else None
        J = transition_jacobian(policy, x, u)
        for i in range(4):
            ui = None if u is None else u[i]
            ref = torch.autograd.functional.jacobian(
                lambda a, p=policy, b=ui: transition(p, a, b), x[i]
            )
            torch.testing.assert_close(J[i], ref, rtol=0, atol=1e-13)
        euler = x @ policy.F.mT + policy.dt * policy.drift(x, u)
        if u is not None:
            euler = euler + u @ policy.B.mT
        assert float((transition(policy, x, u) - euler).detach().abs().max()) > 1e-3


def test_one_euler_step_of_the_ode_is_the_mlp_drift() -> None:
    """dynamics='ode' with one Euler step is dynamics='mlp' (x + dt·g − x = dt·g to rounding):
    the same seed gives the same weights, and the logits agree to 1e-12 in windows and streams,
    for both filters; with RK4 they do not."""
    obs, prev = _episodes(3, 5, seed=6)
    mask = torch.ones(3, 5, dtype=torch.bool)
    for filt in FILTERS:
        mlp = _policy(filt, seed=3)
        ode = _policy(filt, seed=3, dynamics="ode", dynamics_solver="euler", dynamics_steps=1)
        rk4 = _policy(filt, seed=3, dynamics="ode", dynamics_solver="rk4", dynamics_steps=1)
        pairs = zip(mlp.state_dict().values(), ode.state_dict().values(), strict=True)
        assert all(torch.equal(a, b) for a, b in pairs)
        with torch.no_grad():
            a, b = mlp(obs, mask, prev), ode(obs, mask, prev)
            torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
            torch.testing.assert_close(
                mlp.forward_sequence(obs, prev)[0], ode.forward_sequence(obs, prev)[0],
                rtol=0, atol=1e-12,
            )  # fmt: skip
            assert float((rk4(obs, mask, prev) - a).abs().max()) > 1e-6


def test_float32_ukf_and_ekf_stay_finite_over_long_streams() -> None:
    for filt in FILTERS:
        policy = DKFPolicy(3, 2, dt=0.2, latent_dim=8, dynamics="mlp", filter=filt, seed=1)
        obs = torch.randn(4, 150, 3)
        with torch.no_grad():
            logits, state = policy.forward_sequence(obs)
        assert torch.isfinite(logits).all(), filt
        assert float(torch.linalg.eigvalsh(state["P"].double()).min()) > 0, filt


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"filter": "foo", "dynamics": "mlp"}, "filter: expected one of ('ekf', 'ukf'), got 'foo'"),
        ({"dynamics": "foo"}, "dynamics: expected one of ('linear', 'mlp', 'ode'), got 'foo'"),
        ({"dynamics": "mlp", "dynamics_hidden": 0}, "dynamics_hidden: expected a positive int"),
        (
            {"dynamics": "ode", "dynamics_solver": "dopri5"},
            "dynamics_solver: expected one of ('euler', 'midpoint', 'rk4'), got 'dopri5'",
        ),
        ({"dynamics": "ode", "dynamics_steps": 0}, "dynamics_steps: expected a positive int"),
        ({"dynamics": "ode", "dynamics_steps": 1.5}, "dynamics_steps: expected a positive int"),
        ({"filter": "ukf"}, "filter: applies with dynamics='mlp' or 'ode'"),
        ({"dynamics": "ode", "mode": "innovation"}, "dynamics: 'ode' needs mode='autonomous'"),
        ({"dynamics": "mlp", "mode": "innovation"}, "dynamics: 'mlp' needs mode='autonomous'"),
        ({"dynamics": "mlp", "memory_weight": 0.1}, "memory_weight: needs dynamics='linear'"),
    ],
)
def test_bad_nonlinear_arguments_name_the_argument(kwargs, message) -> None:
    with pytest.raises(ValueError, match=r"^[^\n]*$") as info:
        make_policy("dkf", 3, 2, dt=0.2, **kwargs)
    assert str(info.value).startswith(message), str(info.value)


def test_the_linear_nis_monitor_and_filter_trace_refuse_the_nonlinear_dkf(tmp_path) -> None:
    from kalmanbc.data import load_dataset
    from kalmanbc.evaluation.filter_diagnostics import dkf_filter_trace
    from kalmanbc.evaluation.monitor import dkf_nis

    ds = load_dataset(_tiny_dataset(tmp_path / "d.npz"))
    policy = DKFPolicy(3, 2, dt=0.02, latent_dim=2, window=3, dynamics="mlp")
    with pytest.raises(ValueError, match="policy: expected a DKF with linear dynamics"):
        dkf_nis(policy, ds)
    with pytest.raises(ValueError, match="policy: expected a DKF with linear dynamics"):
        dkf_filter_trace(policy, ds.obs[:5])
    assert np.isfinite(dkf_nis(DKFPolicy(3, 2, dt=0.02, latent_dim=2, window=3), ds)).all()


def _tiny_dataset(path):
    from kalmanbc.data import Dataset, save_dataset

    rng = np.random.default_rng(0)
    lengths = rng.integers(8, 14, size=6)
    obs = rng.normal(size=(int(lengths.sum()), 3)).astype(np.float32)
    episode = np.repeat(np.arange(6), lengths)
    last = np.r_[episode[1:] != episode[:-1], True]
    ds = Dataset(
        obs=obs,
        action=(obs[:, 0] > 0).astype(np.int64),
        reward=np.ones(len(obs), np.float32),
        next_obs=np.roll(obs, -1, axis=0),
        terminated=last,
        truncated=np.zeros(len(obs), bool),
        episode=episode,
        metadata={"env_id": "Synthetic-v0", "dt": 0.02, "seed": 0},
    )
    save_dataset(ds, path)
    return path


def test_cli_trains_the_nonlinear_dkf_and_rejects_a_bad_filter(tmp_path, capsys) -> None:
    from kalmanbc.cli import main

    data = _tiny_dataset(tmp_path / "d.npz")
    base = ["train", str(data), "--policy", "dkf", "--hidden", "3", "--seq-len", "3"]
    base += ["--epochs", "1", "--quiet", "--policy-arg", "dynamics=mlp"]
    run = tmp_path / "run"
    assert main([*base, "--policy-arg", "filter=ukf", "--out", str(run)]) == 0
    args = json.loads((run / "config.json").read_text())["data"]["policy_args"]
    assert (args["dynamics"], args["filter"]) == ("mlp", "ukf")
    best = load_policy(run / "best.pt")
    assert best.drift is not None and best.filter == "ukf"
    ode = [*base[:-1], "dynamics=ode", "--policy-arg", "dynamics_steps=2"]
    ode += ["--policy-arg", "dynamics_solver=midpoint"]
    assert main([*ode, "--out", str(tmp_path / "o")]) == 0
    best = load_policy(tmp_path / "o" / "best.pt")
    assert (best.drift.solver, best.drift.steps, best.filter) == ("midpoint", 2, "ekf")
    capsys.readouterr()
    assert main([*base, "--policy-arg", "filter=foo", "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "filter: expected one of ('ekf', 'ukf'), got 'foo'" in err[0]
