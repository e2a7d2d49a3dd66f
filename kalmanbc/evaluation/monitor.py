"""A shift monitor from a Kalman filter's own surprise: the normalised innovation squared (NIS).

When the filter's model is right, the innovation y_k = z_k - H x⁻_k of step k is N(0, S_k), so

    NIS_k = y_kᵀ S_k⁻¹ y_k ~ χ²(m)          and    Σ_{j=k-w+1..k} NIS_j ~ χ²(w m)

(the innovations are white). A changed world (a longer pole, a heavier cart, a noisier or a
frozen sensor) breaks the model, and the NIS grows. Per episode (steps k = 0, 1, ...) this
module computes

* the NIS of a classical filter fitted by :mod:`kalmanbc.training.sysid`
  (:func:`model_nis`), of a DKF policy's filter as deployed on a sliding window of L steps
  (:func:`dkf_nis`), and the policy's top-1 confidence (:func:`policy_confidence`), the
  baseline a BC policy offers;
* the running window statistic ``W_k = mean(NIS_{k-j+1..k})``, j = min(k + 1, w) steps, and
  its ratio to the χ² threshold ``h_k = χ²_{1-α/K}(j m) / j`` (:func:`window_statistic`): with
  an exact model, ``P(any W_k > h_k, k < K) ≤ α`` (Bonferroni over K steps). The alarm fires
  at the first step where the ratio exceeds c (:func:`alarm_steps`): c = 1 is the χ² test;
  calibrated on nominal episodes (:func:`calibrate_threshold`), c is the (1 - α) quantile of
  each nominal episode's maximum ratio, so that a fraction α of nominal episodes alarms at
  all. A learned or fitted model of a non-linear system is never exact, so the calibrated
  threshold is the one that keeps its stated false-alarm rate;
* the AUROC of telling shifted from nominal episodes by the mean score over their first k steps
  (:func:`kalmanbc.calibration.metrics.auroc`, :func:`first_k_mean`).

The NIS is blind in one direction: it tests the size of the innovations, not whether they
point where a particular model error would push them. A change of what an action does (a heavier
cart, a weaker motor) moves the innovations along the control's predicted effect, and the score
test of the control gain finds it (:func:`control_gain_scores`, :func:`gain_statistic`): with
B u_k replaced by B ū + (1 + ε) B (u_k - ū) (ū the mean action), the log-likelihood's
derivative at ε = 0 and its Fisher information are sums over steps of

    s_k = g_kᵀ S_k⁻¹ y_k,    I_k = g_kᵀ S_k⁻¹ g_k,    g_k = H δx⁻_k = -∂y_k/∂ε,
    δx⁻_k = F δx_{k-1} + B (u_k - ū),    δx_k = (I - K_k H) δx⁻_k,    δx_0 = 0

(the covariances, and so K_k and S_k, do not depend on B). With the model right, s_k is a
martingale difference with conditional variance I_k, and ``Z = Σ s_k / sqrt(Σ I_k)`` over any
run of steps is N(0, 1): Rao's score test, the classical residual test of a model's inputs.

Scores are arrays (E, T) with NaN after an episode's end (:func:`per_episode`). For the
confidence baseline, the score is ``1 - top-1 probability`` (less confident: more surprised).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as nnf
from scipy.stats import chi2, norm

from kalmanbc.core.checks import check_positive_int
from kalmanbc.core.windows import shift_real_steps_first
from kalmanbc.data import Dataset, WindowDataset
from kalmanbc.filters import torchkf
from kalmanbc.training.fit import predict
from kalmanbc.training.sysid import LinearGaussianModel, dataset_sequences

__all__ = [
    "MonitorReport",
    "alarm_steps",
    "calibrate_threshold",
    "chi2_threshold",
    "control_gain_scores",
    "dkf_nis",
    "first_k_gain",
    "first_k_mean",
    "gain_statistic",
    "model_nis",
    "monitor_episodes",
    "monitor_statistic",
    "per_episode",
    "policy_confidence",
    "roc_curve",
    "running_mean",
    "window_statistic",
]


# --------------------------------------------------------------------------- per-step scores
def per_episode(values: np.ndarray, ds: Dataset) -> np.ndarray:
    """Per-step values (N,) of ``ds``'s steps as (E, T_max), NaN after each episode's end."""
    values = np.asarray(values, dtype=np.float64)
    if values.shape != (ds.n_transitions,):
        raise ValueError(f"values: expected shape ({ds.n_transitions},), got {values.shape}")
    out = np.full((ds.n_episodes, int(ds.episode_lengths.max())), np.nan)
    out[ds.episode, ds.step_in_episode()] = values
    return out


def model_nis(model: LinearGaussianModel, ds: Dataset) -> np.ndarray:
    """NIS (E, T) of ``model``'s filter over each whole episode of ``ds`` (NaN after the end).

    z_k = obs_k[model.channels]; u_k = one-hot(a_{k-1}) when the model has a B.
    """
    zs, us, _ = dataset_sequences(ds, _model_channels(model, ds), control=model.k > 0)
    return model.filter(zs, us).nis.numpy()


def _model_channels(model: LinearGaussianModel, ds: Dataset) -> list[int]:
    """The observation entries ``model`` filters, checked against ``ds``."""
    if model.channels is not None and max(model.channels) >= ds.obs_dim:
        raise ValueError(
            f"model: its channels {model.channels} do not fit observations of dimension "
            f"{ds.obs_dim}"
        )
    if model.k and model.k != ds.n_actions:
        raise ValueError(f"model: B has {model.k} columns, the dataset {ds.n_actions} actions")
    chans = model.channels if model.channels is not None else list(range(ds.obs_dim))
    if len(chans) != model.m:
        raise ValueError(f"model: expected observations of dimension {model.m}, got {len(chans)}")
    return chans


def control_gain_scores(model: LinearGaussianModel, ds: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """(s (E, T), I (E, T)): the score and Fisher information of the control gain ε at every
    step of each episode of ``ds`` under ``model``'s filter (module docstring), NaN after the
    end. ``model`` needs a B (it was fitted with the previous action as input)."""
    if model.B is None:
        raise ValueError("model: expected a model with a control matrix B (fitted with control)")
    chans = _model_channels(model, ds)
    zs, us, _ = dataset_sequences(ds, chans, control=True)
    res = model.filter(zs, us)
    F, H, B, n = model.F, model.H, model.B, model.n
    y = np.nan_to_num(zs - res.x_prior.numpy() @ H.T)  # (E, T, m)
    # The filter's gains K_k and the Cholesky factors L_k of S_k: S⁻¹ v = L⁻ᵀ L⁻¹ v, so that
    # gᵀ S⁻¹ y = (L⁻¹ g)·(L⁻¹ y) and gᵀ S⁻¹ g = |L⁻¹ g|².
    K, L = res.K.numpy(), res.L
    wy = torch.linalg.solve_triangular(L, torch.as_tensor(y).unsqueeze(-1), upper=False)
    wy = wy.squeeze(-1).numpy()  # L⁻¹ y (E, T, m)
    observed = ~np.isnan(zs[..., 0])
    # u_k - ū: at an episode's first step u_k = 0 (no previous action), and so is its deviation
    u_dev = us - us.sum(-1, keepdims=True) / us.shape[-1]
    E, T = observed.shape
    s, info = np.full((E, T), np.nan), np.full((E, T), np.nan)
    dx = np.zeros((E, n))
    eye = np.eye(n)
    for k in range(T):
        dx_prior = dx @ F.T + u_dev[:, k] @ B.T
        g = dx_prior @ H.T
        Lk = L[..., k, :, :].expand(E, *L.shape[-2:])
        wg = torch.linalg.solve_triangular(Lk, torch.as_tensor(g).unsqueeze(-1), upper=False)
        wg = wg.squeeze(-1).numpy()  # L⁻¹ g
        ok = observed[:, k]
        s[ok, k] = np.einsum("em,em->e", wg, wy[:, k])[ok]
        info[ok, k] = np.einsum("em,em->e", wg, wg)[ok]
        # an unobserved step is predicted, not updated: δx = δx⁻ there
        upd = np.einsum("eij,ej->ei", eye - K[:, k] @ H, dx_prior)
        dx = np.where(ok[:, None], upd, dx_prior)
    return s, info


def gain_statistic(
    scores: np.ndarray, information: np.ndarray, window: int | None = None, alpha: float = 0.01
) -> np.ndarray:
    """The alarm statistic (E, T) of the control-gain score test: |Z_k| / z_{1-α/(2K)}, with
    Z_k = Σ s_j / sqrt(Σ I_j) over the last ``window`` steps up to k (from the episode's start
    when None), so that 1 is the two-sided test's threshold at every one of K = T steps
    (Bonferroni, as for the NIS). ``scores``, ``information``: :func:`control_gain_scores`."""
    s = _check_scores("scores", scores)
    i = _check_scores("information", information)
    if i.shape != s.shape:
        raise ValueError(f"information: expected shape {s.shape}, got {i.shape}")
    _check_alpha(alpha)
    if window is None:
        num, den = _running_sum(s, s.shape[1]), _running_sum(i, s.shape[1])
    else:
        num, den = _running_sum(s, _check_window(window)), _running_sum(i, window)
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.abs(num) / np.sqrt(den)
    # no information yet (the first step, before any action): no evidence either way
    z = np.where(den > 0, z, 0.0)
    z = np.where(np.isnan(s), np.nan, z)
    return z / norm.ppf(1.0 - alpha / (2 * s.shape[1]))


def first_k_gain(scores: np.ndarray, information: np.ndarray, k: int) -> np.ndarray:
    """Z (E,) = Σ s_j / sqrt(Σ I_j) over each episode's first ``k`` steps (signed; all of them if
    it is shorter): the score test's statistic at the horizon k."""
    s = _check_scores("scores", scores)[:, : _check_window(k)]
    i = _check_scores("information", information)[:, :k]
    den = np.nansum(i, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, np.nansum(s, axis=1) / np.sqrt(den), 0.0)


@torch.no_grad()
def dkf_nis(policy: Any, ds: Dataset, batch_size: int = 4096) -> np.ndarray:
    """NIS (N,) of a DKF policy's filter at every step of ``ds``, as it is deployed.

    Step s is filtered in its window of the last L = ``policy.window`` steps (fewer at an
    episode's start), exactly as :meth:`DKFPolicy.forward` filters it (autonomous mode: Q(t_j),
    R(t_j) at the window's real step j), and NIS_s is the innovation statistic of its last step.
    """
    if getattr(policy, "kind", None) != "dkf":
        raise ValueError(f"policy: expected a DKF policy, got {getattr(policy, 'kind', policy)!r}")
    if not policy.ode_mode.shared_covariances:
        raise ValueError(f"policy: expected the DKF's autonomous mode, got {policy.ode.mode!r}")
    if getattr(policy, "drift", None) is not None:
        raise ValueError(
            "policy: expected a DKF with linear dynamics (this NIS is the linear filter's), got "
            f"dynamics={policy.dynamics!r}"
        )
    if ds.obs_dim != policy.obs_dim:
        raise ValueError(
            f"ds: expected observations of dimension {policy.obs_dim}, got {ds.obs_dim}"
        )
    policy.eval()
    L = policy.window
    windows = WindowDataset(ds, L, prev_action=policy.control)
    dtype = next(policy.parameters()).dtype
    theta = policy.ode.trajectory(L, policy.dt)
    Q, R = policy.ode.covariances(theta)
    P0 = policy.P0()
    out = np.empty(len(windows))
    for start in range(0, len(windows), batch_size):
        idx = np.arange(start, min(start + batch_size, len(windows)))
        batch = windows.get_batch(idx)
        obs, mask = batch[0].to(dtype), batch[1]
        lengths = mask.sum(1)
        z = shift_real_steps_first(obs, lengths)
        u = None
        if policy.control:
            prev = batch[3]
            u = nnf.one_hot(prev.clamp(min=0), policy.n_actions).to(dtype)
            u = shift_real_steps_first(u * (prev >= 0).unsqueeze(-1).to(dtype), lengths)
        nis = torch.empty(len(idx), dtype=dtype)
        # Full windows share one covariance recursion; the few at an episode's start are
        # filtered on their own real steps (NaN after them: predicted, never updated).
        full = lengths == L
        for rows, padded in ((full, False), (~full, True)):
            if not bool(rows.any()):
                continue
            zr = z[rows]
            if padded:
                real = torch.arange(L).unsqueeze(0) < lengths[rows].unsqueeze(1)
                zr = torch.where(real.unsqueeze(-1), zr, torch.full_like(zr, float("nan")))
            res = torchkf.kalman_filter(
                zr,
                policy.F,
                policy.H,
                Q[:L],
                R[:L],
                policy.x0,
                P0,
                B=policy.B,
                us=None if u is None else u[rows],
                validate=False,
            )
            last = lengths[rows] - 1
            nis[rows] = res.nis[torch.arange(zr.shape[0]), last]
        out[idx] = nis.double().numpy()
    return out


def policy_confidence(policy: Any, ds: Dataset, batch_size: int = 4096) -> np.ndarray:
    """Top-1 probability (N,) of ``policy`` at every step of ``ds`` (its deployed window)."""
    windows = WindowDataset(
        ds, int(policy.context_length), prev_action=bool(getattr(policy, "uses_prev_action", 0))
    )
    logits, _ = predict(policy, windows, batch_size=batch_size)
    return torch.softmax(logits.double(), -1).max(-1).values.numpy()


# --------------------------------------------------------------------------- the test
def _check_scores(name: str, scores: np.ndarray) -> np.ndarray:
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] < 1:
        raise ValueError(f"{name}: expected shape (E, T), got {s.shape}")
    if np.isnan(s[:, 0]).any():
        raise ValueError(f"{name}: expected every episode to have a first step (no NaN at k=0)")
    return s


def _check_window(window: int) -> int:
    return check_positive_int("window", window)


def _running_sum(values: np.ndarray, window: int) -> np.ndarray:
    """Σ of the last ``window`` values (E, T) up to each step, NaN counted as 0."""
    c = np.cumsum(np.nan_to_num(values, nan=0.0), axis=1)
    lag = np.zeros_like(c)
    lag[:, window:] = c[:, :-window]
    return c - lag


def running_mean(scores: np.ndarray, window: int) -> np.ndarray:
    """W (E, T): mean of the last ``window`` scores up to each step (fewer at the start); NaN
    where the episode has ended."""
    s = _check_scores("scores", scores)
    w = _check_window(window)
    valid = ~np.isnan(s)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = _running_sum(s, w) / _running_sum(valid.astype(np.float64), w)
    return np.where(valid, out, np.nan)


def first_k_mean(scores: np.ndarray, k: int) -> np.ndarray:
    """Mean score (E,) over each episode's first ``k`` steps (all of them if it is shorter)."""
    s = _check_scores("scores", scores)
    k = _check_window(k)
    return np.nanmean(s[:, :k], axis=1)


def _check_alpha(alpha: float) -> float:
    if not isinstance(alpha, (int, float)) or not 0 < alpha < 1:
        raise ValueError(f"alpha: expected a false-alarm rate in (0, 1), got {alpha!r}")
    return float(alpha)


def chi2_threshold(m: int, window: int, alpha: float, horizon: int) -> np.ndarray:
    """h_k (horizon,) = χ²_{1-α/K}(j m) / j with j = min(k + 1, w) the steps in W_k's window:
    with an exact model, P(any W_k > h_k for k < K) ≤ α (Bonferroni over K = ``horizon``)."""
    _check_alpha(alpha)
    w = _check_window(window)
    K = _check_window(horizon)
    j = np.minimum(np.arange(1, K + 1), w)
    return chi2.ppf(1.0 - alpha / K, j * _check_window(m)) / j


def window_statistic(
    scores: np.ndarray, window: int, m: int | None = None, alpha: float = 0.01
) -> np.ndarray:
    """The alarm statistic (E, T): W_k / h_k with the χ² thresholds of :func:`chi2_threshold`
    for NIS of dimension ``m`` (over T steps), so that 1 is the χ² test's threshold at every
    step; W_k itself when ``m`` is None (for scores that are not NIS)."""
    W = running_mean(scores, window)
    if m is None:
        return W
    return W / chi2_threshold(m, window, alpha, W.shape[1])


def calibrate_threshold(statistic: np.ndarray, alpha: float, horizon: int | None = None) -> float:
    """c such that a fraction ``alpha`` of the nominal episodes' ``statistic`` (E, T) exceeds c
    within ``horizon`` steps: the (1 - α) quantile (linear interpolation) of their maxima."""
    _check_alpha(alpha)
    s = _check_scores("statistic", statistic)
    if horizon is not None:
        s = s[:, : _check_window(horizon)]
    return float(np.quantile(np.nanmax(s, axis=1), 1.0 - alpha))


def alarm_steps(statistic: np.ndarray, threshold: float, horizon: int | None = None) -> np.ndarray:
    """The first step k (E,) int64 with ``statistic`` > ``threshold`` (k < horizon), -1 where
    none."""
    s = _check_scores("statistic", statistic)
    if horizon is not None:
        s = s[:, : _check_window(horizon)]
    hit = np.nan_to_num(s, nan=-np.inf) > threshold
    return np.where(hit.any(1), hit.argmax(1), -1).astype(np.int64)


def roc_curve(positive: np.ndarray, negative: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(false-positive rate, true-positive rate) over every threshold, from (0, 0) to (1, 1)."""
    p = np.asarray(positive, dtype=np.float64).ravel()
    q = np.asarray(negative, dtype=np.float64).ravel()
    thresholds = np.unique(np.concatenate([p, q]))[::-1]
    tpr = np.array([0.0, *[(p >= t).mean() for t in thresholds]])
    fpr = np.array([0.0, *[(q >= t).mean() for t in thresholds]])
    return fpr, tpr


@dataclass
class MonitorReport:
    """The outcome of :func:`monitor_episodes` for one score on one set of episodes.

    ``statistic`` (E, T): the alarm statistic (:func:`window_statistic`); ``alarm_step`` (E,):
    the first step where it exceeded ``threshold``, -1 where it never did; ``calibrated``: the
    threshold is the nominal episodes' (1 - α) quantile rather than the χ² one (1).
    """

    threshold: float
    window: int
    alpha: float
    calibrated: bool
    alarm_step: np.ndarray
    statistic: np.ndarray

    def summary(self) -> dict[str, Any]:
        fired = self.alarm_step >= 0
        return {
            "threshold": self.threshold,
            "calibrated": self.calibrated,
            "window": self.window,
            "alpha": self.alpha,
            "episodes": int(self.alarm_step.size),
            "alarm_rate": float(fired.mean()),
            "median_alarm_step": float(np.median(self.alarm_step[fired])) if fired.any() else None,
            "alarm_step": self.alarm_step.tolist(),
        }


def monitor_episodes(
    scores: np.ndarray,
    nominal: np.ndarray | None = None,
    *,
    window: int = 10,
    alpha: float = 0.01,
    m: int | None = None,
    horizon: int | None = None,
) -> MonitorReport:
    """The window test on ``scores`` (E, T) (NIS of dimension ``m``, or any score with m None).

    With ``nominal`` (E₀, T₀) episodes the threshold is calibrated on them
    (:func:`calibrate_threshold` of their statistic); without, it is the χ² test's (needs m).
    Alarms count within ``horizon`` steps (default: all).
    """
    _check_alpha(alpha)
    if nominal is None and m is None:
        raise ValueError("nominal, m: expected nominal episodes to calibrate on, or m for χ²")
    return monitor_statistic(
        window_statistic(scores, window, m, alpha),
        None if nominal is None else window_statistic(nominal, window, m, alpha),
        window=window,
        alpha=alpha,
        horizon=horizon,
    )


def monitor_statistic(
    statistic: np.ndarray,
    nominal: np.ndarray | None = None,
    *,
    window: int,
    alpha: float = 0.01,
    horizon: int | None = None,
) -> MonitorReport:
    """The alarm on a statistic (E, T) scaled so that 1 is its exact test's threshold
    (:func:`window_statistic` with m, :func:`gain_statistic`): the threshold is calibrated on
    the ``nominal`` episodes' statistic (E₀, T₀) when given (:func:`calibrate_threshold`), else
    1. ``window`` is recorded in the report. Alarms count within ``horizon`` steps."""
    _check_alpha(alpha)
    c = 1.0 if nominal is None else calibrate_threshold(nominal, alpha, horizon)
    return MonitorReport(
        threshold=c,
        window=_check_window(window),
        alpha=float(alpha),
        calibrated=nominal is not None,
        alarm_step=alarm_steps(statistic, c, horizon),
        statistic=_check_scores("statistic", statistic),
    )
