"""The shift monitor: NIS of the fitted filter and of the DKF, the window test, AUROC."""

import dataclasses

import numpy as np
import pytest
import torch

from kalmanbc.calibration.metrics import auroc, confidence_auroc
from kalmanbc.data import synthetic_dataset
from kalmanbc.evaluation.monitor import (
    alarm_steps,
    calibrate_threshold,
    chi2_threshold,
    control_gain_scores,
    dkf_nis,
    first_k_gain,
    first_k_mean,
    gain_statistic,
    model_nis,
    monitor_episodes,
    monitor_statistic,
    per_episode,
    policy_confidence,
    roc_curve,
    running_mean,
    window_statistic,
)
from kalmanbc.policies import make_policy
from kalmanbc.training.sysid import LinearGaussianModel


def _model(F=None) -> LinearGaussianModel:
    return LinearGaussianModel(
        F=np.array([[0.9, 0.2], [-0.2, 0.8]]) if F is None else F,
        H=np.array([[1.0, 0.0], [0.5, 1.0]]),
        Q=np.array([[0.05, 0.01], [0.01, 0.03]]),
        R=np.array([[0.1, 0.02], [0.02, 0.2]]),
        x0=np.zeros(2),
        P0=np.eye(2),
    )


def test_running_mean_matches_a_loop():
    rng = np.random.default_rng(0)
    s = rng.normal(size=(3, 12))
    s[1, 7:] = np.nan
    W = running_mean(s, 4)
    for e in range(3):
        for k in range(12):
            if np.isnan(s[e, k]):
                assert np.isnan(W[e, k])
            else:
                assert W[e, k] == pytest.approx(np.mean(s[e, max(0, k - 3) : k + 1]))
    np.testing.assert_allclose(first_k_mean(s, 10), np.nanmean(s[:, :10], 1))


def test_nis_of_the_true_model_is_chi2_and_the_chi2_threshold_keeps_its_rate():
    model = _model()
    _, zs = model.simulate(200, 300, seed=0)
    nis = model.filter(zs).nis.numpy()
    assert nis.mean() == pytest.approx(2.0, rel=0.02)  # E χ²(2) = 2
    h = chi2_threshold(2, 10, 0.05, 200)
    assert h.shape == (200,) and h[0] > h[9] == h[-1]  # fewer steps, a higher mean threshold
    stat = window_statistic(nis, 10, m=2, alpha=0.05)
    np.testing.assert_allclose(stat, running_mean(nis, 10) / h)
    rate = (alarm_steps(stat, 1.0) >= 0).mean()
    assert 0.0 < rate <= 0.05 + 0.03  # Bonferroni: at most α (plus sampling error)
    assert monitor_episodes(nis, m=2, alpha=0.05).summary()["alarm_rate"] == rate
    # The calibrated threshold alarms on a fraction α of the episodes it was calibrated on.
    c = calibrate_threshold(stat, 0.05)
    assert (alarm_steps(stat, c) >= 0).mean() == pytest.approx(0.05, abs=1 / 300 + 1e-9)


def test_a_changed_system_is_detected_from_its_nis():
    nominal, shifted = _model(), _model(F=np.array([[0.95, 0.5], [-0.5, 0.7]]))
    shifted.R = 3.0 * shifted.R  # a noisier sensor on a changed system
    _, z_nom = nominal.simulate(100, 80, seed=1)
    _, z_cal = nominal.simulate(100, 80, seed=2)
    _, z_shift = shifted.simulate(100, 80, seed=3)
    s_nom = nominal.filter(z_nom).nis.numpy()
    s_cal = nominal.filter(z_cal).nis.numpy()
    s_shift = nominal.filter(z_shift).nis.numpy()
    assert auroc(first_k_mean(s_shift, 50), first_k_mean(s_nom, 50)) > 0.95
    assert auroc(first_k_mean(s_shift, 50), first_k_mean(s_nom, 50)) > auroc(
        first_k_mean(s_shift, 5), first_k_mean(s_nom, 5)
    )
    rep = monitor_episodes(s_shift, s_cal, window=10, alpha=0.05)
    nominal_rep = monitor_episodes(s_nom, s_cal, window=10, alpha=0.05)
    assert rep.summary()["alarm_rate"] > 0.9
    assert nominal_rep.summary()["alarm_rate"] < 0.15
    assert rep.calibrated and rep.threshold == nominal_rep.threshold
    assert rep.threshold == calibrate_threshold(running_mean(s_cal, 10), 0.05)
    assert rep.summary()["median_alarm_step"] < 50


def test_auroc_agrees_with_the_metrics_module_and_the_roc_curve():
    rng = np.random.default_rng(0)
    pos, neg = rng.normal(1.0, 1.0, 40), rng.normal(0.0, 1.0, 60)
    # confidence_auroc scores "right" predictions by their confidence: the same statistic.
    conf = np.concatenate([pos, neg])
    logits = np.stack([np.zeros_like(conf), conf], 1)  # class 1 predicted iff conf > 0
    labels = np.where(np.arange(100) < 40, 1, 0)
    pred = logits.argmax(1)
    right = pred == labels
    expected = confidence_auroc(logits, labels)
    top1 = np.maximum(1 / (1 + np.exp(conf)), 1 / (1 + np.exp(-conf)))
    assert auroc(top1[right], top1[~right]) == pytest.approx(expected)
    fpr, tpr = roc_curve(pos, neg)
    assert (fpr[0], tpr[0], fpr[-1], tpr[-1]) == (0.0, 0.0, 1.0, 1.0)
    assert np.trapezoid(tpr, fpr) == pytest.approx(auroc(pos, neg))
    assert auroc([1, 2], [0, 0]) == 1.0 and auroc([0], [0]) == 0.5


def test_model_nis_on_a_dataset_uses_its_channels_and_controls():
    ds = synthetic_dataset([15, 9], obs_dim=3, n_actions=2, seed=0)
    ds.obs[:, 0] = np.random.default_rng(1).normal(size=ds.n_transitions)
    m = _model()
    m.B = np.array([[0.2, -0.1], [0.0, 0.3]])
    m.channels = [0, 2]
    nis = model_nis(m, ds)
    assert nis.shape == (2, 15) and np.isnan(nis[1, 9:]).all() and not np.isnan(nis[0]).any()
    flat = nis[~np.isnan(nis)]
    assert per_episode(flat, ds).shape == (2, 15)
    np.testing.assert_array_equal(per_episode(flat, ds)[0], nis[0])
    m.channels = [0, 5]
    with pytest.raises(ValueError, match="channels"):
        model_nis(m, ds)


def test_dkf_nis_equals_the_classical_filter_inside_the_first_window():
    """With the ODE zeroed the DKF is the classical filter (F, H, Q(0), R(0), x0, P0, B): on the
    first L steps of an episode its window is the whole episode so far, so the NIS agree."""
    ds = synthetic_dataset([20, 12], obs_dim=3, n_actions=2, seed=0)
    ds.obs[:, 0] = np.random.default_rng(1).normal(size=ds.n_transitions)
    L = 6
    dkf = make_policy("dkf", obs_dim=3, n_actions=2, dt=0.02, latent_dim=4, window=L, control=True)
    with torch.no_grad():
        dkf.B.normal_(0.0, 0.3)  # a non-zero control input
    dkf = dkf.double()
    with torch.no_grad():
        theta = dkf.ode.trajectory(1, dkf.dt)
        Q, R = (c[0].numpy() for c in dkf.ode.covariances(theta))
        classical = LinearGaussianModel(
            F=dkf.F.numpy(),
            H=dkf.H.numpy(),
            Q=Q,
            R=R,
            x0=dkf.x0.numpy(),
            P0=dkf.P0().numpy(),
            B=dkf.B.numpy(),
        )
    whole = model_nis(classical, ds)
    windowed = per_episode(dkf_nis(dkf, ds, batch_size=7), ds)
    np.testing.assert_allclose(windowed[:, :L], whole[:, :L], rtol=1e-9)
    # Later steps see only the last L observations: a different (finite) statistic.
    assert np.isfinite(windowed[0]).all() and not np.allclose(windowed[0, L:], whole[0, L:])
    conf = policy_confidence(dkf, ds)
    assert conf.shape == (ds.n_transitions,) and ((conf >= 0.5) & (conf <= 1.0)).all()
    with pytest.raises(ValueError, match="DKF"):
        dkf_nis(make_policy("ff", obs_dim=3, n_actions=2), ds)


def test_bad_inputs_raise_value_errors():
    s = np.ones((2, 5))
    with pytest.raises(ValueError, match="window"):
        running_mean(s, 0)
    with pytest.raises(ValueError, match="scores"):
        running_mean(np.ones(5), 2)
    with pytest.raises(ValueError, match="alpha"):
        calibrate_threshold(s, 1.5)
    with pytest.raises(ValueError, match="alpha"):
        chi2_threshold(2, 2, 0.0, 10)
    with pytest.raises(ValueError, match="positive, negative"):
        auroc([], [1.0])
    with pytest.raises(ValueError, match="nominal, m"):
        monitor_episodes(s)
    with pytest.raises(ValueError, match="values"):
        per_episode(np.ones(3), synthetic_dataset([5]))


def _controlled(B_scale: float, episodes: int, T: int, seed: int):
    """A dataset of a controlled model's observations, its actions random, and the model; the
    world's B is the model's times ``B_scale`` (an action does more, or less, than modelled)."""
    model = _model()
    model.B = np.array([[0.6, -0.4], [0.1, 0.5]])
    ds = synthetic_dataset([T] * episodes, obs_dim=2, n_actions=2, seed=seed)
    prev = np.zeros((episodes, T, 2))
    a = ds.action.reshape(episodes, T)
    prev[:, 1:] = np.eye(2)[a[:, :-1]]  # u_k = one-hot(a_{k-1}), none at the first step
    world = dataclasses.replace(model, B=B_scale * model.B)
    _, zs = world.simulate(T, episodes, seed=seed + 1, us=prev)
    ds.obs[:] = zs.reshape(-1, 2)
    return model, ds


def test_the_gain_score_is_the_log_likelihoods_derivative():
    model, ds = _controlled(1.0, 3, 30, seed=0)
    ds = ds.subset(np.arange(3))
    s, info = control_gain_scores(model, ds)
    assert s.shape == info.shape == (3, 30) and (info[:, 1:] > 0).all()
    # B u -> B ū + (1 + ε) B (u - ū): B + ε B (I - 11ᵀ/2) on one-hot u
    eps = 1e-6
    centre = np.eye(2) - 0.5
    lik = []
    for e in (eps, -eps):
        m = dataclasses.replace(model, B=model.B + e * model.B @ centre)
        zs = ds.obs.reshape(3, 30, 2)
        us = np.zeros((3, 30, 2))
        us[:, 1:] = np.eye(2)[ds.action.reshape(3, 30)[:, :-1]]
        lik.append(m.filter(zs, us).log_likelihoods.numpy().sum(1))
    np.testing.assert_allclose(s.sum(1), (lik[0] - lik[1]) / (2 * eps), rtol=1e-5, atol=1e-6)


def test_the_gain_test_is_standard_normal_for_the_right_model_and_sees_a_weaker_actuator():
    model, nominal = _controlled(1.0, 400, 60, seed=1)
    _, weaker = _controlled(0.5, 100, 60, seed=2)
    s0, i0 = control_gain_scores(model, nominal)
    z0 = first_k_gain(s0, i0, 60)
    assert abs(z0.mean()) < 0.15 and 0.85 < z0.std() < 1.15  # N(0, 1)
    s1, i1 = control_gain_scores(model, weaker)
    z1 = first_k_gain(s1, i1, 50)
    assert z1.mean() < -2.0  # the actions did less than the model says: ε < 0
    gain_auc = auroc(np.abs(z1), np.abs(first_k_gain(s0, i0, 50)))
    nis_auc = auroc(
        first_k_mean(model_nis(model, weaker), 50), first_k_mean(model_nis(model, nominal), 50)
    )
    assert gain_auc > 0.95 and gain_auc > nis_auc
    # The statistic's exact threshold keeps its false-alarm rate on the right model...
    stat = gain_statistic(s0, i0, window=10, alpha=0.05)
    assert stat.shape == (400, 60) and (alarm_steps(stat, 1.0) >= 0).mean() <= 0.05 + 0.03
    # ...the cumulative one at the last step is |Z| over it, over the two-sided threshold...
    from scipy.stats import norm

    whole = gain_statistic(s0, i0, alpha=0.05)
    np.testing.assert_allclose(whole[:, -1], np.abs(z0) / norm.ppf(1 - 0.05 / 120))
    # ...and a monitor calibrated on nominal episodes alarms on the weaker actuator.
    rep = monitor_statistic(
        gain_statistic(s1, i1, 10, 0.05), stat, window=10, alpha=0.05, horizon=50
    )
    assert rep.calibrated and rep.summary()["alarm_rate"] > 0.8


def test_the_gain_test_needs_a_control_input_and_matching_arrays():
    with pytest.raises(ValueError, match="control matrix B"):
        control_gain_scores(_model(), synthetic_dataset([5], obs_dim=2))
    with pytest.raises(ValueError, match="information: expected shape"):
        gain_statistic(np.ones((2, 5)), np.ones((2, 4)))
    with pytest.raises(ValueError, match="window"):
        gain_statistic(np.ones((2, 5)), np.ones((2, 5)), window=0)
