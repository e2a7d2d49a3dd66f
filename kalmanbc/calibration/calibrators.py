"""Calibrators: per-decision temperatures fitted on the validation split by NLL.

Every calibrator divides decision i's logits by a temperature T_i > 0 that may depend on the
decision's features::

    z̃_i = z_i / T_i,        p̃_i = softmax(z̃_i)                 logits z (N, A), T (N,)

so it never changes the greedy action argmax_k z_ik, only the confidence (and so does the one
calibrator that is not a temperature, ``isotonic``). The temperatures:

``raw`` (:class:`IdentityCalibrator`)
    T_i = 1.
``temperature`` (:class:`TemperatureCalibrator`)
    T_i = T, one global temperature (Guo et al., 2017), fitted by
    :func:`kalmanbc.calibration.metrics.fit_temperature`.
``position`` (:class:`PositionCalibrator`)
    T_i = T_{b(t_i)} with b(t) = min(t, L): one temperature per step-in-episode t < L (a window
    of the policy's context length L that starts at t = 0 holds L - 1 - t padding steps) and one
    for every t ≥ L (a full window). For a streaming policy L is a chosen number of buckets. The
    NLL is a sum over buckets, so each bucket's temperature is the bucket's own
    :func:`fit_temperature`; a bucket with fewer than ``min_count`` validation decisions takes the
    global temperature instead (a temperature fitted on a handful of decisions would be noise).
``uncertainty`` (:class:`UncertaintyCalibrator`)
    T_i = exp(a + b u_i), with u_i = (g(f_i) - μ) / σ a per-decision feature of the filter's
    uncertainty at the decision (``logdet_P`` or ``trace_P``: log det or trace of the filtered
    covariance P the head acts on; ``logdet_S``: log det of the innovation covariance S; g = log
    for a feature that is not already a logarithm), standardised with the validation split's
    mean μ and standard deviation σ, and clipped to the validation split's range of u so that the
    temperature never extrapolates. (a, b) minimise the validation NLL by L-BFGS-B from
    (log T_global, 0), with the analytic gradient (deterministic: no random start).

``isotonic`` (:class:`IsotonicCalibrator`)
    Not a temperature: the top-1 confidence through a non-decreasing map fitted on validation
    (isotonic regression of correctness on confidence), the greedy action unchanged. The most
    flexible candidate, listed last, so the one-standard-error rule below keeps a temperature
    wherever one suffices.

Features enter as a mapping of name to ``(N,)`` arrays (:mod:`kalmanbc.calibration.features`):
``"t"`` (the step in the episode, an int ≥ 0) and the uncertainty names. Which calibrator a run
keeps is :func:`kalmanbc.calibration.selection.select_calibrator`'s choice.

Every calibrator serialises to JSON (``to_dict`` with a ``kind`` field;
:func:`calibrator_from_dict` reads it back); :mod:`kalmanbc.calibration.selection` writes and
reads a run directory's ``calibrator.json``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np
from scipy.optimize import minimize
from scipy.special import log_softmax, softmax

from kalmanbc.calibration.features import STEP_FEATURE, feature_values, step_values
from kalmanbc.calibration.metrics import fit_temperature, negative_log_likelihood
from kalmanbc.core.checks import check_int, check_logits_labels, check_number, to_numpy

DEFAULT_MIN_COUNT = 50
# Bounds of the fitted parameters: T within [1e-2, 1e2] as for the global temperature; the slope
# b of log T in standard deviations of u, so |b| ≤ 5 already spans e^±10 over ±2 σ.
_LOG_T_BOUNDS = (math.log(1e-2), math.log(1e2))
_SLOPE_BOUNDS = (-5.0, 5.0)

__all__ = [
    "DEFAULT_MIN_COUNT",
    "Calibrator",
    "IdentityCalibrator",
    "IsotonicCalibrator",
    "PositionCalibrator",
    "TemperatureCalibrator",
    "UncertaintyCalibrator",
    "calibrator_from_dict",
]


# --------------------------------------------------------------------------- helpers
def isotonic_fit(y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The non-decreasing g ``(N,)`` that minimises Σ_i w_i (g_i - y_i)², for y, w ``(N,)``
    (w > 0), by pool-adjacent-violators: each point joins the block before it while that block's
    weighted mean is above its own, and a block's value is its weighted mean.
    """
    means: list[float] = []
    weights: list[float] = []
    sizes: list[int] = []
    for yi, wi in zip(
        np.asarray(y, dtype=np.float64), np.asarray(w, dtype=np.float64), strict=True
    ):
        m, wt, n = float(yi), float(wi), 1
        while means and means[-1] > m:
            m0, w0, n0 = means.pop(), weights.pop(), sizes.pop()
            m, wt, n = (m0 * w0 + m * wt) / (w0 + wt), w0 + wt, n0 + n
        means.append(m)
        weights.append(wt)
        sizes.append(n)
    return np.repeat(np.asarray(means), sizes)


def _n_rows(logits: Any) -> int:
    z = to_numpy(logits, "logits")
    if z.ndim != 2 or z.shape[0] < 1 or z.shape[1] < 2:
        raise ValueError(f"logits: expected shape (N, A) with N >= 1 and A >= 2, got {z.shape}")
    return int(z.shape[0])


def _scaled_nll(z: np.ndarray, y: np.ndarray, log_t: np.ndarray) -> float:
    """Mean NLL of ``z_i / exp(log_t_i)``."""
    return negative_log_likelihood(z * np.exp(-log_t)[:, None], y)


def _nll_terms(z: np.ndarray, y: np.ndarray, log_t: np.ndarray) -> np.ndarray:
    """Per-decision NLL ``-log softmax(z_i / T_i)_{y_i}`` ``(N,)``."""
    logp = log_softmax(z * np.exp(-log_t)[:, None], axis=1)
    return -logp[np.arange(len(y)), y]


# --------------------------------------------------------------------------- calibrators
class Calibrator:
    """Base class: ``temperatures(features, n)`` gives T ``(N,)``; calling it scales logits."""

    kind: ClassVar[str] = ""
    #: names of the features :meth:`temperatures` reads.
    required_features: tuple[str, ...] = ()

    @property
    def n_parameters(self) -> int:
        """The number of fitted parameters."""
        raise NotImplementedError

    def log_temperatures(self, features: Mapping[str, Any] | None, n: int) -> np.ndarray:
        """log T_i ``(n,)`` float64."""
        raise NotImplementedError

    def temperatures(self, features: Mapping[str, Any] | None, n: int) -> np.ndarray:
        """T_i ``(n,)`` float64, > 0."""
        return np.exp(self.log_temperatures(features, n))

    def __call__(self, logits: Any, features: Mapping[str, Any] | None = None) -> Any:
        """Calibrated logits ``z_i / T_i`` ``(N, A)``: a float64 array for numpy input, a tensor
        of the input's dtype and device for torch input."""
        n = _n_rows(logits)
        T = self.temperatures(features, n)
        if hasattr(logits, "detach") and hasattr(logits, "new_tensor"):  # torch, not imported
            return logits / logits.new_tensor(T)[:, None]
        z = np.asarray(logits, dtype=np.float64)
        return z / T[:, None]

    def nll(self, logits: Any, labels: Any, features: Mapping[str, Any] | None = None) -> float:
        """Mean NLL of the calibrated logits against ``labels`` ``(N,)``."""
        z, y = check_logits_labels(logits, labels)
        return _scaled_nll(z, y, self.log_temperatures(features, len(y)))

    def nll_terms(
        self, logits: np.ndarray, labels: np.ndarray, features: Mapping[str, Any] | None = None
    ) -> np.ndarray:
        """Per-decision NLL ``(N,)`` of the calibrated logits (for cross-validation)."""
        return _nll_terms(logits, labels, self.log_temperatures(features, len(labels)))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready parameters with a ``kind`` field; :func:`calibrator_from_dict` inverts it."""
        raise NotImplementedError

    def describe(self) -> str:
        """A short label for tables and plots."""
        return self.kind

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.to_dict()})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Calibrator) and self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]


class IdentityCalibrator(Calibrator):
    """``raw``: T_i = 1, the policy's own confidence."""

    kind = "raw"

    @property
    def n_parameters(self) -> int:
        return 0

    @classmethod
    def fit(
        cls, logits: Any, labels: Any, features: Mapping[str, Any] | None = None
    ) -> IdentityCalibrator:
        check_logits_labels(logits, labels)
        return cls()

    def log_temperatures(self, features: Mapping[str, Any] | None, n: int) -> np.ndarray:
        return np.zeros(n)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> IdentityCalibrator:
        return cls()


class TemperatureCalibrator(Calibrator):
    """``temperature``: one global T_i = T (module docstring)."""

    kind = "temperature"

    def __init__(self, temperature: float) -> None:
        self.temperature = check_number("temperature", temperature)

    @property
    def n_parameters(self) -> int:
        return 1

    @classmethod
    def fit(
        cls, logits: Any, labels: Any, features: Mapping[str, Any] | None = None
    ) -> TemperatureCalibrator:
        return cls(fit_temperature(logits, labels))

    def log_temperatures(self, features: Mapping[str, Any] | None, n: int) -> np.ndarray:
        return np.full(n, math.log(self.temperature))

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "temperature": self.temperature}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TemperatureCalibrator:
        return cls(d["temperature"])

    def describe(self) -> str:
        return f"T = {self.temperature:.3f}"


class PositionCalibrator(Calibrator):
    """``position``: T_i = T_{min(t_i, L)}, L + 1 temperatures (module docstring).

    Args:
        temperatures: ``(L + 1,)``, entry b for step b < L, the last for every step ≥ L.
        counts: validation decisions per bucket ``(L + 1,)`` (for the record).
        fallback: ``(L + 1,)`` bools, True where a bucket took the global temperature.
        global_temperature: the global temperature the small buckets fell back to.
        min_count: the smallest bucket that got its own temperature.
    """

    kind = "position"
    required_features = (STEP_FEATURE,)

    def __init__(
        self,
        temperatures: Sequence[float],
        counts: Sequence[int],
        fallback: Sequence[bool],
        global_temperature: float,
        min_count: int = DEFAULT_MIN_COUNT,
    ) -> None:
        T = [check_number("temperatures", t) for t in temperatures]
        if len(T) < 2:
            raise ValueError(
                f"temperatures: expected L + 1 >= 2 entries (L >= 1 positions), got {len(T)}"
            )
        if len(counts) != len(T) or len(fallback) != len(T):
            raise ValueError(
                f"counts, fallback: expected {len(T)} entries each (one per bucket), got "
                f"{len(counts)} and {len(fallback)}"
            )
        self.temperatures_ = T
        self.counts = [check_int("counts", c, 0) for c in counts]
        self.fallback = [bool(f) for f in fallback]
        self.global_temperature = check_number("global_temperature", global_temperature)
        self.min_count = check_int("min_count", min_count, 1)

    @property
    def n_positions(self) -> int:
        """L: the buckets are t = 0, …, L - 1 and t ≥ L."""
        return len(self.temperatures_) - 1

    @property
    def n_parameters(self) -> int:
        return 1 + sum(not f for f in self.fallback)

    @classmethod
    def fit(
        cls,
        logits: Any,
        labels: Any,
        features: Mapping[str, Any] | None,
        n_positions: int,
        min_count: int = DEFAULT_MIN_COUNT,
    ) -> PositionCalibrator:
        """Fit on validation logits ``(N, A)``, labels ``(N,)`` and ``features["t"]`` ``(N,)``;
        ``n_positions`` = L (the policy's context length, or a number of buckets)."""
        z, y = check_logits_labels(logits, labels)
        L = check_int("n_positions", n_positions, 1)
        min_count = check_int("min_count", min_count, 1)
        b = np.minimum(step_values(features, len(y)), L)
        t_global = fit_temperature(z, y)
        counts = np.bincount(b, minlength=L + 1)
        temps, fallback = [], []
        for k in range(L + 1):
            small = counts[k] < min_count
            temps.append(t_global if small else fit_temperature(z[b == k], y[b == k]))
            fallback.append(bool(small))
        return cls(temps, counts.tolist(), fallback, t_global, min_count)

    def log_temperatures(self, features: Mapping[str, Any] | None, n: int) -> np.ndarray:
        b = np.minimum(step_values(features, n), self.n_positions)
        return np.log(np.asarray(self.temperatures_))[b]

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "temperatures": list(self.temperatures_),
            "counts": list(self.counts),
            "fallback": list(self.fallback),
            "global_temperature": self.global_temperature,
            "min_count": self.min_count,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PositionCalibrator:
        return cls(
            d["temperatures"], d["counts"], d["fallback"], d["global_temperature"], d["min_count"]
        )

    def describe(self) -> str:
        return f"T per position (L = {self.n_positions})"


class UncertaintyCalibrator(Calibrator):
    """``uncertainty``: T_i = exp(a + b u_i), u the standardised, clipped feature.

    Args:
        feature: the feature's name (``logdet_S``, ``trace_P``, …).
        transform: ``"identity"`` or ``"log"``: g in u = (g(f) - mean) / std.
        mean, std: the validation split's mean and standard deviation of g(f).
        u_min, u_max: the validation split's range of u (applied u is clipped to it).
        a, b: the fitted intercept and slope of log T.
    """

    kind = "uncertainty"
    TRANSFORMS = ("identity", "log")

    def __init__(
        self,
        feature: str,
        transform: str,
        mean: float,
        std: float,
        u_min: float,
        u_max: float,
        a: float,
        b: float,
    ) -> None:
        if not isinstance(feature, str) or not feature:
            raise ValueError(f"feature: expected a feature name, got {feature!r}")
        if transform not in self.TRANSFORMS:
            raise ValueError(f"transform: expected one of {self.TRANSFORMS}, got {transform!r}")
        vals = {"mean": mean, "u_min": u_min, "u_max": u_max, "a": a, "b": b}
        for name, v in vals.items():
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise ValueError(f"{name}: expected a finite number, got {v!r}")
            if not math.isfinite(float(v)):
                raise ValueError(f"{name}: expected a finite number, got {v!r}")
        if float(u_min) > float(u_max):
            raise ValueError(f"u_min, u_max: expected u_min <= u_max, got {u_min} > {u_max}")
        self.feature = feature
        self.transform = transform
        self.mean = float(mean)
        self.std = check_number("std", std)
        self.u_min, self.u_max = float(u_min), float(u_max)
        self.a, self.b = float(a), float(b)
        self.required_features = (feature,)

    @property
    def n_parameters(self) -> int:
        return 2

    @staticmethod
    def default_transform(feature: str) -> str:
        """``identity`` for a feature that is already a logarithm (``log…``), else ``log``."""
        return "identity" if feature.startswith("log") else "log"

    def _g(self, f: np.ndarray) -> np.ndarray:
        if self.transform == "identity":
            return f
        if (f <= 0).any():
            raise ValueError(
                f"features[{self.feature!r}]: expected values > 0 for the log transform, got "
                f"min {f.min()}"
            )
        return np.log(f)

    def standardised(self, features: Mapping[str, Any] | None, n: int) -> np.ndarray:
        """u_i ``(n,)``, clipped to the validation range."""
        g = self._g(feature_values(features, self.feature, n))
        return np.clip((g - self.mean) / self.std, self.u_min, self.u_max)

    @classmethod
    def fit(
        cls,
        logits: Any,
        labels: Any,
        features: Mapping[str, Any] | None,
        feature: str,
        transform: str | None = None,
    ) -> UncertaintyCalibrator:
        """Fit (a, b) by L-BFGS-B on validation logits ``(N, A)``, labels ``(N,)`` and
        ``features[feature]`` ``(N,)``.

        With β_i = 1/T_i = exp(-(a + b u_i)), NLL_i = logsumexp(β_i z_i) - β_i z_{i,y_i} and
        ∂NLL_i/∂β_i = Σ_k p̃_ik z_ik - z_{i,y_i}, so ∂NLL_i/∂a = -β_i ∂NLL_i/∂β_i and
        ∂NLL_i/∂b = -β_i u_i ∂NLL_i/∂β_i.
        """
        z, y = check_logits_labels(logits, labels)
        n = len(y)
        if not isinstance(feature, str):
            raise ValueError(f"feature: expected a feature name, got {feature!r}")
        transform = cls.default_transform(feature) if transform is None else transform
        probe = cls(feature, transform, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0)  # checks, transform
        g = probe._g(feature_values(features, feature, n))
        mean = float(g.mean())
        std = float(g.std())
        # A constant feature carries no information: b is then unidentifiable; keep b = 0.
        constant = not std > 1e-12 * max(1.0, abs(mean))
        std = 1.0 if constant else std
        u = (g - mean) / std
        # Subtracting each row's max changes no softmax and keeps exp() finite.
        z = z - z.max(axis=1, keepdims=True)
        zy = z[np.arange(n), y]
        # exp(β·(-inf))·(-inf) is 0 in the limit (numpy says NaN): zero those entries once.
        z_grad = np.where(np.isneginf(z), 0.0, z)
        a0 = math.log(fit_temperature(z, y))

        def f_and_grad(theta: np.ndarray) -> tuple[float, np.ndarray]:
            beta = np.exp(-(theta[0] + theta[1] * u))
            # Each row of β z has max 0 (z is max-shifted), so Σ_k exp(β z_ik) ∈ [1, A].
            e = np.exp(z * beta[:, None])
            total = e.sum(axis=1)
            nll = np.mean(np.log(total) - beta * zy)
            dbeta = (e * z_grad).sum(axis=1) / total - zy
            g_a = -(beta * dbeta).mean()
            g_b = -(beta * u * dbeta).mean()
            return float(nll), np.array([g_a, 0.0 if constant else g_b])

        res = minimize(
            f_and_grad,
            np.array([a0, 0.0]),
            jac=True,
            method="L-BFGS-B",
            bounds=[_LOG_T_BOUNDS, (0.0, 0.0) if constant else _SLOPE_BOUNDS],
            options={"maxiter": 500, "ftol": 1e-12, "gtol": 1e-9},
        )
        a, b = (float(v) for v in res.x)
        return cls(feature, transform, mean, std, float(u.min()), float(u.max()), a, b)

    def log_temperatures(self, features: Mapping[str, Any] | None, n: int) -> np.ndarray:
        return self.a + self.b * self.standardised(features, n)

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "feature": self.feature,
            "transform": self.transform,
            "mean": self.mean,
            "std": self.std,
            "u_min": self.u_min,
            "u_max": self.u_max,
            "a": self.a,
            "b": self.b,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> UncertaintyCalibrator:
        return cls(
            d["feature"],
            d["transform"],
            d["mean"],
            d["std"],
            d["u_min"],
            d["u_max"],
            d["a"],
            d["b"],
        )

    def describe(self) -> str:
        return f"T(u), u = {self.feature}"


class IsotonicCalibrator(Calibrator):
    """``isotonic``: the top-1 confidence through a non-decreasing map g fitted on validation.

    With c_i = max_k softmax(z_i)_k and k_i = argmax_k z_ik::

        p̃_i,k_i = clip(g(c_i), 1/A + ε, 1 - ε),   p̃_i,k = (1 - p̃_i,k_i) / (A - 1)  (k ≠ k_i)

    g is the isotonic (pool-adjacent-violators) regression of the validation decisions'
    correctness on their confidence, decisions of equal confidence pooled first, stored as the
    breakpoints of its piecewise-constant blocks and interpolated linearly between them. It is
    not a temperature: it reshapes the confidence where one scale cannot, e.g. a linear head's
    logit that grows with the distance from the decision boundary while the expert's action is
    certain beyond a short distance.
    The greedy action is unchanged (p̃ of k_i stays the largest).

    Args:
        x, y: the breakpoints (non-decreasing ``x`` in [0, 1], non-decreasing ``y``).
        n_actions: A.
    """

    kind = "isotonic"
    EPS = 1e-6

    def __init__(self, x: Sequence[float], y: Sequence[float], n_actions: int) -> None:
        xs, ys = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        if xs.ndim != 1 or xs.shape != ys.shape or xs.size < 1:
            raise ValueError(
                f"x, y: expected two 1-d arrays of the same length >= 1, got {xs.shape}, {ys.shape}"
            )
        if not (np.isfinite(xs).all() and np.isfinite(ys).all()):
            raise ValueError("x, y: expected finite breakpoints")
        if (np.diff(xs) < 0).any() or (np.diff(ys) < -1e-12).any():
            raise ValueError("x, y: expected non-decreasing breakpoints")
        self.x, self.y = xs, ys
        self.n_actions = check_int("n_actions", n_actions, 2)

    @property
    def n_parameters(self) -> int:
        return int(2 * self.x.size)

    @classmethod
    def fit(
        cls, logits: Any, labels: Any, features: Mapping[str, Any] | None = None
    ) -> IsotonicCalibrator:
        z, y = check_logits_labels(logits, labels)
        conf = softmax(z, axis=1).max(1)
        correct = (z.argmax(1) == y).astype(np.float64)
        # Decisions of equal confidence are one point, their mean correctness weighted by their
        # number, so that the map does not depend on the order of the decisions.
        c, inverse, counts = np.unique(conf, return_inverse=True, return_counts=True)
        g = isotonic_fit(np.bincount(inverse, weights=correct) / counts, counts)
        # Keep each constant block's first and last point: the map, without one knot per row.
        change = np.flatnonzero(np.diff(g) != 0)
        keep = np.unique(np.concatenate([[0, len(g) - 1], change, change + 1]))
        return cls(c[keep], g[keep], z.shape[1])

    def log_probabilities(self, logits: np.ndarray) -> np.ndarray:
        """``log p̃ (N, A)``, float64."""
        z = np.asarray(logits, dtype=np.float64)
        if z.ndim != 2 or z.shape[1] != self.n_actions:
            raise ValueError(f"logits: expected shape (N, {self.n_actions}), got {z.shape}")
        A = self.n_actions
        p_top = np.clip(
            np.interp(softmax(z, axis=1).max(1), self.x, self.y), 1 / A + self.EPS, 1 - self.EPS
        )
        p = np.repeat(((1 - p_top) / (A - 1))[:, None], A, axis=1)
        p[np.arange(len(z)), z.argmax(1)] = p_top
        return np.log(p)

    def log_temperatures(self, features: Mapping[str, Any] | None, n: int) -> np.ndarray:
        raise ValueError("isotonic: not a temperature calibrator; call it on the logits")

    def __call__(self, logits: Any, features: Mapping[str, Any] | None = None) -> Any:
        """Calibrated logits: ``log p̃ (N, A)`` (numpy float64, or a tensor like the input)."""
        _n_rows(logits)
        if hasattr(logits, "detach") and hasattr(logits, "new_tensor"):  # torch, not imported
            return logits.new_tensor(self.log_probabilities(logits.detach().cpu().numpy()))
        return self.log_probabilities(np.asarray(logits, dtype=np.float64))

    def nll(self, logits: Any, labels: Any, features: Mapping[str, Any] | None = None) -> float:
        z, y = check_logits_labels(logits, labels)
        return float(self.nll_terms(z, y).mean())

    def nll_terms(
        self, logits: np.ndarray, labels: np.ndarray, features: Mapping[str, Any] | None = None
    ) -> np.ndarray:
        return -self.log_probabilities(logits)[np.arange(len(labels)), labels]

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "x": self.x.tolist(),
            "y": self.y.tolist(),
            "n_actions": self.n_actions,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> IsotonicCalibrator:
        return cls(d["x"], d["y"], d["n_actions"])

    def describe(self) -> str:
        return f"isotonic ({self.x.size} knots)"


_KINDS: dict[str, type[Calibrator]] = {
    c.kind: c
    for c in (
        IdentityCalibrator,
        TemperatureCalibrator,
        PositionCalibrator,
        UncertaintyCalibrator,
        IsotonicCalibrator,
    )
}


def calibrator_from_dict(d: Mapping[str, Any]) -> Calibrator:
    """The calibrator of a ``to_dict()`` mapping (dispatch on its ``kind``)."""
    if not isinstance(d, Mapping) or d.get("kind") not in _KINDS:
        got = d.get("kind") if isinstance(d, Mapping) else type(d).__name__
        raise ValueError(f"calibrator: expected a dict with kind in {tuple(_KINDS)}, got {got!r}")
    try:
        return _KINDS[d["kind"]].from_dict(d)  # type: ignore[attr-defined]
    except KeyError as exc:
        raise ValueError(f"calibrator of kind {d['kind']!r}: missing field {exc}") from exc
