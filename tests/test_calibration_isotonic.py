"""The isotonic calibrator: a hand-computed map, the greedy action kept, JSON, selection."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kalmanbc.calibration import (
    IsotonicCalibrator,
    calibrator_from_dict,
    select_calibrator,
)


def _logits_of_confidence(c: np.ndarray, top: np.ndarray) -> np.ndarray:
    """Two-action logits whose softmax gives confidence c to action ``top``."""
    m = np.log(c / (1 - c))
    z = np.zeros((len(c), 2))
    z[np.arange(len(c)), top] = m
    return z


def test_isotonic_map_by_hand() -> None:
    # Confidences 0.6, 0.7, 0.8, 0.9 with correctness 1, 0, 1, 1: pool-adjacent-violators pools
    # the first two to 0.5, so g = 0.5, 0.5, 1, 1 at the four confidences.
    c = np.array([0.6, 0.7, 0.8, 0.9])
    top = np.array([0, 1, 1, 0])
    z = _logits_of_confidence(c, top)
    y = np.array([0, 0, 1, 0])  # right, wrong, right, right
    cal = IsotonicCalibrator.fit(z, y)
    np.testing.assert_allclose(cal.x, c)
    np.testing.assert_allclose(cal.y, [0.5, 0.5, 1.0, 1.0])
    q = _logits_of_confidence(np.array([0.65, 0.75, 0.95, 0.55]), np.array([1, 0, 1, 0]))
    p = np.exp(cal(q))
    eps = IsotonicCalibrator.EPS
    np.testing.assert_allclose(p[:, :].sum(1), 1.0)
    # 0.65 -> 0.5 (clipped just above 1/A), 0.75 -> halfway between the blocks, 0.95 -> 1 - ε,
    # 0.55 (below the first knot) -> the first block's 0.5.
    np.testing.assert_allclose(p[[0, 1, 2, 3], [1, 0, 1, 0]], [0.5 + eps, 0.75, 1 - eps, 0.5 + eps])
    assert (p.argmax(1) == q.argmax(1)).all()
    # NLL by hand for the fitted decisions.
    expected = -np.mean(np.log([0.5 + eps, 1 - (0.5 + eps), 1 - eps, 1 - eps]))
    assert cal.nll(z, y) == pytest.approx(expected)
    # torch in, torch out; JSON round trip.
    out = cal(torch.from_numpy(q).float())
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32
    assert calibrator_from_dict(cal.to_dict()) == cal


def test_isotonic_keeps_each_blocks_ends_and_spreads_the_rest_over_the_other_actions() -> None:
    # Correctness 1, 1, 1, 0, 1: PAV pools the first four to 0.75, so g has two blocks and the
    # fit keeps the first block's ends (0.6, 0.8) and the last point, not all five.
    c = np.array([0.6, 0.65, 0.7, 0.8, 0.9])
    z = _logits_of_confidence(c, np.zeros(5, dtype=int))
    cal = IsotonicCalibrator.fit(z, np.array([0, 0, 0, 1, 0]))
    np.testing.assert_allclose(cal.x, [0.6, 0.8, 0.9])
    np.testing.assert_allclose(cal.y, [0.75, 0.75, 1.0])
    assert cal.n_parameters == 6
    # One breakpoint is a constant map; with A = 3 the rest, 1 - 0.7, is shared by two actions.
    one = IsotonicCalibrator([0.5], [0.7], 3)
    np.testing.assert_allclose(np.exp(one(np.array([[0.0, 2.0, 1.0]]))), [[0.15, 0.7, 0.15]])
    assert one.x.dtype == one.y.dtype == np.float64
    ints = IsotonicCalibrator([0, 1], [0, 1], 2)
    assert ints.x.dtype == ints.y.dtype == np.float64  # ints stored as floats
    IsotonicCalibrator([0.5, 0.6], [0.0, -1e-12], 2)  # a dip of exactly the tolerance passes
    with pytest.raises(ValueError, match=r"^x, y: expected finite breakpoints$"):
        IsotonicCalibrator([0.5, 0.6], [0.5, np.nan], 2)  # y alone not finite
    with pytest.raises(ValueError, match=r"^x, y: expected non-decreasing breakpoints$"):
        IsotonicCalibrator([0.6, 0.5], [0.5, 0.6], 2)
    with pytest.raises(ValueError, match=r"^n_actions: "):
        IsotonicCalibrator([0.5], [0.7], 1)


def test_isotonic_fixes_a_miscalibration_one_temperature_cannot() -> None:
    # The true probability of the top action saturates at 1 beyond a small logit, while the
    # policy's confidence keeps growing slowly: no single temperature matches both ends.
    rng = np.random.default_rng(0)
    n = 20_000
    m = rng.exponential(1.0, n)  # the policy's margin
    p_true = np.where(m > 0.5, 0.99, 0.5 + 0.98 * m)
    top = rng.integers(0, 2, n)
    z = np.zeros((n, 2))
    z[np.arange(n), top] = m
    right = rng.random(n) < p_true
    y = np.where(right, top, 1 - top)
    episodes = np.arange(n) // 100
    sel = select_calibrator(z, y, episodes=episodes)
    assert "isotonic" in sel.calibrators and sel.best == "isotonic"
    assert sel.figures["isotonic"]["cv_nll"] < sel.figures["temperature"]["cv_nll"] - 0.01


def test_isotonic_checks_its_arguments() -> None:
    with pytest.raises(ValueError, match="non-decreasing"):
        IsotonicCalibrator([0.6, 0.5], [0.5, 0.6], 2)
    with pytest.raises(ValueError, match="non-decreasing"):  # a decreasing map
        IsotonicCalibrator([0.5, 0.6, 0.7], [0.6, 0.8, 0.7], 2)
    # Flat blocks and ties are a non-decreasing map, and so is a rounding-level dip.
    IsotonicCalibrator([0.5, 0.5, 0.7], [0.6, 0.6, 0.6 - 1e-15], 2)
    with pytest.raises(ValueError, match="same length"):
        IsotonicCalibrator([0.6], [0.5, 0.6], 2)
    cal = IsotonicCalibrator([0.5, 1.0], [0.5, 1.0], 3)
    with pytest.raises(ValueError, match=r"logits: expected shape \(N, 3\)"):
        cal(np.zeros((4, 2)))
    with pytest.raises(
        ValueError, match=r"^isotonic: not a temperature calibrator; call it on the logits$"
    ):
        cal.temperatures(None, 4)


def test_the_weighted_isotonic_fit_by_hand_and_against_scipy() -> None:
    from kalmanbc.calibration.calibrators import isotonic_fit

    # By hand: 3 then 1 of weight 3 pool to (3 + 3) / 4 = 1.5, below the 2 after them; 3 then 1
    # of weight 1 pool to 2, which the 1.5 after them joins: (2 * 2 + 1.5) / 3.
    np.testing.assert_allclose(isotonic_fit(np.array([3.0, 1.0, 2.0]), np.array([1, 3, 1])),
                               [1.5, 1.5, 2.0])  # fmt: skip
    np.testing.assert_allclose(isotonic_fit(np.array([3.0, 1.0, 1.5]), np.ones(3)), [11 / 6] * 3)
    with pytest.raises(ValueError):  # a weight for every point
        isotonic_fit(np.ones(3), np.ones(2))
    try:  # scipy 1.12 and later; kalmanbc's own fit serves scipy from 1.10
        from scipy.optimize import isotonic_regression
    except ImportError:
        pytest.skip("scipy.optimize.isotonic_regression needs scipy 1.12")
    rng = np.random.default_rng(0)
    for n in (1, 2, 7, 200):
        y, w = rng.random(n), rng.integers(1, 5, n).astype(float)
        g = isotonic_fit(y, w)
        assert (np.diff(g) >= 0).all()
        np.testing.assert_allclose(g, isotonic_regression(y, weights=w).x, rtol=1e-12, atol=1e-15)


def test_decisions_of_equal_confidence_are_one_point_whatever_their_order() -> None:
    """Forty decisions at one confidence, half right: the map there is 0.5 whichever order they
    come in (ordered, the isotonic fit of 1, 1, ..., 0, 0 would spread them from 0.5 up)."""
    c = np.array([0.6] * 40 + [0.9] * 4)
    z = _logits_of_confidence(c, np.zeros(44, dtype=int))
    y = np.array([0] * 20 + [1] * 20 + [0] * 4)  # right, then wrong, at 0.6; right at 0.9
    maps = []
    for order in (np.arange(44), np.random.default_rng(1).permutation(44)):
        cal = IsotonicCalibrator.fit(z[order], y[order])
        maps.append((cal.x.tolist(), cal.y.tolist()))
    assert maps[0] == maps[1]
    np.testing.assert_allclose(maps[0][0], [0.6, 0.9], rtol=1e-12)
    assert maps[0][1] == [0.5, 1.0]
