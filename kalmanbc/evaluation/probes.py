"""Linear probes: how much of the true state a policy's latent holds, linearly.

Given a latent h_i ∈ R^k (the DKF's filtered mean x, the LSTM's hidden state) and the true
environment state s_i ∈ R^s at every decision i of held-out episodes, a ridge regression

    ŝ = W ĥ + c,     ĥ = (h - μ_h) / σ_h     (standardised with the fit half's statistics)
    W = argmin Σ_i ‖s_i - c - W ĥ_i‖² + λ n ‖W‖²  =  solve(Ĥᵀ Ĥ + λ n I, Ĥᵀ (S - s̄))

is fitted on half of the episodes and scored on the other half (the split is by episode, so
steps of one episode never sit on both sides), with per component j

    R²_j = 1 - Σ_i (s_ij - ŝ_ij)² / Σ_i (s_ij - s̄_j)²      (s̄ the scored half's mean).

R² ≈ 1: the component is a linear function of the latent; ≈ 0 (or below, out of sample): the
latent says nothing linear about it. On masked CartPole the interesting components are the
velocities, which no single observation shows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from kalmanbc.core.checks import check_nonnegative_int, check_number, to_numpy

DEFAULT_RIDGE = 1e-6

__all__ = ["DEFAULT_RIDGE", "ProbeResult", "fit_linear_probe"]


@dataclass(frozen=True)
class ProbeResult:
    """A fitted linear probe and its out-of-sample R² per state component."""

    r2: np.ndarray  # (s,), NaN where the scored half's component is constant
    names: list[str]
    W: np.ndarray  # (k, s) on the standardised latent
    c: np.ndarray  # (s,)
    mean: np.ndarray  # (k,) latent mean of the fit half
    scale: np.ndarray  # (k,) latent standard deviation of the fit half (1 where constant)
    fit_episodes: list[int]
    score_episodes: list[int]
    n_fit: int
    n_score: int
    ridge: float

    def predict(self, latent: Any) -> np.ndarray:
        """ŝ ``(N, s)`` from a latent ``(N, k)``."""
        h = _matrix(latent, "latent")
        if h.shape[1] != self.W.shape[0]:
            raise ValueError(f"latent: expected shape (N, {self.W.shape[0]}), got {h.shape}")
        return ((h - self.mean) / self.scale) @ self.W + self.c

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: R² per component by name (None where undefined)."""
        return {
            "r2": {
                n: (None if not np.isfinite(v) else float(v))
                for n, v in zip(self.names, self.r2, strict=True)
            },
            "latent_dim": int(self.W.shape[0]),
            "n_fit": self.n_fit,
            "n_score": self.n_score,
            "fit_episodes": len(self.fit_episodes),
            "score_episodes": len(self.score_episodes),
            "ridge": self.ridge,
        }


def _matrix(x: Any, name: str) -> np.ndarray:
    a = to_numpy(x, name)
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"{name}: expected shape (N, k) with N, k >= 1, got {a.shape}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"{name}: expected real numbers, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: expected finite values, got NaN or inf")
    return a


def fit_linear_probe(
    latent: Any,
    state: Any,
    episodes: Any,
    *,
    names: Sequence[str] | None = None,
    ridge: float = DEFAULT_RIDGE,
    seed: int = 0,
) -> ProbeResult:
    """Fit the ridge probe latent ``(N, k)`` → state ``(N, s)`` on half of the ``episodes``
    ``(N,)`` (ids; a seeded permutation picks ⌈E/2⌉ of the E distinct episodes) and return its
    R² per component on the other half (module docstring). ``names`` label the components."""
    h = _matrix(latent, "latent")
    s = _matrix(state, "state")
    n = h.shape[0]
    if s.shape[0] != n:
        raise ValueError(f"state: expected {n} rows to match latent, got shape {s.shape}")
    ep = to_numpy(episodes, "episodes")
    if ep.shape != (n,):
        raise ValueError(f"episodes: expected shape ({n},) to match latent, got {ep.shape}")
    if names is None:
        names = [f"s{j}" for j in range(s.shape[1])]
    names = [str(v) for v in names]
    if len(names) != s.shape[1]:
        raise ValueError(f"names: expected {s.shape[1]} names (one per component), got {names}")
    ridge = check_number("ridge", ridge)
    seed = check_nonnegative_int("seed", seed)
    uniq = np.unique(ep)
    if len(uniq) < 2:
        raise ValueError(
            f"episodes: expected at least 2 distinct episodes to fit on one half and score on "
            f"the other, got {len(uniq)}"
        )
    perm = np.random.default_rng(int(seed)).permutation(len(uniq))
    fit_eps = np.sort(uniq[perm[: (len(uniq) + 1) // 2]])
    score_eps = np.sort(uniq[perm[(len(uniq) + 1) // 2 :]])
    fit = np.isin(ep, fit_eps)
    hf, sf = h[fit], s[fit]
    mean = hf.mean(axis=0)
    scale = hf.std(axis=0)
    # A constant latent unit carries nothing; scale 1 keeps it at 0 instead of dividing by 0.
    scale = np.where(scale > 1e-12 * np.maximum(1.0, np.abs(mean)), scale, 1.0)
    X = (hf - mean) / scale
    s_mean = sf.mean(axis=0)
    # λ > 0 makes A SPD even for a rank-deficient latent (more units than fit steps, or units
    # that are linear combinations of others), so the solve is well posed.
    A = X.T @ X + float(ridge) * len(X) * np.eye(X.shape[1])
    W = np.linalg.solve(A, X.T @ (sf - s_mean))
    hs, ss = h[~fit], s[~fit]
    pred = ((hs - mean) / scale) @ W + s_mean
    ss_res = ((ss - pred) ** 2).sum(axis=0)
    ss_tot = ((ss - ss.mean(axis=0)) ** 2).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        r2 = np.where(ss_tot > 0, 1.0 - ss_res / ss_tot, np.nan)
    return ProbeResult(
        r2=r2,
        names=names,
        W=W,
        c=s_mean,
        mean=mean,
        scale=scale,
        fit_episodes=[int(e) for e in fit_eps],
        score_episodes=[int(e) for e in score_eps],
        n_fit=int(fit.sum()),
        n_score=int((~fit).sum()),
        ridge=float(ridge),
    )
