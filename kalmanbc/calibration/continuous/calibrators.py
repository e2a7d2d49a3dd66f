"""The continuous calibrators: maps r of the standardised residual z = (u - μ)/σ.

:class:`GaussianIdentityCalibrator` (``raw``, r(z) = z), :class:`VarianceCalibrator`
(``variance``, r(z) = z/s_d) and :class:`PITIsotonicCalibrator` (``isotonic``, r_d piecewise
linear in probit coordinates), each with its ``fit`` on validation decisions and its JSON form,
and :func:`continuous_calibrator_from_dict`. The calibrated distribution they define is
:class:`kalmanbc.calibration.continuous.distribution.ContinuousCalibrator`; the fits and why are
in the package docstring (:mod:`kalmanbc.calibration.continuous`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy.special import ndtri

from kalmanbc.calibration.continuous.distribution import (
    ContinuousCalibrator,
    _check_inputs,
    _latent,
)
from kalmanbc.core.checks import check_int

DEFAULT_N_KNOTS = 99
MIN_PER_KNOT = 20
# The variance scale's bounds, as the temperature's: s within [1e-2, 1e2].
_SCALE_BOUNDS = (1e-2, 1e2)

__all__ = [
    "DEFAULT_N_KNOTS",
    "MIN_PER_KNOT",
    "GaussianIdentityCalibrator",
    "PITIsotonicCalibrator",
    "VarianceCalibrator",
    "continuous_calibrator_from_dict",
]


def _per_dim(s: np.ndarray, z: np.ndarray) -> np.ndarray:
    """``s`` ``(k,)`` shaped to broadcast along axis 1 of ``z`` ``(N, k, ...)``."""
    return s.reshape((1, -1) + (1,) * (z.ndim - 2))


class GaussianIdentityCalibrator(ContinuousCalibrator):
    """``raw``: r(z) = z, the policy's own N(μ, σ²) (squashed where bounds are given)."""

    kind = "gaussian_raw"

    @property
    def n_parameters(self) -> int:
        return 0

    def gaussian_scale(self) -> np.ndarray:
        return np.ones(self.n_dims)

    def _r(self, z: np.ndarray) -> np.ndarray:
        return z

    def _r_inverse(self, w: np.ndarray) -> np.ndarray:
        return w

    def _log_dr(self, z: np.ndarray) -> np.ndarray:
        return np.zeros_like(z)

    @classmethod
    def fit(
        cls, mu: Any, sigma: Any, actions: Any, low: Any = None, high: Any = None
    ) -> GaussianIdentityCalibrator:
        x = _check_inputs(mu, sigma, actions, low, high)
        return cls(x.mu.shape[1])

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "n_dims": self.n_dims}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GaussianIdentityCalibrator:
        return cls(d["n_dims"])

    def describe(self) -> str:
        return "raw"


class VarianceCalibrator(ContinuousCalibrator):
    """``variance``: r(z) = z/s_d, i.e. σ_id → s_d σ_id, one scale per dimension (module
    docstring).

    Args:
        scale: s ``(k,)``, each a finite number > 0.
    """

    kind = "gaussian_variance"

    def __init__(self, scale: Sequence[float]) -> None:
        s = np.asarray(scale, dtype=np.float64)
        if s.ndim != 1 or s.size < 1 or not np.isfinite(s).all() or (s <= 0).any():
            raise ValueError(
                f"scale: expected a list of k >= 1 finite numbers > 0, got {list(np.ravel(s))}"
            )
        super().__init__(s.size)
        self.scale = s

    @property
    def n_parameters(self) -> int:
        return self.n_dims

    def gaussian_scale(self) -> np.ndarray:
        return self.scale

    def _r(self, z: np.ndarray) -> np.ndarray:
        return z / _per_dim(self.scale, z)

    def _r_inverse(self, w: np.ndarray) -> np.ndarray:
        return w * _per_dim(self.scale, w)

    def _log_dr(self, z: np.ndarray) -> np.ndarray:
        return np.broadcast_to(-np.log(_per_dim(self.scale, z)), z.shape)

    @classmethod
    def fit(
        cls, mu: Any, sigma: Any, actions: Any, low: Any = None, high: Any = None
    ) -> VarianceCalibrator:
        """s_d = sqrt((1/N) Σ_i z_id²), z = (u - μ)/σ, the NLL's minimiser (package docstring),
        clipped to [10⁻², 10²]."""
        x = _check_inputs(mu, sigma, actions, low, high)
        u, _ = _latent(x)
        z = (u - x.mu) / x.sigma
        return cls(np.clip(np.sqrt(np.mean(z * z, axis=0)), *_SCALE_BOUNDS))

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "scale": self.scale.tolist()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> VarianceCalibrator:
        return cls(d["scale"])

    def describe(self) -> str:
        return "σ × " + ", ".join(f"{s:.3f}" for s in self.scale)


class PITIsotonicCalibrator(ContinuousCalibrator):
    """``isotonic``: r_d piecewise linear through the knots (z_dj, w_dj) and linear beyond the
    end knots with the end segments' slopes (slope 1 with a single knot); the recalibrated PIT
    is R_d(p) = Φ(r_d(Φ⁻¹(p))) (package docstring).

    Args:
        z, w: per dimension, the knots: ``z[d]`` (standardised residuals) and ``w[d]`` (their
            calibrated values Φ⁻¹(level)), each strictly increasing and finite.
    """

    kind = "gaussian_isotonic"

    def __init__(self, z: Sequence[Sequence[float]], w: Sequence[Sequence[float]]) -> None:
        if len(z) != len(w) or len(z) < 1:
            raise ValueError(
                f"z, w: expected one list of knots per dimension each (k >= 1), got {len(z)} "
                f"and {len(w)}"
            )
        zs, ws, slopes = [], [], []
        for d, (zd, wd) in enumerate(zip(z, w, strict=True)):
            a, b = np.asarray(zd, dtype=np.float64), np.asarray(wd, dtype=np.float64)
            if a.ndim != 1 or a.shape != b.shape or a.size < 1:
                raise ValueError(
                    f"z[{d}], w[{d}]: expected two 1-d lists of the same length >= 1, got "
                    f"{a.shape}, {b.shape}"
                )
            if not (np.isfinite(a).all() and np.isfinite(b).all()):
                raise ValueError(f"z[{d}], w[{d}]: expected finite knots")
            if (np.diff(a) <= 0).any() or (np.diff(b) <= 0).any():
                raise ValueError(f"z[{d}], w[{d}]: expected strictly increasing knots")
            inner = np.diff(b) / np.diff(a)
            end = inner if inner.size else np.ones(1)
            zs.append(a)
            ws.append(b)
            slopes.append(np.concatenate([end[:1], inner, end[-1:]]))  # below, inside, above
        super().__init__(len(zs))
        self.z, self.w = zs, ws
        self._slopes = slopes

    @property
    def n_parameters(self) -> int:
        return int(sum(2 * a.size for a in self.z))

    @classmethod
    def fit(
        cls,
        mu: Any,
        sigma: Any,
        actions: Any,
        low: Any = None,
        high: Any = None,
        n_knots: int = DEFAULT_N_KNOTS,
    ) -> PITIsotonicCalibrator:
        """Knots at the validation residuals' empirical quantiles z_dj of the levels
        τ_j = j/(K + 1), w_dj = Φ⁻¹(τ_j), j = 1..K, K = min(``n_knots``, N // ``MIN_PER_KNOT``
        - 1), at least 1; tied quantiles merged into the tie's top knot (package docstring)."""
        n_knots = check_int("n_knots", n_knots, 1)
        x = _check_inputs(mu, sigma, actions, low, high)
        u, _ = _latent(x)
        res = (u - x.mu) / x.sigma
        K = max(1, min(n_knots, len(res) // MIN_PER_KNOT - 1))
        levels = np.arange(1, K + 1) / (K + 1)
        w_all = ndtri(levels)
        zs, ws = [], []
        for d in range(res.shape[1]):
            q = np.quantile(res[:, d], levels)
            kz, kw = [float(q[0])], [float(w_all[0])]
            for zj, wj in zip(q[1:], w_all[1:], strict=True):
                if zj > kz[-1]:
                    kz.append(float(zj))
                    kw.append(float(wj))
                else:  # a tie (a jump of the empirical CDF): one knot at its top
                    kw[-1] = float(wj)
            zs.append(kz)
            ws.append(kw)
        return cls(zs, ws)

    def _apply(self, v: np.ndarray, xs: list[np.ndarray], ys: list[np.ndarray], inv: bool) -> Any:
        out = np.empty_like(v)
        for d in range(self.n_dims):
            s = self._slopes[d]
            lo, hi = (1.0 / s[0], 1.0 / s[-1]) if inv else (s[0], s[-1])
            vd = v[:, d]
            y = np.interp(vd, xs[d], ys[d])
            with np.errstate(invalid="ignore"):  # ±inf beyond the ends stays ±inf
                y = np.where(vd < xs[d][0], ys[d][0] + lo * (vd - xs[d][0]), y)
                y = np.where(vd > xs[d][-1], ys[d][-1] + hi * (vd - xs[d][-1]), y)
            out[:, d] = y
        return out

    def _r(self, z: np.ndarray) -> np.ndarray:
        return self._apply(z, self.z, self.w, inv=False)

    def _r_inverse(self, w: np.ndarray) -> np.ndarray:
        return self._apply(w, self.w, self.z, inv=True)

    def _log_dr(self, z: np.ndarray) -> np.ndarray:
        out = np.empty_like(z)
        for d in range(self.n_dims):
            # Segment 0 is below the first knot, segment K above the last; on a knot, the
            # segment to its left, which holds the mass of a tie merged into that knot.
            seg = np.searchsorted(self.z[d], z[:, d], side="left")
            out[:, d] = np.log(self._slopes[d])[seg]
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "z": [a.tolist() for a in self.z],
            "w": [b.tolist() for b in self.w],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PITIsotonicCalibrator:
        return cls(d["z"], d["w"])

    def describe(self) -> str:
        return "isotonic PIT (" + ", ".join(str(a.size) for a in self.z) + " knots)"


_KINDS: dict[str, type[ContinuousCalibrator]] = {
    c.kind: c for c in (GaussianIdentityCalibrator, VarianceCalibrator, PITIsotonicCalibrator)
}


def continuous_calibrator_from_dict(d: Mapping[str, Any]) -> ContinuousCalibrator:
    """The calibrator of a ``to_dict()`` mapping (dispatch on its ``kind``)."""
    if not isinstance(d, Mapping) or d.get("kind") not in _KINDS:
        got = d.get("kind") if isinstance(d, Mapping) else type(d).__name__
        raise ValueError(f"calibrator: expected a dict with kind in {tuple(_KINDS)}, got {got!r}")
    try:
        return _KINDS[d["kind"]].from_dict(d)  # type: ignore[attr-defined]
    except KeyError as exc:
        raise ValueError(f"calibrator of kind {d['kind']!r}: missing field {exc}") from exc
