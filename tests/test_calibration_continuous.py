"""Continuous-action calibration: hand-computed values, binomial bounds on synthetic samples,
CRPS against Monte Carlo and numerical integrals, the calibrators, selection, files and plots.

Every synthetic sample is drawn from a known distribution with a fixed seed, so a calibrated
model's coverage must fall within binomial bounds of its level, and a miscalibrated one's
cannot.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence

import numpy as np
import pytest
import torch
from scipy import integrate
from scipy.optimize import minimize_scalar
from scipy.stats import norm

from kalmanbc import calibration as cal
from kalmanbc.calibration import continuous as cc

LOW, HIGH = np.array([-2.0, 0.0]), np.array([2.0, 1.0])


def _sample(
    n: int, scale: float = 1.0, shift: float = 0.0, bounded: bool = False, seed: int = 0
) -> tuple[np.ndarray, ...]:
    """Predicted (mu, sigma) (n, 2) and actions drawn from N(mu + shift σ, (scale σ)²) in u,
    squashed into [LOW, HIGH] when ``bounded``."""
    rng = np.random.default_rng(seed)
    mu = rng.normal(0.0, 0.7, (n, 2))
    sigma = rng.uniform(0.2, 0.8, (n, 2))
    u = mu + sigma * (shift + scale * rng.standard_normal((n, 2)))
    a = cc.squash(u, LOW, HIGH) if bounded else u
    return mu, sigma, a


def _binomial_ok(share: float, p: float, n: int, z: float = 4.0) -> bool:
    return abs(share - p) <= z * math.sqrt(p * (1 - p) / n)


# --------------------------------------------------------------------------- hand-computed values
def test_standard_normal_by_hand() -> None:
    mu, sigma = np.zeros((3, 1)), np.ones((3, 1))
    a = np.array([[0.0], [1.959963984540054], [-1.0]])
    np.testing.assert_allclose(cc.pit_values(mu, sigma, a)[:, 0], [0.5, 0.975, norm.cdf(-1)])
    nll = cal.GaussianIdentityCalibrator(1).nll_terms(mu, sigma, a)[:, 0]
    np.testing.assert_allclose(nll, 0.5 * math.log(2 * math.pi) + 0.5 * a[:, 0] ** 2)
    # CRPS of N(0, 1) at 0: 2φ(0) - 1/√π = (√2 - 1)/√π.
    crps0 = cal.GaussianIdentityCalibrator(1).crps_terms(mu, sigma, a)[0, 0]
    assert crps0 == pytest.approx((math.sqrt(2) - 1) / math.sqrt(math.pi), rel=1e-12)
    lower, upper = cc.central_interval(mu, sigma, 0.9)
    np.testing.assert_allclose(upper[:, 0], 1.6448536269514722)
    np.testing.assert_allclose(lower, -upper)


def test_squashed_density_by_hand_and_normalised() -> None:
    # Bounds [-1, 1], N(0, 1) in u: a = tanh(u), g'(u) = 1 - tanh(u)², so at u = 0 the NLL is the
    # Gaussian's and at u = 1 it adds log(1 - tanh(1)²).
    lo, hi = np.array([-1.0]), np.array([1.0])
    mu, sigma = np.zeros((2, 1)), np.ones((2, 1))
    a = np.array([[0.0], [math.tanh(1.0)]])
    nll = cc.GaussianIdentityCalibrator(1).nll_terms(mu, sigma, a, lo, hi)[:, 0]
    half_log_2pi = 0.5 * math.log(2 * math.pi)
    np.testing.assert_allclose(
        nll, [half_log_2pi, half_log_2pi + 0.5 + math.log(1 - math.tanh(1.0) ** 2)], rtol=1e-12
    )
    np.testing.assert_allclose(cc.pit_values(mu, sigma, a, lo, hi)[:, 0], [0.5, norm.cdf(1.0)])
    # The squashed density integrates to the Gaussian's mass between the clip points (the
    # log-det term is right); below and above them it is the clip point's density.
    cal1 = cc.GaussianIdentityCalibrator(1)
    u_clip = 0.5 * math.log((1 - cc.BOUND_EPS) / cc.BOUND_EPS)
    lo_in, hi_in = (float(cc.squash(v, -2.0, 3.0)) for v in (-u_clip, u_clip))
    for m, s in [(0.3, 0.5), (1.2, 0.3), (-0.4, 1.5)]:

        def dens(y: float, m: float = m, s: float = s) -> float:
            return float(np.exp(cal1.log_density([[m]], [[s]], [[y]], [-2.0], [3.0]))[0, 0])

        mass = norm.cdf(u_clip, m, s) - norm.cdf(-u_clip, m, s)
        total = integrate.quad(dens, lo_in, hi_in, limit=200, epsabs=1e-12)[0]
        assert total == pytest.approx(mass, abs=1e-8)
    # The plain Gaussian NLL per dimension sums to the joint NLL of the diagonal Gaussian.
    mu2, sigma2, a2 = _sample(50)
    joint = -np.mean(norm.logpdf(a2, mu2, sigma2).sum(axis=1))
    assert cc.gaussian_nll(mu2, sigma2, a2).sum() == pytest.approx(joint, rel=1e-12)


def test_actions_at_the_bounds_are_clipped_inside() -> None:
    mu, sigma = np.zeros((2, 2)), np.ones((2, 2))
    at = np.array([LOW, HIGH])
    eps = cc.BOUND_EPS
    inside = np.array([LOW + eps * (HIGH - LOW), HIGH - eps * (HIGH - LOW)])
    c = cc.GaussianIdentityCalibrator(2)
    for f in (c.nll_terms, c.pit, c.crps_terms):
        v, w = f(mu, sigma, at, LOW, HIGH), f(mu, sigma, inside, LOW, HIGH)
        assert np.isfinite(v).all()
        np.testing.assert_allclose(v, w, rtol=1e-9)
    # |u| at the clip is logit(1 - ε)/2.
    u, _ = cc.unsquash(at, LOW, HIGH)
    np.testing.assert_allclose(np.abs(u), 0.5 * math.log((1 - eps) / eps))


# --------------------------------------------------------------------------- coverage and PIT
@pytest.mark.parametrize("bounded", [False, True])
def test_calibrated_sample_covers_its_levels(bounded: bool) -> None:
    n = 20_000
    mu, sigma, a = _sample(n, bounded=bounded, seed=1)
    lo, hi = (LOW, HIGH) if bounded else (None, None)
    pit = cc.pit_values(mu, sigma, a, lo, hi)
    levels = (0.5, 0.8, 0.9, 0.95)
    cov = cc.interval_coverage(pit, levels)
    assert cov.shape == (4, 2)
    for alpha, row in zip(levels, cov, strict=True):
        assert all(_binomial_ok(float(c), alpha, n) for c in row), (alpha, row)
    assert (cc.pit_calibration_error(pit) < 0.01).all()
    # Coverage through the PIT equals "the action lies in the central interval".
    lower, upper = cc.central_interval(mu, sigma, 0.9, lo, hi)
    np.testing.assert_allclose(((a >= lower) & (a <= upper)).mean(axis=0), cov[2])


def test_pit_histogram_and_error_by_hand() -> None:
    # M = 4 bins: (0, .25], (.25, .5], (.5, .75], (.75, 1], 0 in the first.
    pit = np.array([[0.0], [0.25], [0.3], [0.5], [0.6], [0.9], [1.0], [0.95]])
    edges, counts = cc.pit_histogram(pit, 4)
    np.testing.assert_allclose(edges, [0, 0.25, 0.5, 0.75, 1])
    assert counts[:, 0].tolist() == [2, 2, 1, 3]
    # Ĝ at .25, .5, .75 = 2/8, 4/8, 5/8: |0|, |0|, |5/8 - 6/8| -> mean 1/24.
    assert cc.pit_calibration_error(pit, 4)[0] == pytest.approx(1 / 24)
    # All PITs at 1/2: Ĝ = 0, 1, 1 at the edges .25, .5, .75 -> (0.25 + 0.5 + 0.25)/3.
    assert cc.pit_calibration_error(np.full((10, 1), 0.5), 4)[0] == pytest.approx(1 / 3)


def test_overconfidence_lowers_coverage_and_variance_scaling_restores_it() -> None:
    for bounded in (False, True):
        lo, hi = (LOW, HIGH) if bounded else (None, None)
        val = _sample(20_000, scale=1.6, bounded=bounded, seed=2)
        test = _sample(20_000, scale=1.6, bounded=bounded, seed=3)
        raw = cc.interval_coverage(cc.pit_values(*test, lo, hi), 0.9)[0]
        assert (raw < 0.80).all()  # the truth is 1.6 times wider: P(|Z| < 1.645/1.6) = 0.70
        v = cc.VarianceCalibrator.fit(*val, lo, hi)
        np.testing.assert_allclose(v.scale, 1.6, rtol=0.02)
        fixed = cc.interval_coverage(v.pit(*test, lo, hi), (0.5, 0.9, 0.95))
        assert ((fixed[1] >= 0.88) & (fixed[1] <= 0.92)).all(), fixed
        assert (np.abs(fixed[0] - 0.5) < 0.02).all() and (np.abs(fixed[2] - 0.95) < 0.01).all()
        assert (v.nll(*test, lo, hi) < cc.gaussian_nll(*test, lo, hi)).all()


def test_variance_closed_form_minimises_the_squashed_nll() -> None:
    mu, sigma, a = _sample(3000, scale=0.7, shift=0.3, bounded=True, seed=4)
    v = cc.VarianceCalibrator.fit(mu, sigma, a, LOW, HIGH)
    for d in range(2):

        def nll(log_s: float, d: int = d) -> float:
            s = np.ones(2)
            s[d] = math.exp(log_s)
            return float(cc.VarianceCalibrator(s).nll(mu, sigma, a, LOW, HIGH)[d])

        res = minimize_scalar(
            nll, bounds=(math.log(1e-2), math.log(1e2)), method="bounded", options={"xatol": 1e-9}
        )
        assert v.scale[d] == pytest.approx(math.exp(res.x), rel=1e-6)


def test_isotonic_recalibration_fixes_what_one_scale_cannot() -> None:
    # Biased and too wide: the truth is N(mu + 0.5σ, (0.6σ)²). One scale cannot remove the bias.
    for bounded in (False, True):
        lo, hi = (LOW, HIGH) if bounded else (None, None)
        val = _sample(20_000, scale=0.6, shift=0.5, bounded=bounded, seed=5)
        test = _sample(20_000, scale=0.6, shift=0.5, bounded=bounded, seed=6)
        raw = cc.pit_calibration_error(cc.pit_values(*test, lo, hi))
        v = cc.VarianceCalibrator.fit(*val, lo, hi)
        iso = cc.PITIsotonicCalibrator.fit(*val, lo, hi)
        pce_v = cc.pit_calibration_error(v.pit(*test, lo, hi))
        pce_iso = cc.pit_calibration_error(iso.pit(*test, lo, hi))
        assert (raw > 0.1).all() and (pce_v > 0.05).all()
        assert (pce_iso < 0.02).all(), pce_iso
        cov = cc.interval_coverage(iso.pit(*test, lo, hi), 0.9)[0]
        assert ((cov >= 0.88) & (cov <= 0.92)).all()
        assert (iso.nll(*test, lo, hi) < v.nll(*test, lo, hi)).all()


def test_a_two_knot_isotonic_map_is_a_shifted_scaled_gaussian() -> None:
    # r(z) = (z - b)/c through the knots z = ±1 and beyond them: the calibrated distribution is
    # N(μ + bσ, (cσ)²), so PIT, density, quantile and the CRPS (quadrature here, the closed form
    # for the Gaussian) must all equal that Gaussian's.
    b, c = 0.4, 1.7
    iso = cc.PITIsotonicCalibrator([[-1.0, 1.0]], [[(-1 - b) / c, (1 - b) / c]])
    mu, sigma, a = (x[:, :1] for x in _sample(200, scale=1.5, seed=20))
    raw = cc.GaussianIdentityCalibrator(1)
    shifted = (mu + b * sigma, c * sigma)
    np.testing.assert_allclose(iso.pit(mu, sigma, a), raw.pit(*shifted, a), rtol=1e-12)
    np.testing.assert_allclose(iso.nll_terms(mu, sigma, a), raw.nll_terms(*shifted, a), rtol=1e-12)
    np.testing.assert_allclose(iso.quantile(mu, sigma, 0.8), raw.quantile(*shifted, 0.8))
    np.testing.assert_allclose(iso.crps_terms(mu, sigma, a), raw.crps_terms(*shifted, a), rtol=2e-5)
    # And squashed: the same Gaussian in u.
    ab = cc.squash(a, LOW[:1], HIGH[:1])
    np.testing.assert_allclose(
        iso.nll_terms(mu, sigma, ab, LOW[:1], HIGH[:1]),
        raw.nll_terms(*shifted, ab, LOW[:1], HIGH[:1]),
        rtol=1e-12,
    )


def test_isotonic_follows_heavy_tails_a_scale_cannot() -> None:
    rng = np.random.default_rng(21)

    def split(n: int) -> tuple[np.ndarray, ...]:
        mu, sigma = rng.normal(0, 0.7, (n, 1)), rng.uniform(0.2, 0.8, (n, 1))
        return mu, sigma, mu + sigma * rng.standard_t(3, (n, 1))

    val, test = split(10_000), split(10_000)
    iso, v = cc.PITIsotonicCalibrator.fit(*val), cc.VarianceCalibrator.fit(*val)
    assert iso.nll(*test)[0] < v.nll(*test)[0] - 0.1
    assert cc.pit_calibration_error(iso.pit(*test))[0] < 0.01
    assert cc.pit_calibration_error(v.pit(*test))[0] > 0.03


def test_isotonic_density_quantile_and_pit_agree() -> None:
    val = _sample(2000, scale=0.6, shift=0.5, bounded=True, seed=7)
    iso = cc.PITIsotonicCalibrator.fit(*val, LOW, HIGH, n_knots=10)
    assert [z.size for z in iso.z] == [10, 10]
    m, s = [[0.2, -0.3]], [[0.5, 0.4]]
    # The recalibrated density integrates to 1 and its integral up to a is the calibrated PIT.
    for d, (lo, hi) in enumerate(zip(LOW, HIGH, strict=True)):

        def dens(y: float, d: int = d) -> float:
            a = np.array([[0.0, 0.5]])
            a[0, d] = y
            return float(np.exp(iso.log_density(m, s, a, LOW, HIGH))[0, d])

        knots = cc.squash(m[0][d] + s[0][d] * iso.z[d], lo, hi)
        total = integrate.quad(dens, lo, hi, points=knots, limit=400)[0]
        assert total == pytest.approx(1.0, abs=1e-5)
        a_mid = lo + 0.6 * (hi - lo)
        part = integrate.quad(dens, lo, a_mid, points=knots[knots < a_mid], limit=400)[0]
        a = np.array([[0.0, 0.5]])
        a[0, d] = a_mid
        assert iso.pit(m, s, a, LOW, HIGH)[0, d] == pytest.approx(part, abs=1e-5)
    # quantile inverts the PIT; the interval's ends have the PITs (1 ∓ α)/2.
    q = iso.quantile(m, s, 0.3, LOW, HIGH)
    np.testing.assert_allclose(iso.pit(m, s, q, LOW, HIGH), 0.3, atol=1e-9)
    lower, upper = iso.interval(m, s, 0.9, LOW, HIGH)
    np.testing.assert_allclose(iso.pit(m, s, lower, LOW, HIGH), 0.05, atol=1e-9)
    np.testing.assert_allclose(iso.pit(m, s, upper, LOW, HIGH), 0.95, atol=1e-9)


def test_samples_follow_the_calibrated_distribution() -> None:
    mu, sigma, _ = _sample(5000, bounded=True, seed=8)
    val = _sample(5000, scale=0.6, shift=0.5, bounded=True, seed=9)
    for c in (cc.VarianceCalibrator([1.4, 0.7]), cc.PITIsotonicCalibrator.fit(*val, LOW, HIGH)):
        draw = c.sample(mu, sigma, LOW, HIGH, seed=3)
        np.testing.assert_array_equal(draw, c.sample(mu, sigma, LOW, HIGH, seed=3))
        assert ((draw >= LOW) & (draw <= HIGH)).all()
        assert (cc.pit_calibration_error(c.pit(mu, sigma, draw, LOW, HIGH)) < 0.015).all()


# --------------------------------------------------------------------------- CRPS
def _crps_integral(
    cdf: Callable[[float], float], a: float, lo: float, hi: float, kinks: Sequence[float] = ()
) -> float:
    """∫ (F(y) - 1{y ≥ a})² dy over [lo, hi] by adaptive quadrature, split at a and at F's
    ``kinks``."""
    left_pts = [k for k in kinks if lo < k < a] or None
    right_pts = [k for k in kinks if a < k < hi] or None
    left = integrate.quad(lambda y: cdf(y) ** 2, lo, a, points=left_pts, limit=400)[0]
    right = integrate.quad(lambda y: (1 - cdf(y)) ** 2, a, hi, points=right_pts, limit=400)[0]
    return left + right


def test_gaussian_crps_against_monte_carlo_and_the_integral() -> None:
    rng = np.random.default_rng(10)
    mu, sigma, a = rng.normal(size=(4, 1)), rng.uniform(0.3, 2.0, (4, 1)), rng.normal(size=(4, 1))
    crps = cc.GaussianIdentityCalibrator(1).crps_terms(mu, sigma, a)[:, 0]
    for i in range(4):
        m, s, y = mu[i, 0], sigma[i, 0], a[i, 0]
        ref = _crps_integral(lambda t, m=m, s=s: norm.cdf(t, m, s), y, m - 12 * s, m + 12 * s)
        assert crps[i] == pytest.approx(ref, rel=1e-7)
        # E|X - a| - E|X - X'|/2 with 400 000 draws: a standard error of about 0.2 % of σ.
        x, x2 = m + s * rng.standard_normal((2, 400_000))
        mc = np.abs(x - y).mean() - 0.5 * np.abs(x - x2).mean()
        assert crps[i] == pytest.approx(mc, abs=0.01 * s)


def test_squashed_crps_against_monte_carlo_and_the_integral() -> None:
    rng = np.random.default_rng(11)
    lo, hi = np.array([-2.0]), np.array([3.0])
    cases = [(0.3, 0.7, 1.1), (1.5, 0.2, 2.95), (-0.5, 2.0, -1.9), (0.0, 0.05, 0.5), (2.5, 1, 3.0)]
    c = cc.GaussianIdentityCalibrator(1)
    for m, s, y in cases:
        got = c.crps_terms([[m]], [[s]], [[y]], lo, hi)[0, 0]
        yc = float(cc.squash(cc.unsquash([[y]], lo, hi)[0], lo, hi)[0, 0])  # clipped inside

        def cdf(t: float, m: float = m, s: float = s) -> float:
            return float(norm.cdf((cc.unsquash([[t]], lo, hi)[0][0, 0] - m) / s))

        assert got == pytest.approx(_crps_integral(cdf, yc, -2.0, 3.0), rel=1e-5, abs=1e-8)
        x, x2 = cc.squash(m + s * rng.standard_normal((2, 400_000)), lo, hi)
        mc = np.abs(x - y).mean() - 0.5 * np.abs(x - x2).mean()
        assert got == pytest.approx(mc, abs=0.01 * max(float(np.std(x)), 1e-3))


def test_calibrated_crps_against_the_integral() -> None:
    val = _sample(2000, scale=0.6, shift=0.5, seed=12)
    iso = cc.PITIsotonicCalibrator.fit(*val, n_knots=10)
    v = cc.VarianceCalibrator([0.6, 1.3])
    m, s, y = [[0.2, -0.4]], [[0.5, 0.8]], [[0.5, -1.0]]
    for calib in (iso, v):
        got = calib.crps_terms(m, s, y)[0]
        for d in range(2):

            def cdf(t: float, d: int = d, calib: cc.ContinuousCalibrator = calib) -> float:
                a = np.array([[0.0, 0.0]])
                a[0, d] = t
                return float(calib.pit(m, s, a)[0, d])

            md, sd = m[0][d], s[0][d]
            kinks = md + sd * iso.z[d] if calib is iso else ()
            ref = _crps_integral(cdf, y[0][d], md - 15 * sd, md + 15 * sd, kinks)
            assert got[d] == pytest.approx(ref, rel=1e-4), (calib.kind, d)


# --------------------------------------------------------------------------- selection, files
def test_selection_picks_by_cross_validated_nll() -> None:
    episodes = np.arange(6000) // 60
    calibrated = _sample(6000, seed=13)
    sel = cc.select_continuous_calibrator(*calibrated, episodes=episodes)
    assert sel.criterion == "cv_nll" and sel.n_folds == 3 and sel.best == "raw"
    wide = _sample(6000, scale=1.5, bounded=True, seed=14)
    sel = cc.select_continuous_calibrator(*wide, LOW, HIGH, episodes=episodes)
    assert sel.best == "variance", sel.figures
    skewed = _sample(6000, scale=0.6, shift=0.5, bounded=True, seed=15)
    sel = cc.select_continuous_calibrator(*skewed, LOW, HIGH, episodes=episodes)
    assert sel.best == "isotonic", sel.figures
    fig = sel.figures
    assert fig["isotonic"]["cv_nll"] < fig["variance"]["cv_nll"] < fig["raw"]["cv_nll"]
    assert fig["raw"]["nll"] == pytest.approx(sum(fig["raw"]["nll_per_dim"]))
    # Without episodes: in-sample NLL, no isotonic candidate.
    sel = cc.select_continuous_calibrator(*wide, LOW, HIGH)
    assert sel.criterion == "nll" and "isotonic" not in sel.calibrators
    assert sel.best == "variance" and any("isotonic" in note for note in sel.notes)
    # The same seed gives the same figures.
    again = cc.select_continuous_calibrator(*skewed, LOW, HIGH, episodes=episodes)
    sel2 = cc.select_continuous_calibrator(*skewed, LOW, HIGH, episodes=episodes)
    assert again.to_dict() == sel2.to_dict()


def test_cross_validation_fits_on_whole_episodes(monkeypatch: pytest.MonkeyPatch) -> None:
    # Interleaved episodes of unequal lengths with ids that are not 0..E-1; mu's second column
    # names the row, so a spy on the variance fit sees which rows each fit got.
    rng = np.random.default_rng(22)
    ids = rng.choice(1000, 7, replace=False)
    ep = rng.permutation(np.repeat(ids, rng.integers(5, 40, 7)))
    n = len(ep)
    mu = np.stack([np.zeros(n), np.arange(n, dtype=float)], axis=1)
    sigma, a = np.ones((n, 2)), mu + rng.standard_normal((n, 2))
    fitted_on: list[np.ndarray] = []
    real = cc.VarianceCalibrator.fit

    def spy(m: np.ndarray, *args: object) -> cc.VarianceCalibrator:
        fitted_on.append(np.asarray(m)[:, 1].astype(int))
        return real(m, *args)

    monkeypatch.setattr(cc.VarianceCalibrator, "fit", spy)
    sel = cc.select_continuous_calibrator(mu, sigma, a, episodes=ep, n_folds=3)
    assert sel.n_folds == 3 and len(fitted_on) == 4  # the refit on everything and 3 folds
    assert fitted_on[0].tolist() == list(range(n))
    held_out = []
    for rows in fitted_on[1:]:
        train = np.isin(np.arange(n), rows)
        for e in ids:  # each episode wholly in the fit or wholly held out
            assert len(set(train[ep == e])) == 1
        held_out.append(np.flatnonzero(~train))
    assert sorted(np.concatenate(held_out).tolist()) == list(range(n))


def test_save_load_round_trip_and_wrong_files(tmp_path) -> None:
    val = _sample(2000, scale=0.6, shift=0.5, bounded=True, seed=16)
    sel = cc.select_continuous_calibrator(*val, LOW, HIGH, episodes=np.arange(2000) // 50)
    test = _sample(500, seed=17, bounded=True)
    for calib in sel.calibrators.values():
        path = cc.save_continuous_calibrator(tmp_path / "calibrator.json", calib, sel)
        back = cc.load_continuous_calibrator(path)
        assert back == calib and type(back) is type(calib)
        np.testing.assert_array_equal(back.nll(*test, LOW, HIGH), calib.nll(*test, LOW, HIGH))
        assert json.loads(path.read_text())["selection"]["best"] == sel.best
    # A discrete calibrator file is refused by the continuous loader, and the reverse.
    discrete = cal.save_calibrator(tmp_path / "discrete.json", cal.TemperatureCalibrator(1.5))
    with pytest.raises(ValueError, match=r"expected a kalmanbc\.continuous_calibrator file"):
        cc.load_continuous_calibrator(discrete)
    with pytest.raises(ValueError, match=r"expected a kalmanbc\.calibrator file"):
        cal.load_calibrator(tmp_path / "calibrator.json")
    with pytest.raises(ValueError, match="kind in"):
        cc.continuous_calibrator_from_dict({"kind": "temperature", "temperature": 1.0})


def test_torch_inputs_and_the_report() -> None:
    mu, sigma, a = _sample(300, scale=1.3, bounded=True, seed=18)
    v = cc.VarianceCalibrator.fit(mu, sigma, a, LOW, HIGH)
    t = [torch.from_numpy(x).float() for x in (mu, sigma, a)]
    np.testing.assert_allclose(
        v.nll(*t, torch.tensor(LOW), torch.tensor(HIGH)), v.nll(mu, sigma, a, LOW, HIGH), rtol=1e-5
    )
    scaled = v.scale_sigma(t[1])
    assert isinstance(scaled, torch.Tensor) and scaled.dtype == torch.float32
    np.testing.assert_allclose(scaled.numpy(), sigma * v.scale, rtol=1e-6)
    with pytest.raises(ValueError, match="not a variance calibrator"):
        cc.PITIsotonicCalibrator.fit(mu, sigma, a, LOW, HIGH).scale_sigma(sigma)
    report = cc.continuous_report(mu, sigma, a, LOW, HIGH, calibrator=v)
    json.dumps(report)
    raw, calibrated = report["raw"], report["calibrated"]
    assert set(raw["coverage"]) == {"0.5", "0.9", "0.95"}
    assert raw["nll"] == pytest.approx(cc.gaussian_nll(mu, sigma, a, LOW, HIGH).sum())
    assert calibrated["nll"] < raw["nll"]
    np.testing.assert_allclose(raw["crps_per_dim"], cc.gaussian_crps(mu, sigma, a, LOW, HIGH))
    assert np.asarray(raw["pit_histogram"]["count"]).sum(axis=1).tolist() == [300, 300]


def test_plots_write_pngs(tmp_path) -> None:
    mu, sigma, a = _sample(2000, scale=1.5, seed=19)
    v = cc.VarianceCalibrator.fit(mu, sigma, a)
    pits = {"raw": cc.pit_values(mu, sigma, a), v.describe(): v.pit(mu, sigma, a)}
    for path in (
        # One panel: matplotlib's layout of each extra panel costs about a second here.
        cc.plot_pit_diagram(tmp_path / "pit.png", {"raw": pits["raw"]}, title="synthetic"),
        cc.plot_coverage(tmp_path / "coverage.png", pits),
    ):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="panels: expected at least one"):
        cc.plot_pit_diagram(tmp_path / "x.png", {})
    with pytest.raises(ValueError, match=r"curves\['bad'\]: expected PIT values"):
        cc.plot_coverage(tmp_path / "x.png", {"bad": np.array([0.5, 1.5])})


# --------------------------------------------------------------------------- argument errors
def test_argument_errors_name_the_argument() -> None:
    mu, sigma, a = np.zeros((4, 2)), np.ones((4, 2)), np.zeros((4, 2))
    f = cc.gaussian_nll
    cases = [
        ((mu[:, 0], sigma, a), r"mu: expected shape \(N, k\) with N >= 1 and k >= 1, got \(4,\)"),
        ((mu, sigma[:3], a), r"sigma: expected shape \(4, 2\) \(N, k\) to match mu, got \(3, 2\)"),
        ((mu, sigma, a[:, :1]), r"actions: expected shape \(4, 2\) \(N, k\) .*, got \(4, 1\)"),
        (
            (mu, np.where(np.eye(4, 2) > 0, 0.0, 1.0), a),
            r"sigma: expected values > 0, got 0.0 at row 0",
        ),
        ((mu, -sigma, a), r"sigma: expected values > 0, got -1.0 at row 0, dimension 0"),
        (
            (mu, sigma, np.array([[0, 0], [0, np.nan], [0, 0], [0, 0]])),
            r"actions: expected finite values, got nan at row 1, dimension 1",
        ),
        ((np.full((4, 2), np.inf), sigma, a), r"mu: expected finite values"),
        ((mu, sigma, a.astype(bool)), r"actions: expected real numbers, got dtype bool"),
    ]
    for args, match in cases:
        with pytest.raises(ValueError, match=match):
            f(*args)
    out = np.array([[0.0, 0.5], [0.0, 0.5], [2.5, 0.5], [0.0, 0.5]])
    with pytest.raises(
        ValueError,
        match=r"actions: expected values inside \[low, high\], got 2.5 at row 2, dimension 0, "
        r"outside \[-2.0, 2.0\]",
    ):
        f(mu, sigma, out, LOW, HIGH)
    with pytest.raises(ValueError, match="low, high: expected both or neither, got only low"):
        f(mu, sigma, a, LOW)
    with pytest.raises(ValueError, match=r"low: expected shape \(2,\) .*, got \(3,\)"):
        f(mu, sigma, a, np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match=r"high: expected values > low, got high\[1\] = 0.0"):
        f(mu, sigma, a, np.array([-1.0, 0.0]), np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match=r"level: expected a number in \(0, 1\), got 1.0"):
        cc.central_interval(mu, sigma, 1.0)
    with pytest.raises(ValueError, match=r"levels: expected a number in \(0, 1\), got 0"):
        cc.interval_coverage(np.full((4, 2), 0.5), (0.9, 0))
    with pytest.raises(ValueError, match=r"pit: expected values in \[0, 1\]"):
        cc.pit_calibration_error(np.full((4, 2), 1.5))
    with pytest.raises(ValueError, match="n_bins: expected an int >= 2, got 1"):
        cc.pit_histogram(np.full((4, 2), 0.5), 1)
    with pytest.raises(
        ValueError, match=r"mu: expected 2 action dimensions .*, got shape \(4, 3\)"
    ):
        cc.VarianceCalibrator([1.0, 2.0]).nll(np.zeros((4, 3)), np.ones((4, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="scale: expected a list of k >= 1 finite numbers > 0"):
        cc.VarianceCalibrator([1.0, 0.0])
    with pytest.raises(ValueError, match=r"z\[0\], w\[0\]: expected strictly increasing knots"):
        cc.PITIsotonicCalibrator([[-1.0, 0.5, 0.5, 1.0]], [[-1.0, 0.2, 0.4, 1.0]])
    with pytest.raises(
        ValueError, match=r"episodes: expected shape \(4,\) to match mu, got \(3,\)"
    ):
        cc.select_continuous_calibrator(mu, sigma, a, episodes=np.arange(3))
