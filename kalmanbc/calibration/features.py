"""The per-decision features a calibrator reads, and their checks.

Features enter the calibrators (:mod:`kalmanbc.calibration.calibrators`) as a mapping of name to
``(N,)`` arrays: ``"t"`` (:data:`STEP_FEATURE`, the step in the episode, an int ≥ 0) and the
uncertainty names (:data:`UNCERTAINTY_FEATURES`). :func:`covariance_features` computes a DKF's
from its filtered covariances, for offline evaluation and deployment alike.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from kalmanbc.core.checks import to_numpy

STEP_FEATURE = "t"
UNCERTAINTY_FEATURES = ("logdet_S", "logdet_P", "trace_P")
#: The features :func:`covariance_features` computes from a filtered covariance P.
FEATURES_OF_P = ("logdet_P", "trace_P")

__all__ = [
    "FEATURES_OF_P",
    "STEP_FEATURE",
    "UNCERTAINTY_FEATURES",
    "covariance_features",
    "feature_values",
    "step_values",
]


def feature_values(features: Mapping[str, Any] | None, name: str, n: int) -> np.ndarray:
    """Feature ``name`` of ``features`` as a finite float64 array ``(n,)``; a ValueError naming
    the feature otherwise."""
    if features is None or name not in features:
        have = sorted(features) if features is not None else []
        raise ValueError(f"features: expected a feature {name!r} of shape ({n},), got {have}")
    f = to_numpy(features[name], f"features[{name!r}]")
    if f.shape != (n,):
        raise ValueError(f"features[{name!r}]: expected shape ({n},), got {f.shape}")
    if not (np.issubdtype(f.dtype, np.floating) or np.issubdtype(f.dtype, np.integer)):
        raise ValueError(f"features[{name!r}]: expected real numbers, got dtype {f.dtype}")
    f = f.astype(np.float64)
    if not np.isfinite(f).all():
        raise ValueError(f"features[{name!r}]: expected finite values, got NaN or inf")
    return f


def step_values(features: Mapping[str, Any] | None, n: int) -> np.ndarray:
    """The step feature ``"t"`` of ``features`` as integers ``>= 0`` ``(n,)`` int64."""
    t = feature_values(features, STEP_FEATURE, n)
    if (t < 0).any() or (t != np.round(t)).any():
        raise ValueError(f"features['t']: expected integer steps >= 0, got min {t.min()}")
    return t.astype(np.int64)


def covariance_features(P: Any, floor: float = 0.0) -> dict[str, Any]:
    """The uncertainty features of filtered covariances P ``(..., n, n)`` (SPD), as float64
    tensors ``(...)``: ``logdet_P = Σ_j log max(λ_j, floor)`` over the eigenvalues λ_j of P, and
    ``trace_P = Σ_j P_jj``. The floor (a DKF's smallest covariance eigenvalue ε) keeps a float32
    filter's P, which can round to a tiny negative eigenvalue, from failing. Offline evaluation
    and deployment both compute a DKF's features here, so a calibrator sees the same numbers."""
    import torch

    if not isinstance(P, torch.Tensor) or P.ndim < 2 or P.shape[-1] != P.shape[-2]:
        got = tuple(P.shape) if isinstance(P, torch.Tensor) else type(P).__name__
        raise ValueError(f"P: expected a tensor shaped (..., n, n), got {got}")
    P = P.double()
    lam = torch.linalg.eigvalsh(0.5 * (P + P.mT)).clamp(min=float(floor))
    return {
        "logdet_P": torch.log(lam).sum(-1),
        "trace_P": torch.diagonal(P, dim1=-2, dim2=-1).sum(-1),
    }
