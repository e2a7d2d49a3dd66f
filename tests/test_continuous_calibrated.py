"""Continuous calibrators in use: chosen at the end of training on the validation episodes
(whole-episode folds) and written beside the policy; deployment draws, acts and gives intervals
through them (the policy's median action by default; the isotonic map's median on request)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from kalmanbc.calibration.continuous import (
    GaussianIdentityCalibrator,
    PITIsotonicCalibrator,
    VarianceCalibrator,
    load_continuous_calibrator,
    squash,
    unsquash,
)
from kalmanbc.data import WindowDataset, split_episodes
from kalmanbc.data.dataset import synthetic_dataset
from kalmanbc.policies import make_policy
from kalmanbc.policies.deployment import DeployedPolicy, VecDeployedPolicy
from kalmanbc.training.run import calibrate_continuous

BOX = {"kind": "box", "shape": [2], "low": [-2.0, 0.0], "high": [2.0, 1.0]}
LOW, HIGH = np.array(BOX["low"]), np.array(BOX["high"])


def _policy() -> torch.nn.Module:
    return make_policy("ff", 3, 2, action_space=BOX, seed=4).double().eval()


def _head(policy: torch.nn.Module, obs: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    with torch.no_grad():
        mu, log_std = policy.gaussian.split(policy(obs[:, None], torch.ones(len(obs), 1).bool()))
    return mu.numpy(), log_std.exp().numpy()


def _run(policy: torch.nn.Module, obs: torch.Tensor, **kw: object) -> torch.Tensor:
    r = DeployedPolicy(policy, **kw)  # type: ignore[arg-type]
    r.reset(len(obs))
    return r.act(obs)


def test_a_variance_calibrator_scales_the_draws_and_keeps_the_median() -> None:
    policy, obs = _policy(), torch.randn(6, 3, dtype=torch.float64)
    cal = VarianceCalibrator([2.5, 0.4])
    mean_raw = _run(policy, obs)
    torch.testing.assert_close(_run(policy, obs, calibrator=cal), mean_raw, rtol=0, atol=0)
    raw = _run(policy, obs, sample=True, seed=7).numpy()
    scaled = _run(policy, obs, sample=True, seed=7, calibrator=cal).numpy()
    mu, _ = _head(policy, obs)
    # The same standard normal draws ε, spread by s: u - mu = s σ ε.
    u_raw, u_cal = unsquash(raw, LOW, HIGH)[0], unsquash(scaled, LOW, HIGH)[0]
    np.testing.assert_allclose(u_cal - mu, (u_raw - mu) * np.array([2.5, 0.4]), atol=1e-6)


def test_the_isotonic_map_deploys_its_median_and_draws_its_quantiles() -> None:
    policy, obs = _policy(), torch.randn(5, 3, dtype=torch.float64)
    rng = np.random.default_rng(0)
    n = 2000
    m, s = rng.normal(size=(n, 2)), np.exp(rng.normal(size=(n, 2)) * 0.3)
    z = rng.standard_t(3, size=(n, 2)) + 0.4  # heavy-tailed and shifted residuals
    acts = squash(m + s * z, LOW, HIGH)
    cal = PITIsotonicCalibrator.fit(m, s, acts, LOW, HIGH)
    mu, sigma = _head(policy, obs)
    # By default the policy's own median; its calibrated median on request.
    raw = _run(policy, obs).numpy()
    np.testing.assert_array_equal(_run(policy, obs, calibrator=cal).numpy(), raw)
    median = _run(policy, obs, calibrator=cal, calibrated_median=True).numpy()
    np.testing.assert_allclose(median, cal.quantile(mu, sigma, 0.5, LOW, HIGH), atol=1e-12)
    assert not np.allclose(median, raw)  # the shift moved the median
    draw = _run(policy, obs, sample=True, seed=3, calibrator=cal).numpy()
    eps = torch.stack([torch.randn(2, generator=torch.Generator().manual_seed(3))])  # row 0
    p = torch.special.ndtr(eps.double()).numpy()
    np.testing.assert_allclose(draw[:1], cal.quantile(mu[:1], sigma[:1], p, LOW, HIGH), atol=1e-12)
    r = DeployedPolicy(policy, calibrator=cal, calibrated_median=True)
    assert r.describe()["action"] == "median of the calibrated distribution"
    assert DeployedPolicy(policy, calibrator=cal).describe()["action"] == "mean"


def test_intervals_come_from_the_calibrated_distribution() -> None:
    policy, obs = _policy(), torch.randn(4, 3, dtype=torch.float64)
    mu, sigma = _head(policy, obs)
    for cal in (None, VarianceCalibrator([3.0, 0.5])):
        r = DeployedPolicy(policy, calibrator=cal)
        r.reset(4)
        action, lower, upper = r.act_with_interval(obs, 0.9)
        want = (cal or GaussianIdentityCalibrator(2)).interval(mu, sigma, 0.9, LOW, HIGH)
        np.testing.assert_allclose(lower.numpy(), want[0], atol=1e-12)
        np.testing.assert_allclose(upper.numpy(), want[1], atol=1e-12)
        assert bool(((lower <= action) & (action <= upper)).all())
    wide = DeployedPolicy(policy, calibrator=VarianceCalibrator([3.0, 3.0]))
    wide.reset(4)
    narrow = DeployedPolicy(policy)
    narrow.reset(4)
    w = wide.act_with_interval(obs, 0.5)
    n_ = narrow.act_with_interval(obs, 0.5)
    assert bool(((w[2] - w[1]) > (n_[2] - n_[1])).all())


def test_continuous_calibrators_refuse_what_they_do_not_fit() -> None:
    discrete = make_policy("ff", 3, 2, seed=0)
    with pytest.raises(ValueError, match="continuous calibrator needs a continuous policy"):
        DeployedPolicy(discrete, calibrator=VarianceCalibrator([1.0]))
    with pytest.raises(ValueError, match="expected 2 action dimensions"):
        DeployedPolicy(_policy(), calibrator=VarianceCalibrator([1.0]))
    with pytest.raises(ValueError, match="intervals are for continuous policies"):
        r = DeployedPolicy(discrete)
        r.reset(1)
        r.act_with_interval(torch.zeros(1, 3))
    adapter = VecDeployedPolicy(_policy(), 2, calibrator=VarianceCalibrator([2.0, 2.0]))
    assert adapter.runner.describe()["calibrator"] == "σ × 2.000, 2.000"


def test_training_calibration_holds_whole_episodes_out(tmp_path: Path) -> None:
    ds = synthetic_dataset([25] * 8, obs_dim=3, action_dim=2, seed=2)
    ds.obs[:, 0] = 0.0
    policy = make_policy("ff", 3, 2, action_space=ds.action_space, seed=1)
    _, va = split_episodes(ds, 0.5, seed=0)
    sel = calibrate_continuous(
        policy, WindowDataset(ds, 1, episodes=va), ds, va, tmp_path / "c.json"
    )
    assert sel.n == 100 and sel.n_folds == 3 and sel.criterion == "cv_nll"
    assert load_continuous_calibrator(tmp_path / "c.json") == sel.calibrator
    with pytest.raises(ValueError, match="one decision per validation step"):
        calibrate_continuous(policy, WindowDataset(ds, 1, episodes=va[:2]), ds, va, tmp_path / "d")
