"""Tests of kalmanbc.calibration.selective against brute-force computations."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from kalmanbc.calibration import selective as sel


def _brute_force_risks(conf: np.ndarray, correct: np.ndarray) -> np.ndarray:
    """risk(k) by sorting once and counting the errors of the first k, k = 1..N (no ties)."""
    order = sorted(range(len(conf)), key=lambda i: -conf[i])
    return np.array([sum(not correct[i] for i in order[:k]) / k for k in range(1, len(conf) + 1)])


def test_hand_computed_curve() -> None:
    # Confidences 0.9 (right), 0.8 (wrong), 0.7 (right), 0.6 (wrong):
    # risk(1..4) = 0, 1/2, 1/3, 2/4; AURC = (0 + 1/2 + 1/3 + 1/2) / 4 = 1/3.
    rc = sel.risk_coverage([0.7, 0.9, 0.6, 0.8], [True, True, False, False])
    np.testing.assert_allclose(rc.risk, [0, 1 / 2, 1 / 3, 1 / 2], atol=1e-15)
    np.testing.assert_allclose(rc.coverage, [0.25, 0.5, 0.75, 1.0])
    assert rc.aurc == pytest.approx(1 / 3, abs=1e-15)
    # The oracle keeps both right ones first: risks 0, 0, 1/3, 1/2.
    assert rc.oracle_aurc == pytest.approx((1 / 3 + 1 / 2) / 4, abs=1e-15)
    assert rc.accuracy_at(0.5) == pytest.approx(0.5)
    assert rc.accuracy_at(0.3) == pytest.approx(0.5)  # k = ceil(0.3 * 4) = 2
    assert rc.accuracy_at(0.25) == 1.0


def test_matches_brute_force_without_ties() -> None:
    rng = np.random.default_rng(0)
    conf = rng.random(300)
    correct = rng.random(300) < conf  # a confidence that means something
    rc = sel.risk_coverage(conf, correct)
    brute = _brute_force_risks(conf, correct)
    np.testing.assert_allclose(rc.risk, brute, atol=1e-12)
    assert rc.aurc == pytest.approx(brute.mean(), abs=1e-12)
    assert 0 < rc.oracle_aurc < rc.aurc < 1 - correct.mean()  # it ranks better than chance


def test_ties_are_the_average_over_every_ordering_of_the_ties() -> None:
    conf = np.array([0.9, 0.7, 0.7, 0.7, 0.5, 0.5, 0.2])
    correct = np.array([1, 1, 0, 1, 0, 1, 0], dtype=bool)
    groups = [np.flatnonzero(conf == c) for c in sorted(set(conf), reverse=True)]
    curves = []
    for perms in itertools.product(*(itertools.permutations(g) for g in groups)):
        order = np.concatenate(perms)
        err = ~correct[order]
        curves.append(np.cumsum(err) / np.arange(1, len(err) + 1))
    expected = np.mean(curves, axis=0)  # 3! * 2! = 12 orderings
    rc = sel.risk_coverage(conf, correct)
    np.testing.assert_allclose(rc.risk, expected, atol=1e-12)
    # The input order does not matter.
    perm = np.random.default_rng(1).permutation(len(conf))
    np.testing.assert_array_equal(sel.risk_coverage(conf[perm], correct[perm]).risk, rc.risk)


def test_constant_confidence_is_flat_at_the_error_rate_and_oracle_formula() -> None:
    rng = np.random.default_rng(2)
    correct = rng.random(20000) < 0.8
    r = 1 - correct.mean()
    rc = sel.risk_coverage(np.full(correct.shape, 0.5), correct)
    np.testing.assert_allclose(rc.risk, r, atol=1e-12)
    assert rc.oracle_aurc == pytest.approx(r + (1 - r) * math.log(1 - r), abs=1e-3)
    assert rc.excess_aurc > 0.1


def test_of_logits_uses_the_top1_confidence() -> None:
    z = torch.tensor([[2.0, 0.0], [0.0, 0.5], [0.0, 3.0], [1.0, 0.0]])
    y = torch.tensor([0, 0, 1, 1])  # right, wrong, right, wrong
    rc = sel.risk_coverage_of_logits(z, y)
    # Confidences sigmoid(3) > sigmoid(2) > sigmoid(1) > sigmoid(0.5): right, right, wrong, wrong.
    np.testing.assert_allclose(rc.risk, [0, 0, 1 / 3, 1 / 2], atol=1e-15)


def test_to_dict_and_plot(tmp_path) -> None:
    rng = np.random.default_rng(3)
    conf = rng.random(500)
    correct = rng.random(500) < conf
    rc = sel.risk_coverage(conf, correct)
    d = rc.to_dict(points=10)
    assert d["coverage"] == pytest.approx([0.1 * j for j in range(1, 11)])
    assert d["risk"][-1] == pytest.approx(1 - correct.mean())
    assert d["accuracy_at"]["1"] == pytest.approx(correct.mean())
    assert d["oracle_risk"][-1] == pytest.approx(d["risk"][-1])
    assert d["oracle_risk"][0] == 0.0  # at 10% coverage the oracle keeps only right decisions
    png = sel.plot_risk_coverage(
        tmp_path / "rc.png", {"raw": rc, "calibrated": d}, title="t", dashed=["raw"]
    )
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # several models on one plot: colours by name, each named curve's own oracle
    png2 = sel.plot_risk_coverage(
        tmp_path / "rc2.png",
        {"A": rc, "A raw": {k: d[k] for k in ("coverage", "risk", "aurc")}, "B": d},
        dashed=["A raw"],
        colors={"A": "tab:blue", "A raw": "tab:blue", "B": "tab:green"},
        oracles=["A", "B"],
    )
    assert png2.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png2.read_bytes() != png.read_bytes()


def test_argument_errors() -> None:
    with pytest.raises(ValueError, match=r"confidence: expected shape \(N,\)"):
        sel.risk_coverage(np.zeros((2, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"correct: expected shape \(3,\)"):
        sel.risk_coverage(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="correct: expected booleans or 0/1"):
        sel.risk_coverage(np.zeros(2), np.array([0, 2]))
    with pytest.raises(ValueError, match="confidence: expected no NaN"):
        sel.risk_coverage(np.array([np.nan, 0.5]), np.array([1, 0]))
    rc = sel.risk_coverage(np.ones(2), np.ones(2))
    with pytest.raises(ValueError, match=r"coverage: expected a number in \(0, 1\], got 0"):
        rc.risk_at(0)
    with pytest.raises(ValueError, match="curves: expected at least one curve"):
        sel.plot_risk_coverage("x.png", {})
