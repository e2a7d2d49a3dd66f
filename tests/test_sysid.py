"""System identification: the maximum-likelihood fit against the model that generated the data."""

import numpy as np
import pytest

from kalmanbc.data import synthetic_dataset
from kalmanbc.training.sysid import (
    LinearGaussianModel,
    dataset_sequences,
    fit_dataset,
    fit_lgssm,
    initial_model,
    observed_channels,
)


def _true_model(control: bool = True) -> LinearGaussianModel:
    return LinearGaussianModel(
        F=np.array([[0.9, 0.2], [-0.2, 0.8]]),
        H=np.array([[1.0, 0.0], [0.5, 1.0]]),
        Q=np.array([[0.05, 0.01], [0.01, 0.03]]),
        R=np.array([[0.1, 0.02], [0.02, 0.2]]),
        x0=np.zeros(2),
        P0=np.eye(2),
        B=np.array([[0.5, -0.3], [0.0, 0.4]]) if control else None,
    )


def _controls(E: int, T: int, seed: int) -> np.ndarray:
    a = np.random.default_rng(seed).integers(0, 2, (E, T))
    return np.eye(2)[a]


@pytest.fixture(scope="module")
def fitted():
    true = _true_model()
    E, T = 24, 100
    us = _controls(2 * E, T, seed=1)
    _, zs = true.simulate(T, 2 * E, seed=2, us=us)
    res = fit_lgssm(zs[:E], 2, us[:E], seed=0, iterations=40)
    return true, res, zs, us, E


@pytest.mark.slow
def test_fit_heldout_likelihood_within_one_percent_of_the_true_model(fitted):
    true, res, zs, us, E = fitted
    ll_true = true.log_likelihood(zs[E:], us[E:])
    ll_fit = res.model.log_likelihood(zs[E:], us[E:])
    assert abs(ll_fit - ll_true) <= 0.01 * abs(ll_true), (ll_fit, ll_true)
    # On the training sequences the MLE is at least as likely as the truth.
    assert res.log_likelihood >= true.log_likelihood(zs[:E], us[:E]) - 1e-6


@pytest.mark.slow
def test_fit_recovers_the_invariants_of_the_generating_model(fitted):
    true, res, *_ = fitted
    a, b = true.invariants(lags=4), res.model.invariants(lags=4)
    assert np.max(np.abs(a["eig_F"] - b["eig_F"])) < 0.06
    assert np.linalg.norm(a["S"] - b["S"]) < 0.1 * np.linalg.norm(a["S"])
    assert np.max(np.abs(a["markov_B"] - b["markov_B"])) < 0.1
    assert np.max(np.abs(a["markov_K"] - b["markov_K"])) < 0.1


@pytest.mark.slow
def test_fit_improves_on_its_start_and_reports_its_history(fitted):
    _, res, zs, us, E = fitted
    assert len(res.history) == res.iterations >= 2
    assert res.history[-1] > res.history[0]
    assert res.per_observation == pytest.approx(res.log_likelihood / (E * zs.shape[1]))
    # The seeded start is what the first restart began from: same seed, same result.
    again = fit_lgssm(zs[:E], 2, us[:E], seed=0, iterations=1)
    assert again.history[0] == pytest.approx(res.history[0], rel=1e-12)
    assert initial_model(2, 2, 2, seed=0).F.shape == (2, 2)


def test_invariants_are_invariant_under_a_similarity_transform():
    m = _true_model()
    T = np.array([[2.0, 0.3], [-0.5, 1.5]])
    Ti = np.linalg.inv(T)
    m2 = LinearGaussianModel(
        F=T @ m.F @ Ti,
        H=m.H @ Ti,
        Q=T @ m.Q @ T.T,
        R=m.R,
        x0=T @ m.x0,
        P0=T @ m.P0 @ T.T,
        B=T @ m.B,
    )
    a, b = m.invariants(), m2.invariants()
    for key in a:
        np.testing.assert_allclose(a[key], b[key], atol=1e-9)
    # The likelihood too: the transformed model is the same distribution of z.
    us = _controls(3, 30, seed=5)
    _, zs = m.simulate(30, 3, seed=6, us=us)
    assert m.log_likelihood(zs, us) == pytest.approx(m2.log_likelihood(zs, us), rel=1e-10)


def test_steady_state_is_a_fixed_point_of_the_riccati_recursion():
    m = _true_model()
    ss = m.steady_state()
    Pp = ss["P_prior"]
    S = m.H @ Pp @ m.H.T + m.R
    K = Pp @ m.H.T @ np.linalg.inv(S)
    P = (np.eye(2) - K @ m.H) @ Pp
    np.testing.assert_allclose(m.F @ P @ m.F.T + m.Q, Pp, atol=1e-10)
    np.testing.assert_allclose(ss["S"], S, atol=1e-12)
    # The filter's own S_k converges to it.
    _, zs = m.simulate(200, 1, seed=0, us=_controls(1, 200, 0))
    res = m.filter(zs, _controls(1, 200, 0))
    S_last = res.P_prior[0, -1]
    np.testing.assert_allclose(m.H @ S_last.numpy() @ m.H.T + m.R, S, atol=1e-8)


@pytest.mark.slow
def test_the_progress_lines_and_the_result_give_one_log_likelihood_figure():
    """The fit runs on per-channel standardised observations; the per-observation figure of its
    progress lines once differed from the final one by Σ log s_i (1.414 against 2.716 on a
    dataset). Both are now in data units: the last line's figure is the result's."""
    true = _true_model()
    us = _controls(6, 60, seed=4)
    _, zs = true.simulate(60, 6, seed=5, us=us)
    zs = zs * np.array([10.0, 0.05])  # channels of very different scales
    lines: list[str] = []
    res = fit_lgssm(zs, 2, us, seed=0, iterations=8, log=lines.append)
    last = float(lines[-1].rsplit(" ", 1)[1])
    assert last == pytest.approx(res.per_observation, abs=1e-5)
    assert res.history[-1] == pytest.approx(res.per_observation, rel=1e-9, abs=1e-9)


def test_adam_and_padding():
    true = _true_model(control=False)
    _, zs = true.simulate(40, 6, seed=3)
    zs[0, 30:] = np.nan  # a shorter episode
    res = fit_lgssm(zs, 2, method="adam", iterations=30, lr=0.05, seed=1)
    assert res.history[-1] > res.history[0]
    assert np.isfinite(res.log_likelihood)
    assert res.per_observation == pytest.approx(res.log_likelihood / (6 * 40 - 10))


@pytest.mark.slow
def test_against_pykalman_em():
    pykalman = pytest.importorskip("pykalman")
    true = _true_model(control=False)
    _, zs = true.simulate(150, 2, seed=3)
    res = fit_lgssm(zs[:1], 2, seed=0, iterations=4)
    m = res.model
    # pykalman's initial state is the state AT the first observation: our (x0, P0) predicted.
    kf = pykalman.KalmanFilter(
        transition_matrices=m.F,
        observation_matrices=m.H,
        transition_covariance=m.Q,
        observation_covariance=m.R,
        initial_state_mean=m.F @ m.x0,
        initial_state_covariance=m.F @ m.P0 @ m.F.T + m.Q,
    )
    assert kf.loglikelihood(zs[0]) == pytest.approx(res.log_likelihood, rel=1e-9)
    em = pykalman.KalmanFilter(n_dim_state=2, n_dim_obs=2, random_state=0).em(zs[0], n_iter=10)
    # The direct maximisation is at least as good as EM, in and out of sample.
    assert res.log_likelihood >= em.loglikelihood(zs[0]) - 1e-6
    assert m.log_likelihood(zs[1:]) >= em.loglikelihood(zs[1]) - 0.01 * abs(em.loglikelihood(zs[1]))


def test_dataset_sequences_controls_padding_and_channels():
    ds = synthetic_dataset([5, 3], obs_dim=3, n_actions=2, seed=0)
    ds.obs[:, 2] = 0.0  # a masked channel
    assert observed_channels(ds.obs) == [0, 1]
    zs, us, lengths = dataset_sequences(ds)
    assert zs.shape == (2, 5, 2) and us.shape == (2, 5, 2)
    assert lengths.tolist() == [5, 3]
    np.testing.assert_array_equal(zs[0, :, 0], ds.obs[:5, 0])
    assert np.isnan(zs[1, 3:]).all() and not np.isnan(zs[1, :3]).any()
    # u_k = one-hot(a_{k-1}); nothing at the first step or the padding.
    assert us[0, 0].sum() == 0 and us[1, 3:].sum() == 0
    np.testing.assert_array_equal(us[0, 1:].argmax(-1), ds.action[:4])
    zs2, us2, _ = dataset_sequences(ds, channels=[1], control=False, max_steps=4)
    assert zs2.shape == (2, 4, 1) and us2 is None


@pytest.mark.slow
def test_fit_dataset_records_channels(tmp_path):
    ds = synthetic_dataset([30, 30, 25], obs_dim=3, n_actions=2, seed=0)
    ds.obs[:, 0] = np.sin(np.arange(ds.n_transitions))  # a bounded, varying channel
    ds.obs[:, 2] = 0.0
    res = fit_dataset(ds, 2, iterations=3, seed=0)
    assert res.model.channels == [0, 1] and res.model.k == 2
    path = tmp_path / "model.json"
    res.model.save(path)
    back = LinearGaussianModel.load(path)
    np.testing.assert_array_equal(back.F, res.model.F)
    assert back.channels == [0, 1] and back.metadata["episodes"] == 3


def test_bad_inputs_raise_value_errors():
    with pytest.raises(ValueError, match="zs: expected shape"):
        fit_lgssm(np.zeros((5, 2)), 2)
    with pytest.raises(ValueError, match="constant"):
        fit_lgssm(np.zeros((2, 10, 1)), 2)
    with pytest.raises(ValueError, match="us: expected shape"):
        fit_lgssm(np.random.default_rng(0).normal(size=(2, 10, 1)), 2, np.zeros((2, 9, 2)))
    with pytest.raises(ValueError, match="method"):
        fit_lgssm(np.random.default_rng(0).normal(size=(2, 10, 1)), 2, method="em")
    with pytest.raises(ValueError, match="state_dim"):
        fit_lgssm(np.random.default_rng(0).normal(size=(2, 10, 1)), 0)
    with pytest.raises(ValueError, match="Q: expected a symmetric positive definite"):
        LinearGaussianModel(np.eye(2), np.eye(2), -np.eye(2), np.eye(2), np.zeros(2), np.eye(2))
    with pytest.raises(ValueError, match="H: expected shape"):
        LinearGaussianModel(np.eye(2), np.eye(3), np.eye(2), np.eye(2), np.zeros(2), np.eye(2))
    with pytest.raises(ValueError, match="us: expected"):
        _true_model().filter(np.zeros((1, 5, 2)))
