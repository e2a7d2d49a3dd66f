"""Tests of kalmanbc.calibration.metrics against hand-computed values, torch and torchmetrics."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from scipy.special import softmax

from kalmanbc.calibration import metrics as m


def _logits_from_top1(conf: list[float], correct: list[bool]) -> tuple[np.ndarray, np.ndarray]:
    """Binary logits whose top-1 class is 0 with probability ``conf``; label 0 if correct."""
    c = np.asarray(conf, dtype=np.float64)
    z = np.log(np.stack([c, 1.0 - c], axis=1))
    y = np.where(np.asarray(correct), 0, 1)
    return z, y


def _random_case(seed: int, n: int, k: int, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Labels drawn from softmax(z_true); logits ``scale * z_true`` (over/under-confident)."""
    rng = np.random.default_rng(seed)
    z_true = rng.normal(size=(n, k)) * 1.5
    p = softmax(z_true, axis=1)
    y = (rng.random(n)[:, None] > np.cumsum(p, axis=1)).sum(axis=1)
    return scale * z_true, np.minimum(y, k - 1)


# --------------------------------------------------------------------------- ECE
def test_ece_hand_computed_case() -> None:
    # Bins of width 1/15: 0.55 and 0.58 share (8/15, 9/15]; 0.9 is alone in (13/15, 14/15];
    # 0.95 and 0.99 share (14/15, 1].
    z, y = _logits_from_top1([0.55, 0.58, 0.9, 0.95, 0.99], [True, False, True, True, False])
    expected = (
        2 / 5 * abs(0.5 - (0.55 + 0.58) / 2)
        + 1 / 5 * abs(1.0 - 0.9)
        + 2 / 5 * abs(0.5 - (0.95 + 0.99) / 2)
    )
    assert expected == pytest.approx(0.234, abs=1e-12)
    assert m.expected_calibration_error(z, y) == pytest.approx(expected, abs=1e-12)
    bins = m.reliability_bins(z, y)
    assert bins.count.tolist() == [0] * 8 + [2, 0, 0, 0, 0, 1, 2]
    assert bins.accuracy[8] == pytest.approx(0.5)
    assert np.isnan(bins.confidence[0])  # empty bin: no mean, and no weight in the ECE


def test_bin_edge_convention_is_lo_exclusive_hi_inclusive() -> None:
    conf = np.array([0.0, 1 / 15, np.nextafter(1 / 15, 1.0), 0.6, np.nextafter(0.6, 1.0), 1.0])
    bins = m.calibration_bins(conf, np.ones(len(conf), dtype=bool))
    idx = [i for i, c in enumerate(bins.count) for _ in range(c)]
    # 0 and 1/15 in the first bin [0, 1/15]; just above 1/15 in the second; 0.6 = 9/15 closes
    # bin 9 (index 8); just above it opens index 9; 1.0 closes the last bin.
    assert idx == [0, 0, 1, 8, 9, 14]


@pytest.mark.parametrize(
    ("seed", "k", "scale"), [(0, 2, 0.5), (1, 2, 3.0), (2, 3, 1.0), (3, 3, 4.0), (4, 6, 2.0)]
)
def test_ece_matches_torchmetrics(seed: int, k: int, scale: float) -> None:
    from torchmetrics.classification import MulticlassCalibrationError

    z, y = _random_case(seed, 3000, k, scale)
    # The conventions differ only for confidences exactly on an edge (see the module docstring);
    # squashing the logits into (-6, 6) keeps float32 softmaxes below 1.0 (a hard clip would
    # create exact ties at 1/K), so the comparison is of the arithmetic.
    z32 = torch.tensor(6.0 * np.tanh(z / 6.0), dtype=torch.float32)
    probs32 = torch.softmax(z32, dim=1)
    assert float(probs32.max()) < 1.0
    metric = MulticlassCalibrationError(num_classes=k, n_bins=15, norm="l1")
    theirs = float(metric(probs32, torch.tensor(y)))
    ours = m.expected_calibration_error(z32, y)
    assert ours == pytest.approx(theirs, abs=2e-6)
    assert ours > 0.01  # a non-trivial case: the miscalibration is real


def test_chance_policy_has_low_ece_but_auroc_one_half() -> None:
    # The warning: a predictor that always outputs the class frequencies is calibrated
    # (ECE ~ 0) at chance accuracy; only the AUROC shows that its confidence separates nothing.
    rng = np.random.default_rng(5)
    y = rng.integers(0, 2, size=4000)
    freq = np.bincount(y, minlength=2) / len(y)
    z = np.tile(np.log(freq), (len(y), 1))
    assert m.expected_calibration_error(z, y) < 1e-12
    assert m.accuracy(z, y) == pytest.approx(freq.max())
    assert m.confidence_auroc(z, y) == pytest.approx(0.5)


# --------------------------------------------------------------------------- other metrics
def test_accuracy_nll_brier_against_direct_formulas() -> None:
    z, y = _random_case(7, 500, 4, 2.0)
    zt, yt = torch.tensor(z), torch.tensor(y)
    assert m.accuracy(z, y) == pytest.approx(float((zt.argmax(1) == yt).double().mean()))
    assert m.negative_log_likelihood(z, y) == pytest.approx(
        float(torch.nn.functional.cross_entropy(zt, yt)), rel=1e-12
    )
    p = softmax(z, axis=1)
    brier = np.mean([sum((p[i, k] - (k == y[i])) ** 2 for k in range(4)) for i in range(len(y))])
    assert m.brier_score(z, y) == pytest.approx(brier, rel=1e-12)
    # Perfect, certain predictions: NLL 0, Brier 0; certain and wrong: Brier 2.
    eye = np.log(np.eye(3) + 1e-300)
    assert m.brier_score(eye, np.arange(3)) == pytest.approx(0.0, abs=1e-12)
    assert m.brier_score(eye, np.array([1, 2, 0])) == pytest.approx(2.0)


def test_nll_of_zero_probability_on_true_class_is_inf() -> None:
    z = np.array([[0.0, -np.inf]])  # class 1 has probability zero
    assert m.negative_log_likelihood(z, np.array([1])) == math.inf


def _auroc_brute_force(conf: np.ndarray, right: np.ndarray) -> float:
    pairs = list(itertools.product(conf[right], conf[~right]))
    return sum(1.0 if a > b else 0.5 if a == b else 0.0 for a, b in pairs) / len(pairs)


@pytest.mark.parametrize("quantise", [False, True])
def test_auroc_matches_brute_force_pair_count(quantise: bool) -> None:
    z, y = _random_case(11, 300, 3, 1.5)
    if quantise:  # binary predictions on a grid of 1/16: many ties between right and wrong
        rng = np.random.default_rng(12)
        p0 = (rng.integers(0, 8, size=300) * 2 + 1) / 16
        z = np.log(np.stack([p0, 1 - p0], axis=1))
        y = rng.integers(0, 2, size=300)
    p = softmax(z, axis=1)
    conf, right = p.max(axis=1), p.argmax(axis=1) == y
    if quantise:
        assert len(np.unique(conf)) == 4  # the ties are really there
    assert m.confidence_auroc(z, y) == pytest.approx(_auroc_brute_force(conf, right), abs=1e-12)


def test_auroc_is_none_when_undefined() -> None:
    z, y = _logits_from_top1([0.7, 0.9], [True, True])
    assert m.confidence_auroc(z, y) is None


# --------------------------------------------------------------------------- temperature
def test_temperature_recovers_known_overconfidence() -> None:
    z, y = _random_case(3, 20000, 3, 3.0)  # logits three times too large
    t = m.fit_temperature(z, y)
    assert t == pytest.approx(3.0, abs=0.15)
    # It is the minimum: a fine grid around it does not do better.
    grid = np.exp(np.linspace(np.log(t) - 0.3, np.log(t) + 0.3, 61))
    nll_t = m.negative_log_likelihood(z / t, y)
    assert all(m.negative_log_likelihood(z / g, y) >= nll_t - 1e-9 for g in grid)
    assert m.fit_temperature(z, y) == t  # deterministic
    assert m.accuracy(z / t, y) == m.accuracy(z, y)
    assert m.expected_calibration_error(z / t, y) < 0.3 * m.expected_calibration_error(z, y)


def test_temperature_of_underconfident_logits_is_below_one() -> None:
    z, y = _random_case(4, 5000, 2, 0.4)
    assert m.fit_temperature(z, y) == pytest.approx(0.4, abs=0.05)


# --------------------------------------------------------------------------- report, plot
def test_offline_report_is_the_individual_metrics() -> None:
    z, y = _random_case(8, 1000, 3, 2.0)
    t = m.fit_temperature(z, y)
    rep = m.offline_report(torch.tensor(z), torch.tensor(y), temperature=t)
    assert rep["n"] == 1000 and rep["n_classes"] == 3 and rep["n_bins"] == 15
    assert rep["temperature"] == t
    for key, fn in [("raw", 1.0), ("scaled", t)]:
        zz = z / fn
        part = rep[key]
        assert part["accuracy"] == m.accuracy(zz, y)
        assert part["ece"] == pytest.approx(m.expected_calibration_error(zz, y), abs=1e-15)
        assert part["nll"] == pytest.approx(m.negative_log_likelihood(zz, y), abs=1e-15)
        assert part["brier"] == pytest.approx(m.brier_score(zz, y), abs=1e-15)
        assert part["auroc"] == pytest.approx(m.confidence_auroc(zz, y), abs=1e-15)
        assert sum(part["reliability"]["count"]) == 1000
    assert rep["scaled"]["nll"] < rep["raw"]["nll"]
    assert m.offline_report(z, y)["scaled"] is None


def test_reliability_diagram_png_written_atomically(tmp_path) -> None:
    z, y = _random_case(9, 800, 2, 2.0)
    t = m.fit_temperature(z, y)
    rep = m.offline_report(z, y, temperature=t)
    out = m.plot_reliability_diagram(
        tmp_path / "fig" / "rel.png",
        {"raw": m.reliability_bins(z, y), f"T = {t:.2f}": rep["scaled"]["reliability"]},
        title="test",
    )
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert sorted(p.name for p in out.parent.iterdir()) == ["rel.png"]  # no temporary left
    with pytest.raises(ValueError, match="panels"):
        m.plot_reliability_diagram(tmp_path / "x.png", {})


@pytest.mark.parametrize(
    ("logits", "labels", "match"),
    [
        (np.zeros(5), np.zeros(5, int), r"logits must have shape \(N, K\)"),
        (np.zeros((5, 1)), np.zeros(5, int), r"K >= 2"),
        (np.zeros((5, 2)), np.zeros(4, int), r"labels must have shape \(5,\)"),
        (np.full((2, 2), np.nan), np.zeros(2, int), "NaN"),
        (np.zeros((2, 2)), np.array([0, 2]), r"labels must lie in \[0, 2\)"),
        (np.zeros((2, 2)), np.array([0.0, 1.0]), "labels must be integers"),
        (np.full((1, 2), -np.inf), np.zeros(1, int), "all -inf"),
    ],
)
def test_bad_input_names_the_argument(logits, labels, match) -> None:
    with pytest.raises(ValueError, match=match):
        m.offline_report(logits, labels)


def test_bad_temperature_and_bins() -> None:
    z, y = _random_case(1, 10, 2, 1.0)
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="temperature"):
            m.offline_report(z, y, temperature=bad)
    with pytest.raises(ValueError, match="n_bins"):
        m.expected_calibration_error(z, y, n_bins=0)
    with pytest.raises(ValueError, match="confidence must lie in"):
        m.calibration_bins(np.array([1.5]), np.array([True]))
    with pytest.raises(ValueError, match="bounds"):
        m.fit_temperature(z, y, bounds=(2.0, 1.0))


def test_auroc_is_none_when_every_prediction_is_wrong() -> None:
    z, y = _logits_from_top1([0.7, 0.9, 0.6], [False, False, False])
    assert m.confidence_auroc(z, y) is None
    assert m.offline_report(z, y)["raw"]["auroc"] is None
