"""Tests of the linear probe and the DKF's filter diagnostics on synthetic data."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kalmanbc.evaluation.filter_diagnostics import (
    FilterTrace,
    dkf_filter_trace,
    plot_filter_diagnostics,
)
from kalmanbc.evaluation.probes import fit_linear_probe
from kalmanbc.policies import DKFPolicy


def _latent(seed: int, n_episodes: int = 40, steps: int = 25, k: int = 6):
    rng = np.random.default_rng(seed)
    h = rng.normal(size=(n_episodes * steps, k)) * rng.uniform(0.1, 10.0, size=k)
    ep = np.repeat(np.arange(100, 100 + n_episodes), steps)
    return rng, h, ep


# --------------------------------------------------------------------------- probe
def test_probe_recovers_a_linear_map_and_finds_nothing_in_noise() -> None:
    rng, h, ep = _latent(0)
    M = rng.normal(size=(6, 2))
    linear = h @ M + np.array([3.0, -1.0]) + 1e-3 * rng.normal(size=(len(h), 2))
    noise = rng.normal(size=(len(h), 1))
    res = fit_linear_probe(h, np.hstack([linear, noise]), ep, names=["a", "b", "noise"])
    assert res.r2[0] > 0.9999 and res.r2[1] > 0.9999
    # Out of sample, pure noise has R² ≈ 0 (slightly negative: k / n ≈ 6 / 500 of overfit).
    assert -0.05 < res.r2[2] < 0.02
    np.testing.assert_allclose(res.predict(h)[:, :2], linear, atol=0.02)
    d = res.to_dict()
    assert set(d["r2"]) == {"a", "b", "noise"}
    assert (d["fit_episodes"], d["score_episodes"], d["n_fit"], d["n_score"]) == (20, 20, 500, 500)


def test_probe_is_linear_only() -> None:
    _rng, h, ep = _latent(1)
    res = fit_linear_probe(h, (h[:, :1] / h[:, :1].std()) ** 2, ep)  # symmetric: no linear part
    assert abs(res.r2[0]) < 0.05


def test_probe_splits_by_episode_with_a_seed() -> None:
    _rng, h, ep = _latent(2, n_episodes=7)
    s = h[:, :2]
    a = fit_linear_probe(h, s, ep, seed=0)
    assert len(a.fit_episodes) == 4 and len(a.score_episodes) == 3
    assert not set(a.fit_episodes) & set(a.score_episodes)
    assert sorted(a.fit_episodes + a.score_episodes) == list(range(100, 107))
    assert fit_linear_probe(h, s, ep, seed=0).fit_episodes == a.fit_episodes
    assert any(fit_linear_probe(h, s, ep, seed=k).fit_episodes != a.fit_episodes for k in (1, 2))


def test_probe_handles_constant_and_collinear_latent_units() -> None:
    _rng, h, ep = _latent(3)
    h = np.hstack([h, np.ones((len(h), 1)), h[:, :1] * 2.0])  # a constant and a duplicate unit
    res = fit_linear_probe(h, h[:, :1] + h[:, 1:2], ep)
    assert res.r2[0] > 0.9999
    res = fit_linear_probe(h, np.ones((len(h), 1)), ep)  # a constant state: R² undefined
    assert np.isnan(res.r2[0]) and res.to_dict()["r2"]["s0"] is None


def test_probe_argument_errors() -> None:
    _rng, h, ep = _latent(4)
    with pytest.raises(ValueError, match=r"latent: expected shape \(N, k\)"):
        fit_linear_probe(h[:, 0], h, ep)
    with pytest.raises(ValueError, match="state: expected 1000 rows to match latent"):
        fit_linear_probe(h, h[:10], ep)
    with pytest.raises(ValueError, match=r"episodes: expected shape \(1000,\)"):
        fit_linear_probe(h, h, ep[:5])
    with pytest.raises(ValueError, match="episodes: expected at least 2 distinct episodes"):
        fit_linear_probe(h, h, np.zeros(len(h)))
    with pytest.raises(ValueError, match="state: expected finite values"):
        fit_linear_probe(h, np.full_like(h, np.nan), ep)
    with pytest.raises(ValueError, match="ridge: expected a finite number > 0, got 0"):
        fit_linear_probe(h, h, ep, ridge=0)
    with pytest.raises(ValueError, match="names: expected 6 names"):
        fit_linear_probe(h, h, ep, names=["x"])


# --------------------------------------------------------------------------- filter trace
def _dkf(control: bool) -> DKFPolicy:
    return DKFPolicy(3, 2, dt=0.02, latent_dim=4, window=12, control=control, seed=3)


def test_trace_is_the_policy_filter() -> None:
    policy = _dkf(control=True)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(12, 3))
    prev = np.r_[-1, rng.integers(0, 2, size=11)]
    tr = dkf_filter_trace(policy, obs, prev)
    assert next(policy.parameters()).dtype == torch.float32  # the caller's policy is untouched
    with torch.no_grad():
        win = policy.double().filter_window(
            torch.tensor(obs)[None], torch.ones(1, 12, dtype=torch.bool), torch.tensor(prev)[None]
        )
    np.testing.assert_allclose(tr.x, win.x[0].numpy(), atol=1e-10)
    np.testing.assert_allclose(tr.P, win.P[0].numpy(), atol=1e-10)
    # S_k = H P⁻_k Hᵀ + R_k is the covariance of the log-likelihood's Gaussian: check through it.
    S, y = torch.tensor(tr.S), torch.tensor(tr.y)
    ll = torch.distributions.MultivariateNormal(torch.zeros(3, dtype=S.dtype), S).log_prob(y)
    np.testing.assert_allclose(ll.numpy(), win.log_likelihoods[0].numpy(), atol=1e-10)


@pytest.mark.slow
def test_trace_nis_is_one_on_data_from_the_model() -> None:
    policy = _dkf(control=False)
    tr0 = dkf_filter_trace(policy, np.zeros((1, 3)))
    F, H = policy.F.detach().double().numpy(), policy.H.detach().double().numpy()
    Q, R = tr0.Q[0], tr0.R[0]  # the zero-initialised vector field: Q(t) = Q(0), R(t) = R(0)
    P0 = policy.P0().detach().double().numpy()
    rng = np.random.default_rng(1)
    T = 3000
    x = rng.multivariate_normal(policy.x0.detach().double().numpy(), P0)
    zs = np.empty((T, 3))
    for k in range(T):
        x = F @ x + rng.multivariate_normal(np.zeros(4), Q)
        zs[k] = H @ x + rng.multivariate_normal(np.zeros(3), R)
    tr = dkf_filter_trace(policy, zs)
    s = tr.summary()
    assert s["mean_nis_per_dim"] == pytest.approx(1.0, abs=0.06)
    np.testing.assert_allclose(s["innovation_ratio"], 1.0, atol=0.1)
    # Scaling the data by 3 makes the innovations 9 times what the filter predicts (roughly).
    assert dkf_filter_trace(policy, 3 * zs).summary()["mean_nis_per_dim"] > 5


def test_trace_plot_and_errors(tmp_path) -> None:
    policy = _dkf(control=True)
    obs = np.random.default_rng(2).normal(size=(30, 3))
    tr = dkf_filter_trace(policy, obs, np.r_[-1, np.zeros(29, dtype=np.int64)])
    assert isinstance(tr, FilterTrace) and tr.T == 30
    png = plot_filter_diagnostics(tmp_path / "f.png", tr, names=["x", "th", "c"], title="t")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="prev_action: expected"):
        dkf_filter_trace(policy, obs)
    with pytest.raises(ValueError, match=r"obs: expected shape \(T, 3\)"):
        dkf_filter_trace(policy, obs[:, :2])
    with pytest.raises(ValueError, match="policy: expected a DKFPolicy"):
        dkf_filter_trace(object(), obs)
    with pytest.raises(ValueError, match="names: expected 3 names"):
        plot_filter_diagnostics(tmp_path / "g.png", tr, names=["x"])


def test_dataset_traces_follow_each_episode_from_its_start(tmp_path) -> None:
    from kalmanbc.data.dataset import synthetic_dataset
    from kalmanbc.evaluation.filter_diagnostics import dataset_filter_traces, pooled_summary

    ds = synthetic_dataset([7, 5, 9], obs_dim=3, seed=0)
    policy = _dkf(control=True)
    traces = dataset_filter_traces(policy, ds, episodes=[2, 0], max_episodes=5)
    assert [t.T for t in traces] == [9, 7]
    rows = slice(int(ds.episode_starts[2]), int(ds.episode_starts[2]) + 9)
    prev = np.r_[-1, ds.action[rows][:-1]]
    np.testing.assert_array_equal(traces[0].y, dkf_filter_trace(policy, ds.obs[rows], prev).y)
    s = pooled_summary(traces)
    assert (s["episodes"], s["steps"]) == (2, 16)
    nis = np.concatenate([t.nis for t in traces])
    assert s["mean_nis_per_dim"] == pytest.approx(nis.mean() / 3)
    png = plot_filter_diagnostics(tmp_path / "f.png", traces)
    assert png.stat().st_size > 1000
    with pytest.raises(ValueError, match=r"episodes: expected ids in \[0, 3\), got 3"):
        dataset_filter_traces(policy, ds, episodes=[3])
