"""Calibration: how good a policy's confidence is, and how to fix it.

A layer just above :mod:`kalmanbc.core` (it imports only ``core.checks`` and the file helpers of
``kalmanbc._io``), below every other package.

* :mod:`~kalmanbc.calibration.metrics`: accuracy, ECE, NLL, Brier, AUROC, temperature scaling,
  reliability diagrams, the offline report.
* :mod:`~kalmanbc.calibration.features`: the per-decision features a calibrator reads (the step
  in the episode, a DKF's covariance features) and their checks.
* :mod:`~kalmanbc.calibration.calibrators`: the calibrators (global, per-position and uncertainty
  temperatures, isotonic), fitted by validation NLL, and their JSON form; applied in deployment.
* :mod:`~kalmanbc.calibration.selection`: the choice of a run's calibrator (cross-validated over
  episodes) and the run directory's ``calibrator.json``.
* :mod:`~kalmanbc.calibration.selective`: selective prediction, the risk-coverage curve and its
  area (AURC).
* :mod:`~kalmanbc.calibration.continuous` (a package of five modules): continuous actions
  (per-dimension Gaussians, optionally tanh-squashed): NLL, interval coverage, the PIT and its
  calibration error, CRPS, the variance and isotonic-PIT calibrators, their selection and JSON
  file, PIT and coverage plots.

The names below are re-exported from those submodules.
"""

from kalmanbc.calibration.calibrators import (
    DEFAULT_MIN_COUNT,
    Calibrator,
    IdentityCalibrator,
    IsotonicCalibrator,
    PositionCalibrator,
    TemperatureCalibrator,
    UncertaintyCalibrator,
    calibrator_from_dict,
)
from kalmanbc.calibration.continuous import (
    BOUND_EPS,
    CRPS_NODES,
    DEFAULT_N_KNOTS,
    INTERVAL_LEVELS,
    MIN_PER_KNOT,
    PIT_BINS,
    ContinuousCalibrator,
    ContinuousCalibratorSelection,
    GaussianIdentityCalibrator,
    PITIsotonicCalibrator,
    VarianceCalibrator,
    central_interval,
    continuous_calibrator_from_dict,
    continuous_report,
    gaussian_crps,
    gaussian_nll,
    interval_coverage,
    load_continuous_calibrator,
    pit_calibration_error,
    pit_histogram,
    pit_values,
    plot_coverage,
    plot_pit_diagram,
    save_continuous_calibrator,
    select_continuous_calibrator,
    squash,
    unsquash,
)
from kalmanbc.calibration.features import (
    FEATURES_OF_P,
    STEP_FEATURE,
    UNCERTAINTY_FEATURES,
    covariance_features,
)
from kalmanbc.calibration.metrics import (
    N_BINS,
    ReliabilityBins,
    accuracy,
    auroc,
    brier_score,
    calibration_bins,
    confidence_auroc,
    expected_calibration_error,
    fit_temperature,
    negative_log_likelihood,
    offline_report,
    plot_reliability_diagram,
    reliability_bins,
)
from kalmanbc.calibration.selection import (
    CALIBRATOR_FILE,
    CalibratorSelection,
    load_calibrator,
    save_calibrator,
    select_calibrator,
)
from kalmanbc.calibration.selective import (
    COVERAGES,
    RiskCoverage,
    plot_risk_coverage,
    risk_coverage,
    risk_coverage_of_logits,
)

__all__ = [
    "BOUND_EPS",
    "CALIBRATOR_FILE",
    "COVERAGES",
    "CRPS_NODES",
    "DEFAULT_MIN_COUNT",
    "DEFAULT_N_KNOTS",
    "FEATURES_OF_P",
    "INTERVAL_LEVELS",
    "MIN_PER_KNOT",
    "N_BINS",
    "PIT_BINS",
    "STEP_FEATURE",
    "UNCERTAINTY_FEATURES",
    "Calibrator",
    "CalibratorSelection",
    "ContinuousCalibrator",
    "ContinuousCalibratorSelection",
    "GaussianIdentityCalibrator",
    "IdentityCalibrator",
    "IsotonicCalibrator",
    "PITIsotonicCalibrator",
    "PositionCalibrator",
    "ReliabilityBins",
    "RiskCoverage",
    "TemperatureCalibrator",
    "UncertaintyCalibrator",
    "VarianceCalibrator",
    "accuracy",
    "auroc",
    "brier_score",
    "calibration_bins",
    "calibrator_from_dict",
    "central_interval",
    "confidence_auroc",
    "continuous_calibrator_from_dict",
    "continuous_report",
    "covariance_features",
    "expected_calibration_error",
    "fit_temperature",
    "gaussian_crps",
    "gaussian_nll",
    "interval_coverage",
    "load_calibrator",
    "load_continuous_calibrator",
    "negative_log_likelihood",
    "offline_report",
    "pit_calibration_error",
    "pit_histogram",
    "pit_values",
    "plot_coverage",
    "plot_pit_diagram",
    "plot_reliability_diagram",
    "plot_risk_coverage",
    "reliability_bins",
    "risk_coverage",
    "risk_coverage_of_logits",
    "save_calibrator",
    "save_continuous_calibrator",
    "select_calibrator",
    "select_continuous_calibrator",
    "squash",
    "unsquash",
]
