"""Does the DKF filter? Its learned noise along an episode and its predictive variance.

:func:`dkf_filter_trace` runs a DKF over one whole episode (recursively, as streaming deployment
does) and keeps, at every step k = 0..T-1 (time t_k = k·dt):

    Q_k = Q(t_k), R_k = R(t_k)                       the Neural ODE's covariances (n, n), (m, m)
    x⁻_k = F x_{k-1} + B u_k,  P⁻_k = F P_{k-1} Fᵀ + Q_k              the prediction
    y_k = z_k - H x⁻_k,        S_k = H P⁻_k Hᵀ + R_k                 innovation and its covariance
    NIS_k = y_kᵀ S_k⁻¹ y_k                                            (Cholesky solve)

If the model were the data's model, E[y_k y_kᵀ] = S_k: per component the squared innovation
y_kj² averages to the predicted variance S_k,jj, and NIS_k / m averages to 1. Ratios above 1: the
filter is over-confident about its prediction; below 1: under-confident.
:func:`plot_filter_diagnostics` draws the three views of one trace.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kalmanbc._io import save_png
from kalmanbc.core.checks import check_positive_int

__all__ = [
    "FilterTrace",
    "dataset_filter_traces",
    "dkf_filter_trace",
    "plot_filter_diagnostics",
    "pooled_summary",
]


@dataclass(frozen=True)
class FilterTrace:
    """Per-step quantities of one filtered episode of T steps (module docstring), float64."""

    Q: np.ndarray  # (T, n, n)
    R: np.ndarray  # (T, m, m)
    S: np.ndarray  # (T, m, m)
    y: np.ndarray  # (T, m)
    x: np.ndarray  # (T, n) filtered means
    P: np.ndarray  # (T, n, n) filtered covariances
    dt: float

    @property
    def T(self) -> int:
        return int(self.y.shape[0])

    @property
    def nis(self) -> np.ndarray:
        """NIS_k = y_kᵀ S_k⁻¹ y_k ``(T,)``, by a Cholesky solve."""
        L = np.linalg.cholesky(self.S)
        w = np.linalg.solve(L, self.y[..., None])[..., 0]
        return (w * w).sum(-1)

    def summary(self) -> dict[str, Any]:
        """JSON-ready: mean NIS / m, and per observation component mean(y²) / mean(S_jj)."""
        S_diag = np.diagonal(self.S, axis1=-2, axis2=-1)
        m = self.y.shape[1]
        return {
            "steps": self.T,
            "mean_nis_per_dim": float(self.nis.mean() / m),
            "innovation_ratio": [
                float(v) for v in (self.y**2).mean(0) / np.maximum(S_diag.mean(0), 1e-300)
            ],
            "trace_Q": [float(np.trace(self.Q[0])), float(np.trace(self.Q[-1]))],
            "trace_R": [float(np.trace(self.R[0])), float(np.trace(self.R[-1]))],
            "logdet_S": [
                float(np.linalg.slogdet(self.S[0])[1]),
                float(np.linalg.slogdet(self.S[-1])[1]),
            ],
        }


def dkf_filter_trace(policy: Any, obs: Any, prev_action: Any = None) -> FilterTrace:
    """Filter one episode ``obs`` ``(T, d)`` (with its previous actions ``(T,)`` int, -1 at the
    first step, for a DKF with a control input) and return its :class:`FilterTrace`.

    The same filter as the policy's streaming :meth:`~kalmanbc.policies.DKFPolicy.step`: (x_0,
    P_0) before step 0, Q(t_k), R(t_k) from the ODE trajectory, one torch filter call. Only the
    autonomous ODE mode (every shipped configuration); the innovation-driven Q and R depend on the
    filter's own past, and a trace of them is not implemented.
    """
    import torch

    from kalmanbc.filters import torchkf
    from kalmanbc.policies import DKFPolicy

    if not isinstance(policy, DKFPolicy):
        raise ValueError(f"policy: expected a DKFPolicy, got {type(policy).__name__}")
    if not policy.ode_mode.shared_covariances:
        raise ValueError(
            f"policy: expected a DKF with ode mode 'autonomous', got {policy.ode.mode!r}"
        )
    if policy.drift is not None:
        raise ValueError(
            "policy: expected a DKF with linear dynamics (this trace runs the linear filter), "
            f"got dynamics={policy.dynamics!r}"
        )
    z = torch.as_tensor(np.asarray(obs, dtype=np.float64))
    if z.ndim != 2 or z.shape[1] != policy.obs_dim or z.shape[0] < 1:
        raise ValueError(
            f"obs: expected shape (T, {policy.obs_dim}) with T >= 1, got {tuple(z.shape)}"
        )
    T = int(z.shape[0])
    u = None
    if policy.control:
        if prev_action is None:
            raise ValueError(
                f"prev_action: expected ({T},) ints for a DKF with a control input, got None"
            )
        a = torch.as_tensor(np.asarray(prev_action))
        if a.shape != (T,) or a.dtype not in (torch.int32, torch.int64):
            raise ValueError(f"prev_action: expected ({T},) ints, got {tuple(a.shape)} {a.dtype}")
        u = policy.controls(a.long())
    # A float64 copy: the trace is a reference computation, and the caller's policy keeps its dtype.
    p = copy.deepcopy(policy).double()
    with torch.no_grad():
        theta = p.ode.trajectory(T, p.dt)
        Q, R = p.ode.covariances(theta)
        H = p.H
        res = torchkf.kalman_filter(
            z,
            p.F,
            H,
            Q,
            R,
            p.x0,
            p.P0(),
            B=p.B,
            us=None if u is None else u.double(),
            validate=False,
        )
        L = torch.broadcast_to(res.L, (T, p.m, p.m))
        S = L @ L.mT  # the filter's S_k = H P⁻_k Hᵀ + R_k, from its Cholesky factor
        y = z - res.x_prior @ H.mT
        out = FilterTrace(
            Q=Q.numpy().copy(),
            R=R.numpy().copy(),
            S=S.numpy().copy(),
            y=y.numpy().copy(),
            x=res.x.numpy().copy(),
            P=torch.broadcast_to(res.P, (T, p.n, p.n)).numpy().copy(),
            dt=float(p.dt),
        )
    return out


def dataset_filter_traces(
    policy: Any, ds: Any, episodes: Sequence[int] | None = None, max_episodes: int = 20
) -> list[FilterTrace]:
    """:func:`dkf_filter_trace` of the first ``max_episodes`` of ``episodes`` (default: all
    episodes, in order) of a dataset ``ds``, each filtered from its first step, with the
    episode's own previous actions as control input (-1 at its first step)."""
    max_episodes = check_positive_int("max_episodes", max_episodes)
    eps = list(range(ds.n_episodes)) if episodes is None else [int(e) for e in episodes]
    starts, lengths = ds.episode_starts, ds.episode_lengths
    traces = []
    for e in eps[:max_episodes]:
        if not 0 <= e < ds.n_episodes:
            raise ValueError(f"episodes: expected ids in [0, {ds.n_episodes}), got {e}")
        rows = slice(int(starts[e]), int(starts[e] + lengths[e]))
        prev = np.r_[-1, ds.action[rows][:-1]].astype(np.int64)
        traces.append(dkf_filter_trace(policy, ds.obs[rows], prev))
    return traces


def pooled_summary(traces: Sequence[FilterTrace]) -> dict[str, Any]:
    """:meth:`FilterTrace.summary`'s ratios over every step of several traces: mean NIS / m and
    per observation component mean(y²) / mean(S_jj), with the number of episodes and steps."""
    if not traces or not all(isinstance(t, FilterTrace) for t in traces):
        raise ValueError("traces: expected a non-empty list of FilterTrace")
    y = np.concatenate([t.y for t in traces])
    S_diag = np.concatenate([np.diagonal(t.S, axis1=-2, axis2=-1) for t in traces])
    nis = np.concatenate([t.nis for t in traces])
    return {
        "episodes": len(traces),
        "steps": int(y.shape[0]),
        "mean_nis_per_dim": float(nis.mean() / y.shape[1]),
        "innovation_ratio": [float(v) for v in (y**2).mean(0) / np.maximum(S_diag.mean(0), 1e-300)],
    }


def plot_filter_diagnostics(
    path: str | os.PathLike[str],
    traces: FilterTrace | Sequence[FilterTrace],
    names: Sequence[str] | None = None,
    title: str | None = None,
    n_bins: int = 10,
) -> Path:
    """Write a PNG of :class:`FilterTrace` s, atomically: (1) tr Q(t_k) / n and diag R(t_k)
    along the first trace's episode; (2) per observation component, its predicted variance
    S_k,jj against the squared innovation y_kj²; (3) over every step of every trace, mean y²
    against mean S_jj in ``n_bins`` quantile bins of S_jj (on the diagonal when the filter's
    variance is right)."""
    if isinstance(traces, FilterTrace):
        traces = [traces]
    if not traces or not all(isinstance(t, FilterTrace) for t in traces):
        raise ValueError(f"traces: expected FilterTrace(s), got {type(traces).__name__}")
    trace = traces[0]
    m = trace.y.shape[1]
    names = [f"z{j}" for j in range(m)] if names is None else [str(v) for v in names]
    if len(names) != m:
        raise ValueError(f"names: expected {m} names (one per observation), got {names}")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    t = np.arange(trace.T) * trace.dt
    S_diag = np.diagonal(trace.S, axis1=-2, axis2=-1)
    R_diag = np.diagonal(trace.R, axis1=-2, axis2=-1)
    n = trace.Q.shape[-1]
    fig = Figure(figsize=(14, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax1, ax2, ax3 = fig.subplots(1, 3)
    ax1.plot(t, np.trace(trace.Q, axis1=-2, axis2=-1) / n, color="black", label="tr Q / n")
    for j in range(m):
        ax1.plot(t, R_diag[:, j], linewidth=1, label=f"R[{names[j]}]")
    ax1.set(yscale="log", xlabel="time in episode (s)", title="learned Q(t) and R(t)")
    ax1.legend(fontsize=7)
    for j in range(m):
        (line,) = ax2.plot(t, S_diag[:, j], linewidth=1.2, label=f"S[{names[j]}]")
        ax2.plot(t, trace.y[:, j] ** 2 + 1e-12, ".", markersize=2, color=line.get_color())
    ax2.set(
        yscale="log",
        xlabel="time in episode (s)",
        title="predictive variance S_jj (lines), squared innovation (dots)",
    )
    ax2.legend(fontsize=7)
    nis_m = pooled_summary(traces)["mean_nis_per_dim"]
    S_all = np.concatenate([np.diagonal(t.S, axis1=-2, axis2=-1) for t in traces])
    y2_all = np.concatenate([t.y**2 for t in traces])
    lo, hi = np.inf, 0.0
    for j in range(m):
        order = np.argsort(S_all[:, j], kind="stable")
        groups = [g for g in np.array_split(order, min(n_bins, len(order))) if len(g)]
        s_mean = np.array([S_all[g, j].mean() for g in groups])
        y2_mean = np.array([y2_all[g, j].mean() for g in groups])
        ax3.plot(s_mean, y2_mean + 1e-12, "o-", markersize=3, label=names[j])
        lo = min(lo, s_mean.min(), y2_mean[y2_mean > 0].min(initial=np.inf))
        hi = max(hi, s_mean.max(), y2_mean.max())
    if np.isfinite(lo) and hi > 0:
        ax3.plot([lo, hi], [lo, hi], "k--", linewidth=1, label="y² = S")
    ax3.set(
        xscale="log",
        yscale="log",
        xlabel="predicted variance S_jj (bin mean)",
        ylabel="squared innovation (bin mean)",
        title=f"{len(traces)} episode(s): NIS / m = {nis_m:.2f} (1 if calibrated)",
    )
    ax3.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    path = Path(path)
    save_png(fig, path, dpi=100)
    return path
