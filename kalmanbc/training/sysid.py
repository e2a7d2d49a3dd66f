"""System identification: a linear-Gaussian state-space model fitted by maximum likelihood.

Model (the filters' convention, :mod:`kalmanbc.filters.reference`; (x0, P0) is the state before
the first observation)::

    x_k = F x_{k-1} + B u_k + w_k,   w_k ~ N(0, Q)        x ∈ Rⁿ, u ∈ Rᵏ
    z_k = H x_k + v_k,               v_k ~ N(0, R)        z ∈ Rᵐ

:func:`fit_lgssm` maximises the exact log-likelihood ``Σ_e Σ_k log N(y_k; 0, S_k)`` of the torch
filter (:func:`kalmanbc.filters.torchkf.kalman_filter`, float64) over (F, H, B, x0, Q, R, P0),
with Q, R and P0 Cholesky-parameterised (:mod:`kalmanbc.dynamics.cholesky`, SPD by
construction), by L-BFGS (or Adam), from a seeded initialisation. Observations are scaled by
their per-channel standard deviation during the fit (so one learning rate suits every channel)
and the model is mapped back exactly (H <- D H, R <- D R D).

The parameters are identifiable only up to a similarity transform x' = T x (F' = T F T⁻¹,
H' = H T⁻¹, B' = T B, Q' = T Q Tᵀ): compare fitted and true models through quantities it
leaves unchanged, :meth:`LinearGaussianModel.invariants` (eigenvalues of F, the steady-state
innovation covariance S∞, the Markov parameters H Fʲ B and those of the innovation form).

:func:`dataset_sequences` turns a :class:`~kalmanbc.data.Dataset` into filter inputs: z_k the
observed (non-constant) channels, u_k = one-hot(a_{k-1}) (zeros at an episode's first step, as
the DKF's control input); :func:`fit_dataset` fits them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from kalmanbc._io import atomic_write_json, read_json, reading
from kalmanbc.core.checks import check_positive_int
from kalmanbc.dynamics.cholesky import covariance, params_from_covariance
from kalmanbc.filters import torchkf

__all__ = [
    "MODEL_FORMAT",
    "LinearGaussianModel",
    "SysIdResult",
    "dataset_sequences",
    "fit_dataset",
    "fit_lgssm",
    "initial_model",
    "observed_channels",
]

MODEL_FORMAT = "kalmanbc.lgssm"


def _f64(name: str, a: Any, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite entries")
    return arr


@dataclass
class LinearGaussianModel:
    """A linear-Gaussian state-space model (module docstring), float64 numpy arrays.

    F (n, n), H (m, n), Q (n, n), R (m, m), x0 (n,), P0 (n, n), B (n, k) or None.
    ``channels``: which entries of a dataset's observation vector z holds (``None``: all).
    """

    F: np.ndarray
    H: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    x0: np.ndarray
    P0: np.ndarray
    B: np.ndarray | None = None
    channels: list[int] | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        F = np.asarray(self.F, dtype=np.float64)
        if F.ndim != 2 or F.shape[0] != F.shape[1]:
            raise ValueError(f"F: expected shape (n, n), got {F.shape}")
        n = F.shape[0]
        H = np.asarray(self.H, dtype=np.float64)
        if H.ndim != 2 or H.shape[1] != n:
            raise ValueError(f"H: expected shape (m, {n}), got {H.shape}")
        m = H.shape[0]
        self.F, self.H = _f64("F", F, (n, n)), _f64("H", H, (m, n))
        self.Q, self.R = _f64("Q", self.Q, (n, n)), _f64("R", self.R, (m, m))
        self.x0, self.P0 = _f64("x0", self.x0, (n,)), _f64("P0", self.P0, (n, n))
        for name in ("Q", "R", "P0"):
            C = getattr(self, name)
            if not np.allclose(C, C.T, rtol=1e-10, atol=1e-12) or np.linalg.eigvalsh(C)[0] <= 0:
                raise ValueError(f"{name}: expected a symmetric positive definite matrix")
        if self.B is not None:
            B = np.asarray(self.B, dtype=np.float64)
            if B.ndim != 2 or B.shape[0] != n:
                raise ValueError(f"B: expected shape ({n}, k), got {B.shape}")
            self.B = _f64("B", B, B.shape)
        if self.channels is not None:
            self.channels = [int(c) for c in self.channels]
            if len(self.channels) != m:
                raise ValueError(f"channels: expected {m} indices, got {self.channels}")

    @property
    def n(self) -> int:
        return int(self.F.shape[0])

    @property
    def m(self) -> int:
        return int(self.H.shape[0])

    @property
    def k(self) -> int:
        return 0 if self.B is None else int(self.B.shape[1])

    # ------------------------------------------------------------------ filtering
    def filter(
        self, zs: np.ndarray | Tensor, us: np.ndarray | Tensor | None = None
    ) -> torchkf.FilterResult:
        """The torch filter (float64, no autograd) over zs (..., T, m), us (..., T, k).

        A NaN row of zs (padding, a missing observation) is predicted but not updated.
        """
        zs_t = torch.as_tensor(np.asarray(zs, dtype=np.float64))
        if zs_t.dim() < 2 or zs_t.shape[-1] != self.m:
            raise ValueError(f"zs: expected shape (..., T, {self.m}), got {tuple(zs_t.shape)}")
        if (us is None) != (self.B is None):
            want = f"(..., T, {self.k}) controls" if self.B is not None else "None"
            got = "None" if us is None else "controls"
            raise ValueError(f"us: expected {want} for this model, got {got}")
        us_t = None if us is None else torch.as_tensor(np.asarray(us, dtype=np.float64))
        if us_t is not None and us_t.shape != (*zs_t.shape[:-1], self.k):
            raise ValueError(
                f"us: expected shape {(*zs_t.shape[:-1], self.k)}, got {tuple(us_t.shape)}"
            )
        t = {k: torch.as_tensor(v) for k, v in self._arrays().items()}
        with torch.no_grad():
            return torchkf.kalman_filter(
                zs_t, t["F"], t["H"], t["Q"], t["R"], t["x0"], t["P0"], B=t.get("B"), us=us_t
            )

    def log_likelihood(self, zs: np.ndarray, us: np.ndarray | None = None) -> float:
        """Σ log p(z_k | z_<k) over every sequence of zs (..., T, m)."""
        return float(self.filter(zs, us).log_likelihood.sum())

    def simulate(
        self,
        T: int,
        batch: int,
        seed: int,
        us: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Draw (xs (batch, T, n), zs (batch, T, m)) from the model; us (batch, T, k)."""
        if not isinstance(T, int) or T < 1 or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"T, batch: expected positive ints, got T={T!r}, batch={batch!r}")
        if (us is None) != (self.B is None):
            raise ValueError("us: expected controls exactly when the model has a B")
        if us is not None and np.shape(us) != (batch, T, self.k):
            raise ValueError(f"us: expected shape {(batch, T, self.k)}, got {np.shape(us)}")
        rng = np.random.default_rng(seed)
        Lq, Lr, Lp = (np.linalg.cholesky(C) for C in (self.Q, self.R, self.P0))
        x = self.x0 + rng.standard_normal((batch, self.n)) @ Lp.T
        xs = np.empty((batch, T, self.n))
        zs = np.empty((batch, T, self.m))
        for k in range(T):
            x = x @ self.F.T + rng.standard_normal((batch, self.n)) @ Lq.T
            if us is not None:
                x = x + np.asarray(us[:, k], dtype=np.float64) @ self.B.T
            xs[:, k] = x
            zs[:, k] = x @ self.H.T + rng.standard_normal((batch, self.m)) @ Lr.T
        return xs, zs

    # ------------------------------------------------------------------ invariants
    def steady_state(self, tol: float = 1e-12, max_steps: int = 100_000) -> dict[str, np.ndarray]:
        """The Riccati recursion's fixed point: prior covariance P⁻∞, S∞ = H P⁻∞ Hᵀ + R and the
        prior-form gain F K∞ (K∞ = P⁻∞ Hᵀ S∞⁻¹), iterated from P0 by the filter's own step
        (:func:`kalmanbc.filters.torchkf.steady_state`, float64; it warns when the recursion
        does not converge in ``max_steps`` steps)."""
        t = {k: torch.as_tensor(v, dtype=torch.float64) for k, v in self._arrays().items()}
        with torch.no_grad():
            ss = torchkf.steady_state(t["F"], t["H"], t["Q"], t["R"], t["P0"], tol, max_steps)
        return {"P_prior": ss.P_prior.numpy(), "S": ss.S.numpy(), "FK": self.F @ ss.K.numpy()}

    def invariants(self, lags: int = 5) -> dict[str, np.ndarray]:
        """Quantities unchanged by any similarity transform of the state.

        ``eig_F`` (n,) complex, sorted by (real, imaginary part); ``S`` (m, m) the steady-state
        innovation covariance; ``markov_B`` (lags, m, k) H Fʲ B (the response of z_{i+j} to
        u_i), absent without B; ``markov_K`` (lags, m, m) H Fʲ (F K∞) (the innovation form's).
        """
        eig = np.linalg.eigvals(self.F)
        out: dict[str, np.ndarray] = {"eig_F": eig[np.lexsort((eig.imag, eig.real))]}
        ss = self.steady_state()
        out["S"] = ss["S"]
        powers = [np.eye(self.n)]
        for _ in range(lags - 1):
            powers.append(powers[-1] @ self.F)
        if self.B is not None:
            out["markov_B"] = np.stack([self.H @ Fj @ self.B for Fj in powers])
        out["markov_K"] = np.stack([self.H @ Fj @ ss["FK"] for Fj in powers])
        return out

    # ------------------------------------------------------------------ files
    def _arrays(self) -> dict[str, np.ndarray]:
        out = {"F": self.F, "H": self.H, "Q": self.Q, "R": self.R, "x0": self.x0, "P0": self.P0}
        if self.B is not None:
            out["B"] = self.B
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": MODEL_FORMAT,
            **{k: v.tolist() for k, v in self._arrays().items()},
            "channels": self.channels,
            "metadata": self.metadata,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LinearGaussianModel:
        if not isinstance(d, dict) or d.get("format") != MODEL_FORMAT:
            raise ValueError(f"model: expected a dict with format {MODEL_FORMAT!r}")
        return cls(
            **{k: np.asarray(d[k]) for k in ("F", "H", "Q", "R", "x0", "P0")},
            B=None if d.get("B") is None else np.asarray(d["B"]),
            channels=d.get("channels"),
            metadata=dict(d.get("metadata") or {}),
        )

    def save(self, path: str | Path) -> None:
        """Write the model as JSON, atomically."""
        atomic_write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> LinearGaussianModel:
        path = Path(path)
        d = read_json(path, dict, "kalmanbc monitor model file")
        with reading(path, "kalmanbc monitor model file"):
            return cls.from_dict(d)


# --------------------------------------------------------------------------- fitting
class _Params(nn.Module):
    """The free parameters: F, H, B, x0 and the Cholesky parameters of Q, R and P0."""

    def __init__(self, init: LinearGaussianModel, min_eigenvalue: float) -> None:
        super().__init__()
        self.eps = min_eigenvalue
        self.n, self.m = init.n, init.m
        t = {k: torch.as_tensor(v, dtype=torch.float64) for k, v in init._arrays().items()}
        self.F = nn.Parameter(t["F"].clone())
        self.H = nn.Parameter(t["H"].clone())
        self.x0 = nn.Parameter(t["x0"].clone())
        self.B = nn.Parameter(t["B"].clone()) if "B" in t else None
        eye_n = torch.eye(self.n, dtype=torch.float64)
        eye_m = torch.eye(self.m, dtype=torch.float64)

        # params_from_covariance needs C > ε I; the initial covariances are raised to be so.
        def theta(C: Tensor, eye: Tensor) -> nn.Parameter:
            return nn.Parameter(params_from_covariance(C + 2 * self.eps * eye, False, self.eps))

        self.q, self.r, self.p0 = theta(t["Q"], eye_n), theta(t["R"], eye_m), theta(t["P0"], eye_n)

    def covariances(self) -> tuple[Tensor, Tensor, Tensor]:
        return (
            covariance(self.q, self.n, False, self.eps),
            covariance(self.r, self.m, False, self.eps),
            covariance(self.p0, self.n, False, self.eps),
        )

    def log_likelihood(self, zs: Tensor, us: Tensor | None, mask: Tensor | None) -> Tensor:
        Q, R, P0 = self.covariances()
        res = torchkf.kalman_filter(
            zs, self.F, self.H, Q, R, self.x0, P0, B=self.B, us=us, mask=mask, validate=False
        )
        return res.log_likelihood.sum()

    def model(self, scale: np.ndarray) -> LinearGaussianModel:
        """The model in the data's units: H <- D H, R <- D R D with D = diag(scale)."""
        with torch.no_grad():
            Q, R, P0 = (c.numpy().copy() for c in self.covariances())
            D = np.diag(scale)
            return LinearGaussianModel(
                F=self.F.numpy().copy(),
                H=D @ self.H.numpy(),
                Q=Q,
                R=D @ R @ D,
                x0=self.x0.numpy().copy(),
                P0=P0,
                B=None if self.B is None else self.B.numpy().copy(),
            )


@dataclass
class SysIdResult:
    """The outcome of :func:`fit_lgssm`.

    ``log_likelihood``: Σ log p(z_k | z_<k) of the fitted model on the training sequences (data
    units); ``per_observation``: the same divided by the number of observed vectors;
    ``history``: the per-observation log-likelihood after every optimiser step, in the same data
    units (its last value is ``per_observation`` up to round-off), as are the progress lines and
    ``restarts``, each restart's final value.
    """

    model: LinearGaussianModel
    log_likelihood: float
    per_observation: float
    history: list[float]
    iterations: int
    seconds: float
    restarts: list[float]


def _check_sequences(
    zs: np.ndarray | Tensor, us: np.ndarray | Tensor | None
) -> tuple[Tensor, Tensor | None, Tensor | None]:
    z = torch.as_tensor(np.asarray(zs, dtype=np.float64))
    if z.dim() != 3 or z.shape[1] < 2 or z.shape[2] < 1:
        raise ValueError(f"zs: expected shape (E, T, m) with T >= 2, got {tuple(z.shape)}")
    if bool(torch.isinf(z).any()):
        raise ValueError("zs: expected finite values (NaN marks a missing or padded step)")
    nan = torch.isnan(z)
    if bool((nan.any(-1) != nan.all(-1)).any()):
        raise ValueError("zs: expected a step to be either fully observed or fully NaN")
    mask = None if not bool(nan.any()) else ~nan.any(-1)
    if mask is not None and int(mask.sum()) < 2:
        raise ValueError("zs: expected at least 2 observed steps")
    u = None
    if us is not None:
        u = torch.as_tensor(np.asarray(us, dtype=np.float64))
        if u.dim() != 3 or u.shape[:2] != z.shape[:2]:
            raise ValueError(
                f"us: expected shape ({z.shape[0]}, {z.shape[1]}, k), got {tuple(u.shape)}"
            )
        if not bool(torch.isfinite(u).all()):
            raise ValueError("us: expected finite values")
    return z, u, mask


def initial_model(
    m: int,
    n: int,
    k: int = 0,
    seed: int = 0,
    spectral_radius: float = 0.9,
) -> LinearGaussianModel:
    """A seeded starting point for unit-variance observations.

    F = ρ · a random orthogonal matrix (|λ| = ρ: stable and not degenerate), H with N(0, 1/n)
    entries, B with N(0, 0.1²) entries, Q = 0.1 I, R = 0.5 I, x0 = 0, P0 = I.
    """
    rng = np.random.default_rng(seed)
    A, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return LinearGaussianModel(
        F=spectral_radius * A,
        H=rng.standard_normal((m, n)) / math.sqrt(n),
        Q=0.1 * np.eye(n),
        R=0.5 * np.eye(m),
        x0=np.zeros(n),
        P0=np.eye(n),
        B=None if k == 0 else 0.1 * rng.standard_normal((n, k)),
    )


def fit_lgssm(
    zs: np.ndarray | Tensor,
    state_dim: int,
    us: np.ndarray | Tensor | None = None,
    *,
    seed: int = 0,
    restarts: int = 1,
    method: str = "lbfgs",
    iterations: int = 100,
    lr: float = 1.0,
    init: LinearGaussianModel | None = None,
    min_eigenvalue: float = 1e-6,
    tol: float = 1e-9,
    log: Callable[[str], None] | None = None,
) -> SysIdResult:
    """Fit (F, H, B, x0, Q, R, P0) to zs (E, T, m) (and us (E, T, k)) by maximum likelihood.

    The objective is the mean log-likelihood per observed vector (NaN rows are padding) of the
    torch Kalman filter. ``method``: ``"lbfgs"`` (``iterations`` outer steps of up to 20
    evaluations each, strong-Wolfe line search, ``lr`` its step) or ``"adam"`` (``iterations``
    steps at ``lr``). ``restarts`` seeded starts (seed, seed + 1, ...; :func:`initial_model`) are
    run and the best kept; ``init`` (in data units) replaces the first. It stops when an outer
    step improves the objective by less than ``tol``. ``log`` receives a progress line per step.
    """
    if method not in ("lbfgs", "adam"):
        raise ValueError(f"method: expected 'lbfgs' or 'adam', got {method!r}")
    for name, v in (("state_dim", state_dim), ("restarts", restarts), ("iterations", iterations)):
        check_positive_int(name, v)
    if not lr > 0:
        raise ValueError(f"lr: expected > 0, got {lr!r}")
    z, u, mask = _check_sequences(zs, us)
    m = z.shape[-1]
    k = 0 if u is None else u.shape[-1]
    if init is not None and (init.n, init.m, init.k) != (state_dim, m, k):
        raise ValueError(
            f"init: expected n={state_dim}, m={m}, k={k}, got n={init.n}, m={init.m}, k={init.k}"
        )
    # Per-channel scale of the observations (their std over observed steps): fitted in units
    # where every channel has variance 1, mapped back exactly at the end.
    flat = z.reshape(-1, m)
    flat = flat[~torch.isnan(flat).any(-1)]
    scale = flat.std(0).numpy()
    if np.any(scale <= 0):
        raise ValueError(
            f"zs: expected every channel to vary, channel(s) {np.flatnonzero(scale <= 0).tolist()}"
            " are constant (drop them)"
        )
    zs_scaled = z / torch.as_tensor(scale)
    n_obs = float(z.shape[0] * z.shape[1] if mask is None else int(mask.sum()))
    # The optimiser sees the scaled observations z / s, whose density per observed vector is
    # that of z times Π s_i: log p(z) = log p(z / s) - Σ log s_i. Every figure reported (the
    # history, the progress lines, the result) is in data units, so a user sees one figure,
    # not a scaled one during the fit and a data-units one at its end.
    to_data_units = -float(np.log(scale).sum())
    Dinv = np.diag(1.0 / scale)

    t_start = time.perf_counter()
    best: tuple[float, _Params, list[float], int] | None = None
    finals: list[float] = []
    for r in range(restarts):
        if r == 0 and init is not None:
            start = LinearGaussianModel(
                F=init.F,
                H=Dinv @ init.H,
                Q=init.Q,
                R=Dinv @ init.R @ Dinv,
                x0=init.x0,
                P0=init.P0,
                B=init.B,
            )
        else:
            start = initial_model(m, state_dim, k, seed=seed + r)
        params = _Params(start, min_eigenvalue)
        history = _optimise(
            params, zs_scaled, u, mask, n_obs, method, iterations, lr, tol, log, r, to_data_units
        )
        steps = len(history)
        finals.append(history[-1] if history else -math.inf)
        if best is None or finals[-1] > best[0]:
            best = (finals[-1], params, history, steps)
    assert best is not None
    _, params, history, steps = best
    model = params.model(scale)
    ll = model.log_likelihood(z.numpy(), None if u is None else u.numpy())
    return SysIdResult(
        model=model,
        log_likelihood=ll,
        per_observation=ll / n_obs,
        history=history,
        iterations=steps,
        seconds=time.perf_counter() - t_start,
        restarts=finals,
    )


def _optimise(
    params: _Params,
    zs: Tensor,
    us: Tensor | None,
    mask: Tensor | None,
    n_obs: float,
    method: str,
    iterations: int,
    lr: float,
    tol: float,
    log: Callable[[str], None] | None,
    restart: int,
    offset: float = 0.0,
) -> list[float]:
    """Maximise the mean log-likelihood per observation; its value after every step, plus
    ``offset`` (what turns the scaled observations' figure into the data's)."""

    def objective() -> Tensor:
        return -params.log_likelihood(zs, us, mask) / n_obs

    if method == "lbfgs":
        opt: torch.optim.Optimizer = torch.optim.LBFGS(
            params.parameters(),
            lr=lr,
            max_iter=20,
            history_size=20,
            line_search_fn="strong_wolfe",
            tolerance_change=tol,
        )
    else:
        opt = torch.optim.Adam(params.parameters(), lr=lr)

    def closure() -> Tensor:
        opt.zero_grad()
        loss = objective()
        if not torch.isfinite(loss):
            # A line-search probe left the region where the filter is finite: repel it.
            return loss.new_tensor(1e10)
        loss.backward()
        return loss

    history: list[float] = []
    prev = math.inf
    for step in range(1, iterations + 1):
        if method == "lbfgs":
            opt.step(closure)
            with torch.no_grad():
                value = float(objective())
        else:
            value = float(closure().detach())
            opt.step()
        history.append(offset - value)
        if log is not None:
            log(f"restart {restart} step {step}: log-likelihood per observation {history[-1]:.6f}")
        if not math.isfinite(value) or (method == "lbfgs" and prev - value < tol):
            break
        prev = value
    return history


# --------------------------------------------------------------------------- datasets
def observed_channels(obs: np.ndarray) -> list[int]:
    """The entries of obs (N, d) that vary (a masked entry is constant 0)."""
    obs = np.asarray(obs)
    return [int(i) for i in np.flatnonzero(obs.std(0) > 0)]


def dataset_sequences(
    ds: Any,
    channels: Sequence[int] | None = None,
    control: bool = True,
    max_steps: int | None = None,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """(zs (E, T, m) NaN-padded, us (E, T, A) or None, lengths (E,)) of a dataset.

    z_k = obs_k[channels] (default :func:`observed_channels`); u_k = one-hot(action_{k-1}),
    zeros at an episode's first step (and at padding); T the longest episode, or ``max_steps``.
    """
    obs = np.asarray(ds.obs, dtype=np.float64)
    chans = observed_channels(obs) if channels is None else [int(c) for c in channels]
    if not chans or min(chans) < 0 or max(chans) >= obs.shape[1]:
        raise ValueError(f"channels: expected indices in [0, {obs.shape[1]}), got {chans}")
    lengths = ds.episode_lengths
    starts = ds.episode_starts
    T = int(lengths.max()) if max_steps is None else int(max_steps)
    if T < 2:
        raise ValueError(f"max_steps: expected >= 2, got {T}")
    E = len(lengths)
    if control:
        ds.require_discrete("dataset", "the control input u = one-hot(a) (drop it: --no-control)")
    zs = np.full((E, T, len(chans)), np.nan)
    us = np.zeros((E, T, int(ds.n_actions))) if control else None
    used = np.minimum(lengths, T)
    for e in range(E):
        s, L = int(starts[e]), int(used[e])
        zs[e, :L] = obs[s : s + L][:, chans]
        if us is not None and L > 1:
            us[e, np.arange(1, L), ds.action[s : s + L - 1]] = 1.0
    return zs, us, used


def fit_dataset(
    ds: Any,
    state_dim: int,
    channels: Sequence[int] | None = None,
    control: bool = True,
    max_steps: int | None = None,
    **kwargs: Any,
) -> SysIdResult:
    """:func:`fit_lgssm` on :func:`dataset_sequences` of ``ds``; the model records its channels,
    the dataset's env id and wrappers."""
    zs, us, _ = dataset_sequences(ds, channels, control, max_steps)
    chans = observed_channels(ds.obs) if channels is None else [int(c) for c in channels]
    res = fit_lgssm(zs, state_dim, us, **kwargs)
    res.model.channels = chans
    res.model.metadata = {
        "env_id": ds.metadata.get("env_id"),
        "wrappers": ds.metadata.get("wrappers"),
        "episodes": int(ds.n_episodes),
        "control": bool(control),
        "max_steps": max_steps,
        "log_likelihood_per_observation": res.per_observation,
    }
    return res
