"""Continuous actions in the policies: the squashed-Gaussian head of FF, LSTM and DKF, its
NLL, deployment (mean or seeded sample), files, streaming, training by NLL, and the classical
check (the DKF's linear Gaussian head on the classical filter's state)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from kalmanbc.data.dataset import synthetic_dataset
from kalmanbc.policies import load_policy, make_policy
from kalmanbc.policies.deployment import DeployedPolicy
from kalmanbc.policies.gaussian import EPS, LOG_STD_MAX, LOG_STD_MIN, SquashedGaussian

BOX = {"kind": "box", "shape": [2], "low": [-2.0, 0.0], "high": [2.0, 1.0]}
ARGS = {"ff": {}, "lstm": {"window": 4}, "dkf": {"dt": 0.05, "window": 4, "latent_dim": 3}}


def _numpy_log_prob(out: np.ndarray, a: np.ndarray, low: np.ndarray, high: np.ndarray) -> float:
    """log p(a) of the squashed Gaussian, written out in float64 numpy (one decision)."""
    k = a.size
    mu, log_std = out[:k], np.clip(out[k:], LOG_STD_MIN, LOG_STD_MAX)
    h = (high - low) / 2
    # The clip is on v = (a - low) / (high - low) = (y + 1) / 2 (the calibration's BOUND_EPS).
    y = 2 * np.clip((a - low) / (high - low), EPS, 1 - EPS) - 1
    u = np.arctanh(y)
    sigma = np.exp(log_std)
    log_n = -0.5 * ((u - mu) / sigma) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    return float(np.sum(log_n - np.log(h) - np.log(1 - y**2)))


def test_the_squashed_gaussian_density_and_actions() -> None:
    g = SquashedGaussian(BOX)
    rng = np.random.default_rng(0)
    out = rng.normal(size=(5, 4)) * 2
    out[0, 2] = 9.0  # a log-std beyond the clamp
    a = np.stack([rng.uniform(BOX["low"], BOX["high"]) for _ in range(5)])
    a[1] = BOX["high"]  # a saturated expert action stays finite
    got = g.log_prob(torch.from_numpy(out), torch.from_numpy(a)).numpy()
    low, high = np.array(BOX["low"]), np.array(BOX["high"])
    want = [_numpy_log_prob(out[i], a[i], low, high) for i in range(5)]
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert np.all(np.isfinite(got))
    mean = g.mean_action(torch.from_numpy(out)).numpy()
    np.testing.assert_allclose(mean, (high + low) / 2 + (high - low) / 2 * np.tanh(out[:, :2]))
    draws = g.sample(torch.from_numpy(out).expand(2000, 5, 4), torch.Generator().manual_seed(1))
    assert bool(((draws >= torch.tensor(low)) & (draws <= torch.tensor(high))).all())
    # The density integrates to one over the box (one dimension, a fine grid).
    g1 = SquashedGaussian({"kind": "box", "shape": [1], "low": [-2.0], "high": [2.0]})
    xs = torch.linspace(-2 + 1e-9, 2 - 1e-9, 200_001, dtype=torch.float64)[:, None]
    dens = g1.log_prob(torch.tensor([[0.3, -0.7]], dtype=torch.float64).expand(len(xs), 2), xs)
    assert float(torch.trapezoid(dens.exp(), xs[:, 0])) == pytest.approx(1.0, abs=1e-4)


@pytest.mark.parametrize("kind", ["ff", "lstm", "dkf"])
def test_gaussian_policies_save_load_stream_and_window(kind: str, tmp_path: Path) -> None:
    policy = make_policy(kind, 3, 2, action_space=BOX, seed=2, **ARGS[kind])
    assert policy.continuous and policy.out_dim == 4 and policy.config["action_space"] == BOX
    obs = torch.randn(3, 4, 3, generator=torch.Generator().manual_seed(0))
    mask = torch.ones(3, 4, dtype=torch.bool)
    mask[0, :2] = False
    obs = obs * mask[..., None]
    out = policy(obs, mask)
    assert out.shape == (3, 4)
    path = tmp_path / "p.pt"
    policy.save(path)
    back = load_policy(path)
    assert back.continuous and back.config == policy.config
    torch.testing.assert_close(back(obs, mask), out)
    # Streaming the first k <= L steps equals the window of those steps (row 0: 2 real steps).
    policy.eval()
    policy.reset(1)
    for j in range(2, 4):
        streamed = policy.step(obs[:1, j])
    torch.testing.assert_close(streamed, policy(obs[:1], mask[:1]), atol=1e-5, rtol=1e-5)
    action = policy.actions(out)
    low, high = torch.tensor(BOX["low"]), torch.tensor(BOX["high"])
    assert action.shape == (3, 2) and bool(((action >= low) & (action <= high)).all())


def test_deployment_takes_the_mean_or_a_seeded_sample() -> None:
    policy = make_policy("lstm", 3, 2, action_space=BOX, window=4, seed=0).eval()
    obs = torch.randn(4, 3, generator=torch.Generator().manual_seed(3))

    def run(**kw: object) -> torch.Tensor:
        runner = DeployedPolicy(policy, **kw)  # type: ignore[arg-type]
        runner.reset(4)
        return torch.stack([runner.act(obs) for _ in range(3)])

    mean = run()
    out = policy(obs[:, None], torch.ones(4, 1, dtype=torch.bool))
    torch.testing.assert_close(mean[0], policy.actions(out))
    a, b, c = run(sample=True, seed=5), run(sample=True, seed=5), run(sample=True, seed=6)
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c) and not torch.allclose(a, mean)
    runner = DeployedPolicy(policy)
    runner.reset(4)
    with pytest.raises(ValueError, match="probabilities: a continuous policy has a density"):
        runner.act_with_confidence(obs)
    with pytest.raises(ValueError, match="sample: drawing actions is for continuous"):
        DeployedPolicy(make_policy("ff", 3, 2), sample=True)


def test_a_discrete_policy_is_built_as_before() -> None:
    p = make_policy("dkf", 3, 2, dt=0.05, latent_dim=3, seed=1)
    assert not p.continuous and p.out_dim == 2 and "action_space" not in p.config
    assert "action_space" not in type(p).hyperparameters()
    with pytest.raises(ValueError, match="control: the control input"):
        make_policy("dkf", 3, 2, action_space=BOX, dt=0.05, control=True)
    with pytest.raises(ValueError, match="n_actions: with a Box action space it is the action"):
        make_policy("ff", 3, 3, action_space=BOX)


@pytest.mark.parametrize("unit", ["window", "episode"])
def test_training_picks_the_gaussian_head_and_lowers_the_nll(tmp_path: Path, unit: str) -> None:
    from kalmanbc.training import TrainConfig, train_bc

    ds = synthetic_dataset([40] * 6, obs_dim=2, action_dim=1, seed=0)
    # The expert's action: a squashed linear function of the observation (learnable).
    ds.obs[:, 0] = 0.0  # the synthetic step counter (up to 5040) is no input to learn from
    ds.action[:] = (2.0 * np.tanh(0.8 * ds.obs[:, 1:2])).astype(np.float32)
    ds.save(tmp_path / "c.npz")
    cfg = TrainConfig(epochs=3, batch_size=32, lr=1e-2, unit=unit)
    res = train_bc(tmp_path / "c.npz", "ff", tmp_path / f"run_{unit}", cfg, progress=False)
    losses = [h["val_loss"] for h in res.history]
    assert "val_accuracy" not in res.history[0] and losses[-1] < losses[0]
    assert res.best["val_mse"] < 0.5
    policy = load_policy(tmp_path / f"run_{unit}" / "best.pt")
    assert policy.continuous and policy.config["action_space"]["shape"] == [1]


def test_classical_check_the_linear_gaussian_head_on_the_classical_filter() -> None:
    """With the head's hidden layer removed (``head_hidden=0``) and the ODE field zeroed, the
    DKF's Gaussian head is a linear-Gaussian regression on the classical filter's state:
    ``[mu | s] = W x_L + b``, the action ``c + h tanh(mu)``; to 1e-10 in float64 against
    :func:`kalmanbc.filters.reference.kalman_filter`."""
    from kalmanbc.policies import dkf_gaussian_head_check

    res = dkf_gaussian_head_check(n_cases=8, seed=1, max_length=24)
    assert res["passed"], res
    assert 0.0 <= res["max_err_head"] <= 1e-10 and res["max_err_action"] <= 1e-10


class _CrashAfter(torch.utils.data.Dataset):
    """Windows that raise after ``n_items`` fetched ones: a crash inside an epoch."""

    class Crash(Exception):
        pass

    def __init__(self, inner: torch.utils.data.Dataset, n_items: int) -> None:
        self.inner, self.left = inner, n_items

    def __len__(self) -> int:
        return len(self.inner)  # type: ignore[arg-type]

    def __getitem__(self, i: int) -> tuple[torch.Tensor, ...]:
        self.left -= 1
        if self.left < 0:
            raise _CrashAfter.Crash
        return self.inner[i]


def test_a_continuous_run_resumes_after_a_crash_to_the_same_weights(tmp_path: Path) -> None:
    from kalmanbc.data import WindowDataset, split_episodes
    from kalmanbc.training import TrainConfig, fit

    torch.set_num_threads(1)
    ds = synthetic_dataset([30] * 6, obs_dim=3, action_dim=2, seed=1)
    ds.obs[:, 0] = 0.0
    tr_eps, va_eps = split_episodes(ds, 0.25, seed=0)
    tr, va = WindowDataset(ds, 4, episodes=tr_eps), WindowDataset(ds, 4, episodes=va_eps)
    cfg = TrainConfig(lr=1e-2, batch_size=32, epochs=2, patience=None, checkpoint_every=2)
    box = ds.action_space

    def policy() -> torch.nn.Module:
        return make_policy("lstm", 3, 2, action_space=box, hidden=8, window=4)

    ref = policy()
    ref_res = fit(ref, tr, va, cfg, tmp_path / "ref", progress=False)
    with pytest.raises(_CrashAfter.Crash):
        fit(policy(), _CrashAfter(tr, len(tr) + 3 * 32 + 5), va, cfg, tmp_path / "run",
            progress=False)  # fmt: skip
    resumed = policy()
    with torch.no_grad():  # other weights: everything must come from the checkpoint
        for p in resumed.parameters():
            p.add_(1.0)
    res = fit(resumed, tr, va, cfg, tmp_path / "run", resume=True, progress=False)
    for k, v in ref.state_dict().items():
        assert torch.equal(resumed.state_dict()[k], v), k
    strip = [{k: v for k, v in r.items() if not k.endswith("wall_s")} for r in res.history]
    assert strip == [{k: v for k, v in r.items() if not k.endswith("wall_s")}
                     for r in ref_res.history]  # fmt: skip
