"""Calibration of continuous actions: metrics and calibrators of per-dimension Gaussians.

The predictive distribution of action dimension d at decision i is a Gaussian in an unsquashed
space, optionally followed by the tanh squashing of the policy heads::

    u_id ~ N(μ_id, σ_id²),     a_id = g_d(u_id) = l_d + (h_d - l_d) (tanh(u_id) + 1) / 2
                                        = l_d + (h_d - l_d) expit(2 u_id)

with ``mu``, ``sigma`` and ``actions`` of shape ``(N, k)`` and the bounds ``low`` = l, ``high`` = h
of shape ``(k,)`` (both or neither; without them a = u, a plain Gaussian). A policy with a full
(Cholesky) covariance enters with σ_id = sqrt(Σ_i,dd): everything here is per dimension, on the
marginals (tanh acts on each dimension alone, so the marginal of a squashed joint Gaussian is the
squashed marginal).

Inverse and density. With v = (a - l) / (h - l) ∈ (0, 1), u = g⁻¹(a) = logit(v) / 2 and
g'(u) = 2 (h - l) v (1 - v), so

    log p(a) = log N(u; μ, σ²) - log g'(u)             (the log-det term of the change of variables)
    F(a)     = Φ((u - μ) / σ)                            (g is increasing: the PIT is the same in u)
    Q(p)     = g(μ + σ Φ⁻¹(p))                           (the quantile function)

An action exactly at a bound has u = ±∞ and density 0 or ∞. It is therefore clipped inside first:
v is clipped to ``[BOUND_EPS, 1 - BOUND_EPS]`` (``BOUND_EPS`` = 1e-6 of the width h - l), which
caps |u| at logit(1 - 10⁻⁶) / 2 ≈ 6.91 and the log-det term at log(2 (h - l) 10⁻⁶ (1 - 10⁻⁶)).
An action outside [l, h], a NaN or an infinity is an error, not clipped.

Metrics (per dimension d, means over i = 1..N; each returns a ``(k,)`` array):

``gaussian_nll``
    NLL_d = -(1/N) Σ_i log p(a_id), the squashed density with its log-det term when bounds are
    given, the Gaussian's otherwise. The joint NLL of a diagonal Gaussian is Σ_d NLL_d.
``interval_coverage``
    The central interval of level α is [Q((1 - α)/2), Q((1 + α)/2)]; a lies in it iff its PIT
    does in [(1 - α)/2, (1 + α)/2], so coverage_d(α) = (1/N) Σ_i [(1 - α)/2 ≤ p_id ≤ (1 + α)/2]
    with p_id = F_id(a_id) (for every calibrator, through its own CDF). A calibrated model covers
    α of the actions; ``INTERVAL_LEVELS`` = (0.5, 0.9, 0.95) are reported.
``pit_histogram``
    M = ``PIT_BINS`` (20) equal-width bins of the PIT, bin m = 1..M holding ((m-1)/M, m/M] and
    the first also 0, as the ECE's bins (:mod:`kalmanbc.calibration.metrics`). For a calibrated
    model the PIT is uniform on [0, 1], each bin holding N/M.
``pit_calibration_error``
    The continuous analogue of the ECE: the mean absolute difference between the empirical CDF
    Ĝ_d(τ) = (1/N) #{i: p_id ≤ τ} of the PIT and the uniform CDF τ at the M - 1 interior bin
    edges τ_j = j/M::

        PCE_d = (1/(M - 1)) Σ_{j=1..M-1} |Ĝ_d(j/M) - j/M|          (in [0, 1), 0 when calibrated)

    Ĝ_d(j/M) is the histogram's cumulative share up to bin j, so the histogram determines the
    error. |Ĝ(τ) - τ| is also the miscoverage of the one-sided interval (-∞, Q(τ)], so PCE is the
    mean miscoverage over the one-sided levels 0.05, 0.10, …, 0.95. A calibrated sample of N
    actions has E PCE ≈ (1/(M-1)) Σ_j sqrt(2 τ_j (1 - τ_j) / (π N)): 0.010 for N = 1000, 0.0023
    for N = 20 000 (the means of 300 simulated uniform samples: 0.0103, 0.0022).
``gaussian_crps``
    CRPS(F, a) = ∫ (F(y) - 1{y ≥ a})² dy, in the action's units (lower is better). For the
    Gaussian, with z = (a - μ)/σ, the closed form σ [z (2Φ(z) - 1) + 2φ(z) - 1/√π] (Gneiting and
    Raftery, 2007). For the squashed Gaussian (and any calibrated CDF) the quantile form

        CRPS = 2 ∫₀¹ (1{a < Q(p)} - p) (Q(p) - a) dp
             = 2 [∫₀^F(a) p (a - Q(p)) dp + ∫_F(a)^1 (1 - p) (Q(p) - a) dp]

    by Gauss-Legendre quadrature with ``CRPS_NODES`` (64) nodes on each of the two pieces, split
    at p = F(a) where the integrand has its kink (tested against scipy's adaptive quadrature of
    the defining integral and against Monte Carlo).

Calibrators (fitted on validation decisions). Each is a strictly increasing map r of the
standardised residual z = (u - μ)/σ: the calibrated distribution says r(z) ~ N(0, 1), so

    F̃(a) = Φ(r(z)),    log p̃(a) = log φ(r(z)) + log r'(z) - log σ - log g'(u),
    Q̃(p) = g(μ + σ r⁻¹(Φ⁻¹(p))),

and every metric above (PIT, coverage, NLL, CRPS by the quantile form) is available after it:

``raw`` (:class:`GaussianIdentityCalibrator`)
    r(z) = z: the policy's own distribution.
``variance`` (:class:`VarianceCalibrator`)
    r(z) = z / s_d, i.e. σ_id → s_d σ_id, one s_d > 0 per dimension, minimising the validation
    NLL_d. The log-det term depends on u only, not on σ, so the squashed NLL has the Gaussian's
    minimiser in u: the closed form s_d² = (1/N) Σ_i z_id², clipped to [10⁻², 10²] (tested
    against a bounded 1-D minimisation of the squashed NLL).
``isotonic`` (:class:`PITIsotonicCalibrator`)
    The recalibrated CDF R_d(F_id(a)) of Kuleshov et al. (2018), R_d non-decreasing and fitted
    on the validation PITs: the isotonic regression of the empirical CDF Ĝ_d(p_id) on p_id, which
    is Ĝ_d itself (already non-decreasing in p). Ĝ_d is a step function without a density, so R_d
    is its interpolation at K knots, piecewise linear in probit coordinates:
    R_d(p) = Φ(r_d(Φ⁻¹(p))), r_d piecewise linear through the knots (z_dj, Φ⁻¹(τ_j)), z_dj the
    validation residuals' empirical τ_j-quantile, τ_j = j/(K + 1) (j = 1..K), and linear beyond
    the end knots with the end segments' slopes. K = min(``n_knots``, N // ``MIN_PER_KNOT`` - 1)
    (99: τ = 0.01, …, 0.99), so each of the K + 1 intervals holds about N/(K + 1) ≥ 20
    validation actions; tied quantiles are merged into one knot (a jump of Ĝ becomes a steep
    segment). R_d is continuous and strictly increasing, so it has a density (r_d' is the slope
    of the segment that holds z; on a knot, the segment to its left) and an inverse. Why
    probit and not p itself: a map linear in p multiplies a whole tail by one constant and
    cannot make it heavier or lighter, and it cannot be extrapolated; in probit coordinates a
    single segment is a shift and a scale of the Gaussian, and the tails extend as the end
    segments'. On Student-t₃ actions (``docs/continuous_calibration_check.py``) the knots
    interpolated linearly in p give a test NLL of 0.910, the variance calibrator 0.755, the
    probit map 0.601.

:func:`select_continuous_calibrator` fits the three on validation decisions and keeps one by NLL
(summed over the dimensions), cross-validated over folds of whole episodes with the one-standard-
error rule when episode ids are given, exactly as :func:`kalmanbc.calibration.select_calibrator`
chooses among the discrete calibrators. :func:`save_continuous_calibrator` and
:func:`load_continuous_calibrator` write and read its JSON file. :func:`plot_pit_diagram` and
:func:`plot_coverage` draw the reliability (PIT) diagram and nominal against empirical coverage.

Every function takes numpy arrays or torch tensors (detached, moved to the CPU) and computes in
float64.

The package's modules (every name above is re-exported here):

* :mod:`~kalmanbc.calibration.continuous.distribution`: the squashing map, the input checks
  and :class:`ContinuousCalibrator`, the calibrated distribution of a residual map r.
* :mod:`~kalmanbc.calibration.continuous.calibrators`: ``raw``, ``variance`` and ``isotonic``,
  their fits and JSON form.
* :mod:`~kalmanbc.calibration.continuous.metrics`: NLL, PIT, coverage, PIT error, CRPS and the
  report.
* :mod:`~kalmanbc.calibration.continuous.selection`: the selection and the calibrator file.
* :mod:`~kalmanbc.calibration.continuous.plots`: the PIT diagram and the coverage plot.
"""

from kalmanbc.calibration.continuous.calibrators import (
    DEFAULT_N_KNOTS,
    MIN_PER_KNOT,
    GaussianIdentityCalibrator,
    PITIsotonicCalibrator,
    VarianceCalibrator,
    continuous_calibrator_from_dict,
)
from kalmanbc.calibration.continuous.distribution import (
    BOUND_EPS,
    CRPS_NODES,
    ContinuousCalibrator,
    squash,
    unsquash,
)
from kalmanbc.calibration.continuous.metrics import (
    INTERVAL_LEVELS,
    PIT_BINS,
    central_interval,
    continuous_report,
    gaussian_crps,
    gaussian_nll,
    interval_coverage,
    pit_calibration_error,
    pit_histogram,
    pit_values,
)
from kalmanbc.calibration.continuous.plots import plot_coverage, plot_pit_diagram
from kalmanbc.calibration.continuous.selection import (
    ContinuousCalibratorSelection,
    load_continuous_calibrator,
    save_continuous_calibrator,
    select_continuous_calibrator,
)

__all__ = [
    "BOUND_EPS",
    "CRPS_NODES",
    "DEFAULT_N_KNOTS",
    "INTERVAL_LEVELS",
    "MIN_PER_KNOT",
    "PIT_BINS",
    "ContinuousCalibrator",
    "ContinuousCalibratorSelection",
    "GaussianIdentityCalibrator",
    "PITIsotonicCalibrator",
    "VarianceCalibrator",
    "central_interval",
    "continuous_calibrator_from_dict",
    "continuous_report",
    "gaussian_crps",
    "gaussian_nll",
    "interval_coverage",
    "load_continuous_calibrator",
    "pit_calibration_error",
    "pit_histogram",
    "pit_values",
    "plot_coverage",
    "plot_pit_diagram",
    "save_continuous_calibrator",
    "select_continuous_calibrator",
    "squash",
    "unsquash",
]
