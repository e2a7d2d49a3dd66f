"""Numerical validation: the reference and torch filters against filterpy, and the DKF against both.

``run_validation`` draws random linear-Gaussian systems (n from 1 to 8, m from 1 to n, with and
without control input, constant and time-varying matrices, R with condition numbers up to 1e8,
missing observations, lengths up to ``max_length``) plus filterpy's own constant-velocity test
scenarios, and reports, for each comparison, the largest error

    max over elements of |ours - theirs| / (1 + |theirs|)

next to its tolerance. The tolerances are those of the design: reference vs filterpy 1e-9 where
the innovation covariance is well conditioned (cond(S) < 1e4) and 1e-6 where it is not (filterpy
inverts S, we solve, so round-off differs in proportion to cond(S)); torch float64 vs reference
1e-10 where cond(S) < 1e4 and 1e-6 where not (two LAPACK builds' Cholesky factors differ in
round-off in proportion to cond(S), as filterpy's inverse does); torch float32 vs reference 1e-4
(on well-conditioned cases: float32 cannot hold an R of condition 1e8), times max(1, D/100)
for a system of dynamic range D = max|z|/sqrt(λmin(S)) (see :func:`dynamic_range`). Smoother
rows are split by cond(P⁻) instead, since the smoother solves with P⁻; above cond(P⁻) = 1e8
its gain is not determined in float64 and the case is counted as skipped.
``torch.autograd.gradcheck`` is run in float64 with respect to F, H, Q, R, x0, P0.

Partially missing observations: each system with m ≥ 2 is filtered a second time with 20% of its
observation entries set to NaN independently (drawn from ``seed + 1``), so that most steps are
updated with some of their entries only. statsmodels' state-space Kalman filter, which selects the
observed rows of z, H and R, is the reference there (same tolerances as filterpy's, split by
cond(S) of the full S, which bounds that of every selected block); the torch float64 filter is
held to the reference as above. Without statsmodels installed that row reports no cases.

Non-linear filters (``nonlinear_cases``): kalmanbc.filters.nonlinear and its torch twin against
filterpy's ExtendedKalmanFilter, UnscentedKalmanFilter (Merwe and Julier points),
CubatureKalmanFilter and the unscented RTS smoother, on filterpy's radar example, a pendulum and
random non-linear systems; the torch twin against the reference; linear f and h against the
linear filter.

Layout: ``systems`` (the test systems, linear and non-linear), ``oracles`` (filterpy,
statsmodels and our filters run on a system), ``compare`` (the tolerances, the error measure,
the conditioning, one row of the report, the gradcheck rows) and ``run`` (:func:`run_validation`,
:func:`format_table`: the rows assembled). Every name is importable from here.
"""

from kalmanbc.evaluation.validate.compare import (
    ILL_SMOOTHER_LIMIT,
    TOL_FILTERPY_ILL,
    TOL_FILTERPY_WELL,
    TOL_FINITE_DIFFERENCE,
    TOL_LINEAR_EQUAL,
    TOL_NONLINEAR,
    TOL_TORCH32,
    TOL_TORCH64,
    WELL_CONDITIONED,
    dynamic_range,
    gradcheck_filter,
    gradcheck_nonlinear,
    max_cond_S,
)
from kalmanbc.evaluation.validate.oracles import run_filterpy, run_statsmodels
from kalmanbc.evaluation.validate.run import (
    format_table,
    run_nonlinear_validation,
    run_validation,
)
from kalmanbc.evaluation.validate.systems import (
    NONLINEAR_MAX_LENGTH,
    NonlinearSystem,
    PendulumModel,
    RadarModel,
    RandomModel,
    RangeBearingModel,
    System,
    filterpy_scenarios,
    nonlinear_scenarios,
    partial_system,
    random_nonlinear_system,
    random_system,
)

__all__ = [
    "ILL_SMOOTHER_LIMIT",
    "NONLINEAR_MAX_LENGTH",
    "TOL_FILTERPY_ILL",
    "TOL_FILTERPY_WELL",
    "TOL_FINITE_DIFFERENCE",
    "TOL_LINEAR_EQUAL",
    "TOL_NONLINEAR",
    "TOL_TORCH32",
    "TOL_TORCH64",
    "WELL_CONDITIONED",
    "NonlinearSystem",
    "PendulumModel",
    "RadarModel",
    "RandomModel",
    "RangeBearingModel",
    "System",
    "dynamic_range",
    "filterpy_scenarios",
    "format_table",
    "gradcheck_filter",
    "gradcheck_nonlinear",
    "max_cond_S",
    "nonlinear_scenarios",
    "partial_system",
    "random_nonlinear_system",
    "random_system",
    "run_filterpy",
    "run_nonlinear_validation",
    "run_statsmodels",
    "run_validation",
]
