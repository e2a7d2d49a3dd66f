"""One squashing for continuous actions: the policies' torch head and the calibration's numpy
distribution share the map, its inverse and the clip at the bounds, so the head's NLL is the
calibration metrics' NLL."""

from __future__ import annotations

import numpy as np
import torch

from kalmanbc.calibration.continuous import (
    BOUND_EPS,
    GaussianIdentityCalibrator,
    gaussian_nll,
    squash,
)
from kalmanbc.policies.gaussian import EPS, LOG_STD_MAX, LOG_STD_MIN, SquashedGaussian

BOX = {"kind": "box", "shape": [3], "low": [-2.0, 0.0, -1.0], "high": [2.0, 1.0, 5.0]}


def test_the_head_clips_with_the_calibration_constant() -> None:
    assert EPS is BOUND_EPS


def test_the_head_nll_is_the_calibration_nll_in_float64() -> None:
    rng = np.random.default_rng(3)
    n, k = 400, 3
    low, high = np.array(BOX["low"]), np.array(BOX["high"])
    mu = rng.normal(size=(n, k)) * 1.5
    log_std = rng.uniform(LOG_STD_MIN, LOG_STD_MAX, size=(n, k))
    a = rng.uniform(low, high, size=(n, k))
    a[:40] = high  # saturated actions: the clip at the bounds must be the same
    a[40:80] = low
    a[80:90] = squash(mu[80:90] + 30.0, low, high)  # round to the bound in float64
    head = SquashedGaussian(BOX)
    out = torch.from_numpy(np.concatenate([mu, log_std], axis=1))
    got = head.nll(out, torch.from_numpy(a))
    assert got.dtype == torch.float64
    want = gaussian_nll(mu, np.exp(log_std), a, low, high)
    assert abs(float(got) - float(want.sum())) <= 1e-10
    # Per decision, too: log p(a) (N,) against the calibration's terms (N, k) summed.
    terms = GaussianIdentityCalibrator(k).nll_terms(mu, np.exp(log_std), a, low, high).sum(axis=1)
    np.testing.assert_allclose(-head.log_prob(out, torch.from_numpy(a)).numpy(), terms, atol=1e-10)
    # The same map forwards: the mean action is squash(mu).
    np.testing.assert_allclose(head.mean_action(out).numpy(), squash(mu, low, high), atol=1e-12)
