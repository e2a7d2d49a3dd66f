"""The reference and torch Kalman filters: agreement with filterpy and each other, structure
(batching, time variation, missing data), numerical health, gradients and torch.compile."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter as FilterpyKF

from kalmanbc.evaluation.validate import random_system, run_validation
from kalmanbc.filters import KalmanFilter, reference, torchkf
from kalmanbc.filters.torchkf import _dispatch, _linalg, parallel


def _system(seed: int = 0, n: int = 4, m: int = 2, T: int = 30):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    F = A / np.abs(np.linalg.eigvals(A)).max() * 0.9
    H = rng.standard_normal((m, n))
    Q = 0.1 * (lambda G: G @ G.T)(rng.standard_normal((n, n)))
    R = np.eye(m) * 0.5
    x0, P0 = rng.standard_normal(n), np.eye(n)
    zs = rng.standard_normal((T, m))
    return F, H, Q, R, x0, P0, zs


def _sym(a):
    """The symmetric part: gradcheck's perturbations of a covariance stay symmetric."""
    return 0.5 * (a + a.mT)


def _t(*arrays, dtype=torch.float64):
    return [
        None if a is None else torch.as_tensor(np.ascontiguousarray(a), dtype=dtype) for a in arrays
    ]


@pytest.mark.slow
def test_validation_against_filterpy_small():
    """A smaller version of `kalmanbc validate`: every comparison within its tolerance."""
    report = run_validation(
        n_cases=40, max_length=200, seed=1, progress=False, dkf_cases=0, nonlinear_cases=0
    )  # (the non-linear rows: tests/test_nonlinear_filters.py)
    rows = report["comparisons"]
    for name in ("filter_vs_filterpy", "smoother_vs_filterpy", "torch64_vs_reference",
                 "torch32_vs_reference", "torch64_smoother_vs_reference"):  # fmt: skip
        assert rows[name]["cases"] > 0, name
    bad = {k: v.get("worst", v) for k, v in rows.items() if not v["passed"]}
    assert report["passed"], bad
    assert {"control", "time-varying", "missing", "ill-conditioned R"} <= set(report["tags"])


def test_step_functions_match_filterpy_predict_update():
    F, H, Q, R, x0, P0, zs = _system()
    kf = FilterpyKF(dim_x=4, dim_z=2)
    kf.F, kf.H, kf.Q, kf.R, kf.x, kf.P = F, H, Q, R, x0[:, None].copy(), P0.copy()
    ours = KalmanFilter(4, 2)
    ours.F, ours.H, ours.Q, ours.R, ours.x, ours.P = F, H, Q, R, x0.copy(), P0.copy()
    x_t, P_t = _t(x0, P0)
    for z in zs:
        kf.predict()
        kf.update(z[:, None])
        ours.predict()
        ours.update(z)
        x_t, P_t = torchkf.predict(x_t, P_t, *_t(F, Q))
        u = torchkf.update(x_t, P_t, *_t(z, H, R))
        x_t, P_t = u.x, u.P
        np.testing.assert_allclose(ours.x, kf.x[:, 0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ours.P, kf.P, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ours.log_likelihood, kf.log_likelihood, rtol=1e-12)
        np.testing.assert_allclose(ours.K, kf.K, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(x_t.numpy(), ours.x, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(float(u.log_likelihood), ours.log_likelihood, rtol=1e-12)
    np.testing.assert_allclose(ours.nis, float(u.nis), rtol=1e-12)


@pytest.mark.parametrize("module", [reference, torchkf], ids=["numpy", "torch"])
def test_batch_equals_loop_over_sequences(module):
    """A (3, 2) batch with per-sequence P0 gives what each sequence gives alone."""
    F, H, Q, R, x0, P0, _ = _system(T=25)
    rng = np.random.default_rng(5)
    zs = rng.standard_normal((3, 2, 25, 2))
    P0s = np.stack([P0 * (1 + i) for i in range(2)])  # (2, n, n) broadcasts against (3, 2)
    conv = (lambda *a: _t(*a)) if module is torchkf else (lambda *a: a)
    res = module.kalman_filter(*conv(zs, F, H, Q, R, x0, P0s))
    for i in range(3):
        for j in range(2):
            one = module.kalman_filter(*conv(zs[i, j], F, H, Q, R, x0, P0s[j]))
            for a, b in zip(res, one, strict=True):
                np.testing.assert_allclose(
                    np.asarray(a[i, j]), np.asarray(b), rtol=1e-12, atol=1e-12
                )


def test_shared_covariance_path_equals_general_path():
    """Shared matrices run the covariance recursion once; forcing a batched P0 must agree."""
    F, H, Q, R, x0, P0, _ = _system()
    zs = np.random.default_rng(2).standard_normal((8, 30, 2))
    for module, conv in ((reference, lambda *a: a), (torchkf, _t)):
        shared = module.kalman_filter(*conv(zs, F, H, Q, R, x0, P0))
        general = module.kalman_filter(*conv(zs, F, H, Q, R, x0, np.broadcast_to(P0, (8, 4, 4))))
        for a, b in zip(shared, general, strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13, atol=1e-13)


def test_time_varying_constant_matrices_equal_constant():
    F, H, Q, R, x0, P0, zs = _system()
    T = zs.shape[0]
    tile = lambda a: np.broadcast_to(a, (T, *a.shape)).copy()  # noqa: E731
    a = reference.kalman_filter(zs, F, H, Q, R, x0, P0)
    b = reference.kalman_filter(zs, tile(F), tile(H), tile(Q), tile(R), x0, P0)
    for u, v in zip(a, b, strict=True):
        np.testing.assert_allclose(u, v, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("module", [reference, torchkf], ids=["numpy", "torch"])
def test_missing_observations_predict_only(module):
    F, H, Q, R, x0, P0, zs = _system()
    conv = _t if module is torchkf else (lambda *a: a)
    z_nan = zs.copy()
    z_nan[[0, 7, 8]] = np.nan
    mask = np.ones(zs.shape[0], bool)
    mask[[0, 7, 8]] = False
    r_nan = module.kalman_filter(*conv(z_nan, F, H, Q, R, x0, P0))
    mask_arg = torch.as_tensor(mask) if module is torchkf else mask
    r_mask = module.kalman_filter(*conv(zs, F, H, Q, R, x0, P0), mask=mask_arg)
    for a, b in zip(r_nan, r_mask, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13, atol=1e-13)
    x, P = np.asarray(r_nan.x), np.asarray(r_nan.P)
    np.testing.assert_allclose(x[7], np.asarray(r_nan.x_prior)[7])  # not updated
    np.testing.assert_allclose(P[8], np.asarray(r_nan.P_prior)[8])
    ll = np.asarray(r_nan.log_likelihoods)
    assert ll[[0, 7, 8]].tolist() == [0.0, 0.0, 0.0]
    assert np.isnan(np.asarray(r_nan.nis)[[0, 7, 8]]).all()
    assert np.isfinite(np.asarray(r_nan.nis)[1:7]).all()
    np.testing.assert_allclose(float(r_nan.log_likelihood), ll.sum(), rtol=1e-13)


def test_joseph_form_keeps_long_tracking_symmetric_positive_definite():
    """The 2-D constant-velocity tracker over 2,000 steps: P symmetric PD throughout."""
    dt = 0.1
    F = np.kron(np.eye(2), np.array([[1.0, dt], [0.0, 1.0]]))
    Q = np.kron(np.eye(2), Q_discrete_white_noise(2, dt, 0.1))  # rank-deficient blocks: PSD
    H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    zs = np.random.default_rng(0).standard_normal((2000, 2)) * 5
    for P in (
        reference.kalman_filter(zs, F, H, Q, np.eye(2), np.zeros(4), 100 * np.eye(4)).P,
        torchkf.kalman_filter(*_t(zs, F, H, Q, np.eye(2), np.zeros(4), 100 * np.eye(4))).P.numpy(),
    ):
        assert np.array_equal(P, np.swapaxes(P, -1, -2))
        assert np.linalg.eigvalsh(P).min() > 0
        assert np.abs(P).max() < 1e3


def test_float32_close_to_float64_and_keeps_dtype():
    F, H, Q, R, x0, P0, zs = _system(T=200)
    r64 = reference.kalman_filter(zs, F, H, Q, R, x0, P0)
    r32 = torchkf.kalman_filter(*_t(zs, F, H, Q, R, x0, P0, dtype=torch.float32))
    assert r32.x.dtype == torch.float32 and r32.log_likelihood.dtype == torch.float32
    np.testing.assert_allclose(r32.x.numpy(), r64.x, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(float(r32.log_likelihood), r64.log_likelihood, rtol=1e-5)


@pytest.mark.slow
def test_gradcheck_every_input_including_control_and_observations():
    rng = np.random.default_rng(3)
    s = random_system(rng, 6, 1)
    while s.B is None:
        s = random_system(rng, 6, 1)
    n, m, k = s.x0.shape[0], s.zs.shape[1], s.B.shape[-1]
    T = s.T
    F = s.F if s.F.ndim == 2 else s.F[0]
    B = s.B if s.B.ndim == 2 else s.B[0]
    H = s.H if s.H.ndim == 2 else s.H[0]
    inputs = _t(
        np.nan_to_num(s.zs), F, H, np.eye(n) * 0.3, np.eye(m) * 0.5, s.x0, np.eye(n), B, s.us
    )
    inputs = [a.requires_grad_(True) for a in inputs]
    assert inputs[-1].shape == (T, k)

    def f(zs, F, H, Q, R, x0, P0, B, us):
        sym = _sym
        r = torchkf.kalman_filter(zs, F, H, sym(Q), sym(R), x0, sym(P0), B, us, validate=False)
        sm = torchkf.rts_smoother(r, F)
        return r.log_likelihood, sm.x, sm.P

    assert torch.autograd.gradcheck(f, tuple(inputs), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_the_reference_update_gives_y_zero_at_the_unobserved_entries() -> None:
    """A partial update (z_0 NaN): y is z - H x at the observed entry and 0 at the other."""
    up = reference.update(np.array([1.0, 2.0]), np.eye(2), np.array([np.nan, 1.0]), np.eye(2),
                          np.eye(2))  # fmt: skip
    np.testing.assert_array_equal(up.y, [0.0, -1.0])
    full = reference.update(np.array([1.0, 2.0]), np.eye(2), np.array([3.0, 1.0]), np.eye(2),
                            np.eye(2))  # fmt: skip
    np.testing.assert_array_equal(full.y, [2.0, -1.0])  # every entry observed: all of z - H x


@pytest.mark.slow
def test_torch_compile_traces_the_filter():
    """The filter runs under torch.compile (validate=False); aot_eager keeps the test fast."""
    F, H, Q, R, x0, P0, zs = _system(T=8)
    args = _t(zs, F, H, Q, R, x0, P0)

    def ll(*a):
        return torchkf.kalman_filter(*a, validate=False).log_likelihood

    compiled = torch.compile(ll, backend="aot_eager")
    torch.testing.assert_close(compiled(*args), ll(*args))


def test_cuda_matches_cpu(cuda):
    F, H, Q, R, x0, P0, zs = _system()
    cpu = torchkf.kalman_filter(*_t(zs, F, H, Q, R, x0, P0))
    gpu = torchkf.kalman_filter(*[a.to(cuda) for a in _t(zs, F, H, Q, R, x0, P0)])
    torch.testing.assert_close(gpu.x.cpu(), cpu.x, rtol=1e-10, atol=1e-10)


def test_rts_smoother_matches_filterpy_on_its_test_scenario():
    """filterpy's test_rts.py system, smoothed by filterpy and by both of ours."""
    rng = np.random.default_rng(0)
    zs = (np.arange(40) + 4.0 * rng.standard_normal(40))[:, None]
    F, H = np.array([[1.0, 1.0], [0.0, 1.0]]), np.array([[1.0, 0.0]])
    Q, R, x0, P0 = 0.001 * np.eye(2), 5.0 * np.eye(1), np.array([-10.0, 0.0]), 0.01 * np.eye(2)
    kf = FilterpyKF(dim_x=2, dim_z=1)
    kf.F, kf.H, kf.Q, kf.R, kf.x, kf.P = F, H, Q, R, x0[:, None].copy(), P0.copy()
    mu, cov, _, _ = kf.batch_filter(zs[:, :, None])
    xs, Ps, _, _ = kf.rts_smoother(mu, cov)
    ours = reference.rts_smoother(reference.kalman_filter(zs, F, H, Q, R, x0, P0), F)
    np.testing.assert_allclose(ours.x, xs[..., 0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ours.P, Ps, rtol=1e-12, atol=1e-12)
    tor = torchkf.rts_smoother(torchkf.kalman_filter(*_t(zs, F, H, Q, R, x0, P0)), _t(F)[0])
    np.testing.assert_allclose(tor.x.numpy(), ours.x, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("module", [reference, torchkf], ids=["numpy", "torch"])
def test_smoother_with_singular_prior_covariance(module):
    """Rank-deficient Q and P0 with a missing first observation: P⁻ is singular at step 1."""
    F = np.eye(2)
    Q = np.diag([1.0, 0.0])
    P0 = np.diag([1.0, 0.0])
    H, R = np.array([[1.0, 0.0]]), np.eye(1)
    zs = np.array([[np.nan], [1.0], [0.5], [0.2]])
    conv = _t if module is torchkf else (lambda *a: a)
    r = module.kalman_filter(*conv(zs, F, H, Q, R, np.zeros(2), P0))
    sm = module.rts_smoother(r, *conv(F))
    x, P = np.asarray(sm.x), np.asarray(sm.P)
    assert np.isfinite(x).all() and np.isfinite(P).all()
    np.testing.assert_allclose(x[:, 1], 0.0)  # the unobservable, noiseless component stays at 0
    np.testing.assert_allclose(x[-1], np.asarray(r.x)[-1])


def test_steady_state_reuse_gives_identical_results():
    """Past the bitwise steady state the covariance pass reuses P, S, K; under autograd it runs
    every step. Both must give the same numbers, bit for bit, and the reference must agree.
    Without autograd the head before the steady state is a prefix scan (_steady_scan): equal
    to the loop to rounding, its steady state expanded the same way."""
    dt = 0.1
    F = np.kron(np.eye(2), np.array([[1.0, dt], [0.0, 1.0]]))
    H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    Q, R = 0.01 * np.eye(4), 0.5 * np.eye(2)
    zs = np.random.default_rng(0).standard_normal((3, 600, 2))
    for dtype in (torch.float32, torch.float64):
        args = _t(zs, F, H, Q, R, np.zeros(4), np.eye(4), dtype=dtype)
        assert torchkf.strategy(*args).covariance == "steady_scan"
        scanned = torchkf.kalman_filter(*args)
        with torchkf.forced(covariance="loop"):
            fast = torchkf.kalman_filter(*args)
        args[1].requires_grad_(True)  # F under autograd: no reuse
        with torchkf.forced(covariance="loop"):
            full = torchkf.kalman_filter(*args)
        for a, b in zip(fast, full, strict=True):
            assert torch.equal(a, b.detach())
        assert torch.equal(fast.P[0, -1], fast.P[0, -2])  # the steady state was reached
        assert torch.equal(scanned.P[0, -1], scanned.P[0, -2])
        tol = 1e-12 if dtype == torch.float64 else 2e-5
        for a, b in zip(scanned, fast, strict=True):
            torch.testing.assert_close(a, b, rtol=tol, atol=tol)
    ref = reference.kalman_filter(zs, F, H, Q, R, np.zeros(4), np.eye(4))
    np.testing.assert_allclose(ref.P, full.P.detach().numpy(), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(ref.x, full.x.detach().numpy(), rtol=1e-11, atol=1e-12)
    # The stateful class (one predict/update per step, no reuse) agrees over the whole run.
    kf = KalmanFilter(4, 2)
    kf.F, kf.H, kf.Q, kf.R, kf.x, kf.P = F, H, Q, R, np.zeros(4), np.eye(4)
    for k, z in enumerate(zs[0]):
        kf.predict()
        kf.update(z)
        if k % 100 == 99:
            np.testing.assert_allclose(kf.P, ref.P[0, k], rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(kf.x, ref.x[0, k], rtol=1e-10, atol=1e-12)


def _select_rows_filter(zs, F, H, Q, R, x0, P0):
    """The textbook partial update, one step at a time: the observed rows of z, H and R."""
    n = x0.shape[0]
    x, P = x0, P0
    xs, Ps, lls = [], [], []
    for z in zs:
        x, P = F @ x, F @ P @ F.T + Q
        o = ~np.isnan(z)
        ll = 0.0
        if o.any():
            Ho, Ro = H[o], R[np.ix_(o, o)]
            y, S = z[o] - Ho @ x, Ho @ P @ Ho.T + Ro
            K = np.linalg.solve(S, Ho @ P).T
            x = x + K @ y
            I_KH = np.eye(n) - K @ Ho
            P = I_KH @ P @ I_KH.T + K @ Ro @ K.T
            ll = -0.5 * (o.sum() * np.log(2 * np.pi) + np.linalg.slogdet(S)[1])
            ll -= 0.5 * y @ np.linalg.solve(S, y)
        xs.append(x)
        Ps.append(P)
        lls.append(ll)
    return np.array(xs), np.array(Ps), np.array(lls)


def _partial_zs(T: int = 40, m: int = 3, seed: int = 3):
    F, H, Q, R, x0, P0, zs = _system(seed=seed, m=m, T=T)
    G = np.random.default_rng(seed).standard_normal((m, m))
    R = G @ G.T + 0.5 * np.eye(m)  # correlated noise: the selected block R_oo matters
    zs = zs.copy()
    zs[np.random.default_rng(seed + 1).random(zs.shape) < 0.3] = np.nan
    zs[4] = np.nan  # a whole step missing
    return F, H, Q, R, x0, P0, zs


@pytest.mark.parametrize("module", [reference, torchkf], ids=["numpy", "torch"])
def test_partially_missing_observation_updates_with_observed_rows(module):
    F, H, Q, R, x0, P0, zs = _partial_zs()
    partial = np.isnan(zs).any(1) & ~np.isnan(zs).all(1)
    assert partial.sum() >= 10
    conv = _t if module is torchkf else (lambda *a: a)
    r = module.kalman_filter(*conv(zs, F, H, Q, R, x0, P0))
    xs, Ps, lls = _select_rows_filter(zs, F, H, Q, R, x0, P0)
    np.testing.assert_allclose(np.asarray(r.x), xs, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(np.asarray(r.P), Ps, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(np.asarray(r.log_likelihoods), lls, rtol=1e-11, atol=1e-12)
    nis = np.asarray(r.nis)
    gone = np.isnan(zs).all(1)
    assert gone[4] and np.isnan(nis[gone]).all() and np.isfinite(nis[~gone]).all()
    # The whole-NaN step and a mask False on a partial step are predicted only, as before.
    np.testing.assert_allclose(np.asarray(r.P)[4], np.asarray(r.P_prior)[4])
    k = int(np.flatnonzero(partial)[0])
    mask = np.ones(zs.shape[0], bool)
    mask[k] = False
    rm = module.kalman_filter(
        *conv(zs, F, H, Q, R, x0, P0), mask=torch.as_tensor(mask) if module is torchkf else mask
    )
    np.testing.assert_allclose(np.asarray(rm.x)[k], np.asarray(rm.x_prior)[k])
    assert float(np.asarray(rm.log_likelihoods)[k]) == 0.0
    # The one-step update is the same partial update.
    xp, Pp = (np.asarray(a) for a in (r.x_prior[k], r.P_prior[k]))
    u = module.update(*conv(xp, Pp, zs[k], H, R))
    np.testing.assert_allclose(np.asarray(u.x), np.asarray(r.x)[k], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(float(u.log_likelihood), lls[k], rtol=1e-12)
    assert np.asarray(u.y)[np.isnan(zs[k])].tolist() == [0.0] * int(np.isnan(zs[k]).sum())


def test_partially_missing_matches_statsmodels_and_torch_matches_reference():
    pytest.importorskip("statsmodels")
    from kalmanbc.evaluation.validate import System, run_statsmodels

    F, H, Q, R, x0, P0, zs = _partial_zs(T=60)
    sm = run_statsmodels(System("partial", F, H, Q, R, x0, P0, zs))
    ref = reference.kalman_filter(zs, F, H, Q, R, x0, P0)
    tor = torchkf.kalman_filter(*_t(zs, F, H, Q, R, x0, P0))
    for key in ("x", "P", "x_prior", "P_prior", "log_likelihoods"):
        np.testing.assert_allclose(getattr(ref, key), sm[key], rtol=1e-10, atol=1e-11)
        np.testing.assert_allclose(getattr(tor, key).numpy(), getattr(ref, key), rtol=1e-12)


def test_shared_missing_pattern_keeps_the_shared_covariance_path():
    """NaNs at the same entries in every sequence: one covariance pass for the batch, equal to
    the per-sequence pass (forced by a batched P0)."""
    F, H, Q, R, x0, P0, z1 = _partial_zs(T=30)
    zs = np.random.default_rng(7).standard_normal((6, *z1.shape))
    zs[:, np.isnan(z1)] = np.nan
    for module, conv in ((reference, lambda *a: a), (torchkf, _t)):
        shared = module.kalman_filter(*conv(zs, F, H, Q, R, x0, P0))
        general = module.kalman_filter(*conv(zs, F, H, Q, R, x0, np.broadcast_to(P0, (6, 4, 4))))
        P = shared.P
        assert (P.stride(0) if module is torchkf else P.strides[0]) == 0  # one pass, broadcast
        for a, b in zip(shared, general, strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-13)


def test_periodic_missing_steps_reuse_the_covariance_orbit(monkeypatch):
    """A sensor that reports one entry every third step: the covariances reach a periodic orbit
    bit for bit, which is reused; the results equal the full recursion (under autograd)."""
    from kalmanbc.filters import _reuse

    made = []

    class Spy(_reuse.StepReuse):
        def __init__(self, *a):
            super().__init__(*a)
            made.append(self)

    monkeypatch.setattr(reference, "StepReuse", Spy)
    monkeypatch.setattr(torchkf.sequential, "StepReuse", Spy)
    F, H, Q, R, x0, P0, _ = _system(T=600)
    zs = np.random.default_rng(1).standard_normal((2, 600, 2))
    zs[:, 1::3, 1] = np.nan  # entry 1 every third step only
    zs[:, 2::3, 1] = np.nan
    zs[:, 7::10] = np.nan  # and every tenth step nothing
    ref = reference.kalman_filter(zs, F, H, Q, R, x0, P0)
    assert made[-1].hits > 400
    args = _t(zs, F, H, Q, R, x0, P0)
    fast = torchkf.kalman_filter(*args)
    assert made[-1].hits > 400
    args[1].requires_grad_(True)  # F under autograd: every step computed
    full = torchkf.kalman_filter(*args)
    assert made[-1].hits == 0
    for a, b in zip(fast, full, strict=True):  # bit for bit (NIS is NaN at the missing steps)
        torch.testing.assert_close(a, b.detach(), rtol=0, atol=0, equal_nan=True)
    np.testing.assert_allclose(fast.P.numpy(), ref.P, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(fast.x.numpy(), ref.x, rtol=1e-10, atol=1e-11)


@pytest.mark.parametrize(
    "n, m, time_varying, batch",
    [(2, 1, False, ()), (3, 2, True, (3,)), (5, 3, False, (2,))],
    ids=["n=2 shared pattern", "n=3 time-varying, per-sequence", "n=5 (LU), per-sequence"],
)
def test_the_parallel_covariance_pass_equals_the_loop(n, m, time_varying, batch):
    """Randomly missing steps and entries (no repeating pattern) or time-varying matrices over a
    long sequence: the covariance pass runs as a prefix scan; every output equals the step
    loop's and the numpy reference's to rounding."""
    rng = np.random.default_rng(n)
    T = 400
    F, H, Q, R, x0, P0, _ = _system(seed=n, n=n, m=m, T=T)
    if time_varying:
        Q = Q + 0.05 * np.abs(np.sin(np.arange(T)))[:, None, None] * np.eye(n)
        R = R * (1.0 + 0.5 * np.cos(np.arange(T)))[:, None, None]
    zs = rng.standard_normal((*batch, T, m))
    zs[..., rng.random(T) < 0.2, :] = np.nan  # whole steps missing at random
    zs[..., rng.random(T) < 0.1, 0] = np.nan  # and single entries
    args = _t(zs, F, H, Q, R, x0, P0)
    assert torchkf.strategy(*args).covariance == "parallel"
    scan = torchkf.kalman_filter(*args)
    with torchkf.forced(covariance="loop"):
        loop = torchkf.kalman_filter(*args)
    for a, b in zip(scan, loop, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12, equal_nan=True)
    ref = reference.kalman_filter(zs, F, H, Q, R, x0, P0)
    np.testing.assert_allclose(scan.P.numpy(), ref.P, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(scan.x.numpy(), ref.x, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(scan.log_likelihood.numpy(), ref.log_likelihood, rtol=1e-10)


def test_the_parallel_scans_own_covariances_equal_the_loops_in_an_ill_conditioned_case(
    monkeypatch,
):
    """The scan's elements hold Joseph-form posteriors: its own P_k (before the final step
    recomputes every output from P_{k-1}) equal the loop's to rounding even in the metric of P
    itself, ‖L⁻¹ (P_scan − P) L⁻ᵀ‖ with P = L Lᵀ, where Q ≫ R makes P ill-conditioned
    (measured 2e-15; with the elements in the simple form (I − K̄H)Q, 2e-10). The outputs do
    not show the difference (the final step hides it): this looks at the scan itself."""
    rng = np.random.default_rng(0)
    T = 512
    F, H, Q, R, x0, P0, _ = _system(seed=3, n=3, m=3, T=2)
    zs = rng.standard_normal((T, 3))
    zs[rng.random(T) < 0.2] = np.nan  # whole steps missing at random: the parallel pass
    args = _t(zs, F, H, 1e6 * Q, R, x0, P0)
    assert torchkf.strategy(*args).covariance == "parallel"
    real, seen = parallel._scan_posteriors, []
    monkeypatch.setattr(parallel, "_scan_posteriors", lambda *a: seen.append(real(*a)) or seen[-1])
    torchkf.kalman_filter(*args)
    assert len(seen) == 1
    with torchkf.forced(covariance="loop"):
        P = torchkf.kalman_filter(*args).P
    L = torch.linalg.cholesky(P)
    W = torch.linalg.solve_triangular(L, seen[0] - P, upper=False)
    W = torch.linalg.solve_triangular(L, W.mT, upper=False)
    assert float(W.abs().max()) < 1e-12


def test_the_parallel_pass_in_float32_is_as_accurate_as_the_loop():
    """In float32 the scan runs in float64 on the CPU: its error against the float64 reference
    is the loop's, not the one of float32 round-off composed over log2(T) levels."""
    F, H, Q, R, x0, P0, _ = _system(seed=3, n=2, m=1, T=2)
    rng = np.random.default_rng(3)
    zs = rng.standard_normal((1000, 1))
    zs[rng.random(1000) < 0.2] = np.nan
    ref = reference.kalman_filter(zs, F, H, Q, R, x0, P0)
    args = _t(zs, F, H, Q, R, x0, P0, dtype=torch.float32)
    assert torchkf.strategy(*args).covariance == "parallel"
    scan = torchkf.kalman_filter(*args)
    with torchkf.forced(covariance="loop"):
        loop = torchkf.kalman_filter(*args)
    for name in ("P", "x", "log_likelihoods"):
        err_scan = np.abs(getattr(scan, name).double().numpy() - getattr(ref, name)).max()
        err_loop = np.abs(getattr(loop, name).double().numpy() - getattr(ref, name)).max()
        assert err_scan <= 2 * err_loop + 1e-6, (name, err_scan, err_loop)


def test_the_parallel_pass_in_float32_scans_in_float64_on_a_slowly_forgetting_system():
    """A system that forgets slowly (F near I, small Q, vague P0; steps missing at random):
    float32 round-off composed over the scan's levels would dominate, so on the CPU the float32
    scan runs in float64 and its P, x and log-likelihoods are closer to the float64 reference
    than the float32 loop's (measured: 0.01, 0.2 and 0.3 of the loop's error; scanned in
    float32 instead, 29, 6 and 2 times)."""
    rng = np.random.default_rng(3)
    n, m, T = 4, 2, 1024
    F = 0.999 * np.eye(n) + 0.001 * rng.standard_normal((n, n))
    H = rng.standard_normal((m, n))
    Q, R, x0, P0 = 1e-4 * np.eye(n), 0.01 * np.eye(m), np.zeros(n), 100 * np.eye(n)
    zs = rng.standard_normal((T, m))
    zs[rng.random(T) < 0.2] = np.nan
    ref = reference.kalman_filter(zs, F, H, Q, R, x0, P0)
    args = _t(zs, F, H, Q, R, x0, P0, dtype=torch.float32)
    assert torchkf.strategy(*args).covariance == "parallel"
    scan = torchkf.kalman_filter(*args)
    with torchkf.forced(covariance="loop"):
        loop = torchkf.kalman_filter(*args)
    for name in ("P", "x", "log_likelihoods"):
        err_scan = np.abs(getattr(scan, name).double().numpy() - getattr(ref, name)).max()
        err_loop = np.abs(getattr(loop, name).double().numpy() - getattr(ref, name)).max()
        assert err_scan <= err_loop, (name, err_scan, err_loop)


def test_the_parallel_pass_is_chosen_only_where_the_loop_reuses_nothing():
    T = 1000
    F, H, Q, R, x0, P0, zs = _t(*_system(T=T))
    random = torch.as_tensor(np.random.default_rng(0).random(T) > 0.2)
    periodic = torch.arange(T) % 5 != 4

    def chosen(zs=zs, F=F, H=H, Q=Q, R=R, x0=x0, P0=P0, mask=None):
        return torchkf.strategy(zs, F, H, Q, R, x0, P0, mask=mask).covariance

    assert chosen(mask=random) == "parallel"
    assert chosen(mask=periodic) == "loop"  # an orbit the loop reuses
    assert chosen() == "steady_scan"  # the steady state
    assert chosen(zs[:100], mask=random[:100]) == "loop"  # too short to pay off
    big = _t(*_system(n=16, T=T))  # batched products too large
    assert chosen(*big[6:], *big[:4], big[4], big[5], mask=random) == "loop"
    assert chosen(Q=Q.expand(T, 4, 4)) == "parallel"  # time-varying: no reuse
    # entries missing periodically (one every 3 steps) on top of random whole-step gaps
    gaps = zs.clone()
    gaps[1::3, 1] = float("nan")
    assert chosen(gaps) == "loop"
    assert chosen(gaps, mask=random) == "parallel"
    # Under autograd the closed-form passes are taken, or the plain graph when asked for.
    Fg = F.clone().requires_grad_(True)
    assert chosen(F=Fg) == "steady_adjoint"
    assert chosen(F=Fg, Q=Q.expand(T, 4, 4)) == "adjoint"
    assert chosen(F=Fg, mask=random) == "loop"
    assert torchkf.strategy(zs, Fg, H, Q, R, x0, P0, backward="graph").covariance == "loop"
    assert torchkf.strategy(zs, Fg, H, Q, R, x0, P0, checkpoint=100, mask=random) == (
        "chunked",
        "chunked",
        100,
        100,
    )
    long = torch.zeros(5000, 2, dtype=torch.float64)
    assert torchkf.strategy(long, Fg, H, Q, R, x0, P0, mask=long[:, 0] == 0).covariance == (
        "chunked"
    )
    # The means: shared covariances as columns, per-sequence ones at the batch shape.
    assert torchkf.strategy(zs, F, H, Q, R, x0, P0).means == "shared"
    assert torchkf.strategy(zs, F, H, Q, R, x0, P0.expand(3, 4, 4)).means == "steps"
    bad = pytest.raises(ValueError, match="covariance: the strategy 'steady_scan'")
    with bad, torchkf.forced(covariance="steady_scan"):
        torchkf.kalman_filter(zs, F, H, Q, R, x0, P0, mask=random)
    with pytest.raises(ValueError, match="covariance: expected one of"):
        torchkf.forced(covariance="fast").__enter__()


def test_small_inverses_by_cofactors_equal_lapacks():
    g = torch.Generator().manual_seed(0)
    for n in (1, 2, 3):
        X = torch.eye(n, dtype=torch.float64) + torch.randn(
            50, n, n, generator=g, dtype=torch.float64
        )
        torch.testing.assert_close(
            _linalg._small_inverse(X), torch.linalg.inv(X), rtol=1e-10, atol=1e-10
        )


def test_gradcheck_through_a_partial_update():
    F, H, Q, R, x0, P0, zs = _partial_zs(T=6, m=2)
    zs[2, 0], zs[3, 1] = np.nan, np.nan
    args = [a.requires_grad_(True) for a in _t(F, H, Q, R)]
    z = _t(zs)[0]

    def f(F, H, Q, R):
        r = torchkf.kalman_filter(z, F, H, _sym(Q), _sym(R), *_t(x0, P0))
        return r.log_likelihood, r.x[-1], r.P[-1]

    assert torch.autograd.gradcheck(f, tuple(args), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_checkpointed_recursions_equal_the_plain_graph():
    """checkpoint=c recomputes the per-step graphs in the backward pass: the same covariances
    (bit for bit), means (to rounding: the mean pass's scan restarts at every chunk) and
    gradients as keeping them, for every input."""
    F, H, Q, R, x0, P0, zs = _partial_zs(T=40, m=2)
    zs[10] = np.nan
    B, us = np.random.default_rng(2).standard_normal((4, 1)), np.ones((40, 1))

    def run(checkpoint):
        args = [a.requires_grad_(True) for a in _t(zs, F, H, Q, R, x0, P0, B, us)]
        args[0] = args[0].detach()  # NaN observations: no gradient to ask for
        backward = "graph" if checkpoint is None else "auto"
        r = torchkf.kalman_filter(*args, validate=False, checkpoint=checkpoint, backward=backward)
        loss = r.log_likelihood + r.x.square().sum() + r.P.sum()
        grads = torch.autograd.grad(loss, args[1:])
        return r, grads

    plain, g0 = run(None)
    chunked, g1 = run(7)
    for a, b in zip((plain.P_prior, plain.P), (chunked.P_prior, chunked.P), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for a, b in zip(plain, chunked, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-13, equal_nan=True)
    for a, b in zip(g0, g1, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    # Past the bitwise steady state the graph-free forward reuses P, S, K: still the same.
    F = np.kron(np.eye(2), np.array([[1.0, 0.1], [0.0, 1.0]]))
    H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    zs = np.random.default_rng(0).standard_normal((600, 2))
    args = _t(zs, F, H, 0.01 * np.eye(4), 0.5 * np.eye(2), np.zeros(4), np.eye(4))
    Fg = args[1].clone().requires_grad_(True)
    fast = torchkf.kalman_filter(args[0], Fg, *args[2:], validate=False, checkpoint=128)
    full = torchkf.kalman_filter(args[0], Fg, *args[2:], validate=False, backward="graph")
    assert torch.equal(fast.P[-1], fast.P[-2])  # the steady state was reached
    assert torch.equal(fast.P, full.P) and torch.equal(fast.P_prior, full.P_prior)
    for a, b in zip(fast, full, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    ga, gb = (torch.autograd.grad(r.log_likelihood, Fg)[0] for r in (fast, full))
    torch.testing.assert_close(ga, gb, rtol=1e-12, atol=1e-12)
    F_, Q_ = (a.requires_grad_(True) for a in _t(F, Q))
    z = _t(np.nan_to_num(zs[:8]))[0]

    def f(F, Q):
        r = torchkf.kalman_filter(
            z, F, _t(H)[0], _sym(Q), *_t(R, x0, P0), validate=False, checkpoint=3
        )
        return r.log_likelihood, r.x[-1]

    assert torch.autograd.gradcheck(f, (F_, Q_), eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("T", [1, 5, 32, 77])
@pytest.mark.parametrize("per_sequence", [False, True], ids=["shared A", "per-sequence A"])
def test_the_mean_scan_equals_the_step_loop(T, per_sequence):
    """x_k = A_k x_{k-1} + c_k composed by blocked prefix scans equals the plain loop, values
    and gradients, for T below, at and above the block length and not a multiple of it."""
    g = torch.Generator().manual_seed(T)
    shape = (3,) if per_sequence else ()
    A = (0.4 * torch.randn(*shape, T, 4, 4, generator=g, dtype=torch.float64)).requires_grad_()
    c = torch.randn(3, T, 4, generator=g, dtype=torch.float64).requires_grad_()
    x0 = torch.randn(3, 4, generator=g, dtype=torch.float64).requires_grad_()
    x, loop = x0, []
    for k in range(T):
        x = (A[..., k, :, :] @ x.unsqueeze(-1)).squeeze(-1) + c[..., k, :]
        loop.append(x)
    want = torch.stack(loop, -2)
    for block in (1, 4, 32):
        got = parallel._affine_scan(x0, A, c, block)
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
        w = torch.randn(want.shape, generator=g, dtype=torch.float64)
        ga = torch.autograd.grad((got * w).sum(), (A, c, x0))
        gb = torch.autograd.grad((want * w).sum(), (A, c, x0), retain_graph=True)
        for a, b in zip(ga, gb, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-11)


@pytest.mark.parametrize("general", [False, True], ids=["shared covariances", "per-sequence P0"])
def test_the_filter_is_the_same_with_the_scan_or_the_step_loop(general):
    """The mean pass picks the scan for small batches and the loop for large ones; forcing
    either gives the same filter (values and gradients), with controls and missing steps."""
    F, H, Q, R, x0, P0, zs = _partial_zs(T=70, m=2)
    zs = np.stack([zs, zs[::-1].copy()])
    B, us = np.random.default_rng(5).standard_normal((4, 1)), np.ones((2, 70, 1))
    P0 = np.broadcast_to(P0, (2, 4, 4)) if general else P0

    def run(recursion):
        args = [a.requires_grad_(True) for a in _t(zs, F, H, Q, R, x0, P0, B, us)]
        args[0] = args[0].detach()
        # (the two sequences' missing patterns differ: covariances per sequence either way)
        assert torchkf.strategy(*args).means == "steps"
        with torchkf.forced(recursion=recursion):
            r = torchkf.kalman_filter(*args, validate=False)
            loss = r.log_likelihood.sum() + r.x.square().sum() + r.x_prior.sum()
            return r, torch.autograd.grad(loss, args[1:])

    (scan, g0), (loop, g1) = run("scan"), run("loop")
    for a, b in zip(scan, loop, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12, equal_nan=True)
    for a, b in zip(g0, g1, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("m", [1, 2, 3])
def test_small_batched_triangular_solves_equal_lapack(m):
    """The row-by-row substitution used for batches of small triangular systems equals LAPACK's
    solve, lower and upper, values and gradients (in L and in b)."""
    g = torch.Generator().manual_seed(m)
    G = torch.randn(300, m, m, generator=g, dtype=torch.float64)
    L0 = torch.linalg.cholesky(G @ G.mT + 0.1 * torch.eye(m, dtype=torch.float64))
    b0 = torch.randn(300, m, 5, generator=g, dtype=torch.float64)
    assert _dispatch.small(L0)
    outs = []
    for solve in (
        _linalg._solve_triangular,
        lambda L, b, upper: torch.linalg.solve_triangular(L, b, upper=upper),
    ):
        L, b = L0.clone().requires_grad_(), b0.clone().requires_grad_()
        w = solve(L, b, upper=False)
        v = solve(L.mT, w, upper=True)
        outs.append((w, v, *torch.autograd.grad((w.sin() + v.cos()).sum(), (L, b))))
    for a, b_ in zip(*outs, strict=True):
        torch.testing.assert_close(a, b_, rtol=1e-12, atol=1e-12)


def test_per_sequence_filter_is_the_same_with_small_solves_or_lapack():
    """A batch with a prior per sequence (m=2, so the elementwise solves are taken) equals the
    filter that calls LAPACK for every solve, and a singular S still names its element."""
    F, H, Q, R, x0, P0, zs = _partial_zs(T=30, m=2)
    zs = np.random.default_rng(3).standard_normal((300, 30, 2))
    zs[:, 5, 1] = np.nan
    P0b = np.stack([P0 * (1 + 0.01 * i) for i in range(300)])
    args = _t(zs, F, H, Q, R, x0, P0b)
    fast = torchkf.kalman_filter(*args)
    with torchkf.forced(solves="lapack"):
        slow = torchkf.kalman_filter(*args)
    for a, b in zip(fast, slow, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12, equal_nan=True)
    R_bad = np.broadcast_to(R, (300, 30, 2, 2)).copy()
    R_bad[213, 4] = -10 * np.eye(2)
    with pytest.raises(ValueError, match=r"213"):
        torchkf.kalman_filter(*_t(zs, F, H, Q, R_bad, x0, P0b), validate=False)


@pytest.mark.parametrize("T, checkpoint", [(30, None), (700, None), (700, 64)])
def test_steady_state_backward_equals_the_plain_graph(T, checkpoint):
    """Under autograd the covariance pass stops at the bitwise steady state and differentiates
    its tail in closed form (a scan of the adjoint); values and gradients in every input equal
    the plain graph's (``backward="graph"``), also with the head recomputed in chunks and when the
    sequence ends before the steady state."""
    dt = 0.1
    F = np.kron(np.eye(2), np.array([[1.0, dt], [0.0, 1.0]]))
    H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    zs = np.random.default_rng(0).standard_normal((3, T, 2))

    def run(cp):
        args = [a.requires_grad_(True) for a in _t(F, H, 0.01 * np.eye(4), 0.5 * np.eye(2))]
        x0, P0 = (a.requires_grad_(True) for a in _t(np.zeros(4), np.eye(4)))
        backward = "graph" if cp == "graph" else "auto"
        cp = None if cp == "graph" else cp
        r = torchkf.kalman_filter(
            _t(zs)[0], *args, x0, P0, validate=False, checkpoint=cp, backward=backward
        )
        loss = r.log_likelihood.sum() + r.x.square().sum() + r.P.sum() + r.P_prior.square().sum()
        return r, torch.autograd.grad(loss, [*args, x0, P0])

    (fast, g0), (plain, g1) = run(checkpoint), run("graph")
    if T > 100:
        assert torch.equal(fast.P[0, -1], fast.P[0, -2])  # the tail was taken
    assert torch.equal(fast.P, plain.P) and torch.equal(fast.P_prior, plain.P_prior)
    for a, b in zip(fast, plain, strict=True):  # (a chunked mean pass differs by rounding)
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-13)
    for a, b in zip(g0, g1, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_gradcheck_through_the_steady_state_tail():
    """Finite differences agree with the closed-form tail's gradients (n=2, T past the steady
    state)."""
    F0 = np.array([[0.9, 0.2], [0.0, 0.8]])
    args = [a.requires_grad_(True) for a in _t(F0, np.array([[1.0, 0.5]]), 0.1 * np.eye(2))]
    z = _t(np.random.default_rng(4).standard_normal((150, 1)))[0]
    R, x0, P0 = _t(0.3 * np.eye(1), np.zeros(2), np.eye(2))

    def f(F, H, Q):
        r = torchkf.kalman_filter(z, F, H, _sym(Q), R, x0, P0, validate=False)
        return r.log_likelihood, r.P[-1], r.x[-1]

    r = torchkf.kalman_filter(z, *args[:2], args[2], R, x0, P0, validate=False)
    assert torch.equal(r.P[-1], r.P[-2])  # the steady state is reached well before T
    assert torch.autograd.gradcheck(f, tuple(args), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_second_derivatives_need_the_plain_graph():
    """The closed-form steady-state tail gives first-order gradients; asking it for a second
    derivative raises instead of returning a wrong one, and backward="graph" gives it; the
    deprecated checkpoint=0 still means the plain graph."""
    F0 = np.array([[0.9, 0.2], [0.0, 0.8]])
    z = _t(np.random.default_rng(4).standard_normal((150, 1)))[0]
    H, Q, R, x0, P0 = _t(
        np.array([[1.0, 0.5]]), 0.1 * np.eye(2), 0.3 * np.eye(1), np.zeros(2), np.eye(2)
    )
    for backward in ("auto", "graph", 0):
        F = _t(F0)[0].requires_grad_(True)
        if backward == 0:
            with pytest.warns(DeprecationWarning, match="backward='graph'"):
                r = torchkf.kalman_filter(z, F, H, Q, R, x0, P0, validate=False, checkpoint=0)
        else:
            r = torchkf.kalman_filter(z, F, H, Q, R, x0, P0, validate=False, backward=backward)
        if backward == "auto":
            with pytest.raises(RuntimeError, match="backward='graph'"):
                torch.autograd.grad(r.log_likelihood, F, create_graph=True)
            assert torch.autograd.grad(r.log_likelihood, F)[0].abs().sum() > 0  # first order
        else:
            (g,) = torch.autograd.grad(r.log_likelihood, F, create_graph=True)
            (h,) = torch.autograd.grad(g.sum(), F)
            assert torch.isfinite(h).all() and h.abs().sum() > 0


def _time_varying_system(T: int, n: int = 4, m: int = 2, seed: int = 0):
    """Shared F, H, P0 with SPD Q_k, R_k per step (the DKF's case), float64 tensors."""
    g = torch.Generator().manual_seed(seed)

    def spd(*shape: int) -> torch.Tensor:
        A = torch.randn(*shape, generator=g, dtype=torch.float64)
        eye = torch.eye(shape[-1], dtype=torch.float64)
        return A @ A.mT / shape[-1] + 0.3 * eye

    F = 0.9 * torch.eye(n, dtype=torch.float64) + 0.1 * torch.randn(
        n, n, generator=g, dtype=torch.float64
    )
    H = torch.randn(m, n, generator=g, dtype=torch.float64)
    zs = torch.randn(5, T, m, generator=g, dtype=torch.float64)
    x0 = torch.randn(n, generator=g, dtype=torch.float64)
    return zs, F, H, spd(T, n, n), spd(T, m, m), x0, spd(n, n)


@pytest.mark.parametrize("output", ["x", "P", "P_prior", "log_likelihoods", "all"])
@pytest.mark.parametrize("constant", [None, "Q", "R"])
def test_adjoint_covariance_backward_equals_the_plain_graph(output, constant):
    """Under autograd, shared F, H, P0 with Q, R per step run the covariance pass graph-free
    and differentiate it by the closed-form adjoint recursion (_AdjointCovariance): values and
    the gradients of every input equal the plain graph's (backward="graph"), for a loss on each
    output alone (each reaches the pass through another cotangent: K, P, P⁻, L) and on all,
    with Q or R constant as well."""
    zs, F, H, Q, R, x0, P0 = _time_varying_system(12)
    if constant == "Q":
        Q = Q[3]
    elif constant == "R":
        R = R[3]
    g = torch.Generator().manual_seed(7)
    shapes = {"x": (5, 12, 4), "P": (12, 4, 4), "P_prior": (12, 4, 4), "log_likelihoods": (5, 12)}
    weights = {k: torch.randn(*v, generator=g, dtype=torch.float64) for k, v in shapes.items()}

    def run(cp):
        args = [a.clone().requires_grad_(True) for a in (F, H, Q, R, x0, P0)]
        r = torchkf.kalman_filter(zs, *args[:4], *args[4:], validate=False, backward=cp)
        terms = {
            "x": (r.x * weights["x"]).sum(),
            "P": (r.P[0] * weights["P"]).sum(),
            "P_prior": (r.P_prior[0] * weights["P_prior"]).sum(),
            "log_likelihoods": (r.log_likelihoods * weights["log_likelihoods"]).sum(),
        }
        loss = sum(terms.values()) if output == "all" else terms[output]
        return r, torch.autograd.grad(loss, args, allow_unused=True)

    (fast, g_fast), (plain, g_plain) = run("auto"), run("graph")
    names = []
    node = fast.P.grad_fn
    while node is not None and len(names) < 10:
        names.append(type(node).__name__)
        node = node.next_functions[0][0] if node.next_functions else None
    assert any("_AdjointCovariance" in n for n in names), names
    for a, b in zip(fast, plain, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-13)
    for a, b, name in zip(g_fast, g_plain, ["F", "H", "Q", "R", "x0", "P0"], strict=True):
        if b is None:
            assert a is None or not a.abs().any(), name
            continue
        assert a is not None, name
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-11, msg=name)


def test_gradcheck_through_the_adjoint_covariance_pass():
    """Finite differences agree with the adjoint recursion's gradients (n=3, m=2, T=6)."""
    zs, F, H, Q, R, x0, P0 = _time_varying_system(6, n=3, m=2, seed=1)
    args = [a.requires_grad_(True) for a in (F, H, Q, R, P0)]
    sym = _sym

    def f(F, H, Q, R, P0):
        r = torchkf.kalman_filter(zs, F, H, sym(Q), sym(R), x0, sym(P0), validate=False)
        return r.log_likelihood, r.x[:, -1], r.P[0, -1], r.P_prior[0, 2]

    assert torch.autograd.gradcheck(f, tuple(args), eps=1e-6, atol=1e-6, rtol=1e-5)
    r = torchkf.kalman_filter(zs, *args[:4], x0, args[4], validate=False)
    with pytest.raises(RuntimeError, match="backward='graph'"):
        torch.autograd.grad(r.log_likelihood.sum(), args[0], create_graph=True)


def test_adjoint_covariance_pass_in_float32_is_as_accurate_as_the_plain_graph():
    """float32 gradients through the adjoint recursion are as close to the float64 ones as
    the plain float32 graph's (a DKF-sized pass, n=16, m=4, T=16)."""
    zs, F, H, Q, R, x0, P0 = _time_varying_system(16, n=16, m=4, seed=2)

    def grads(dtype, cp):
        args = [a.to(dtype).requires_grad_(True) for a in (F, H, Q, R, P0)]
        r = torchkf.kalman_filter(
            zs.to(dtype), *args[:4], x0.to(dtype), args[4], validate=False, backward=cp
        )
        return torch.autograd.grad(r.x[:, -1].sum() + r.log_likelihood.sum(), args)

    exact = grads(torch.float64, "graph")
    fast32, plain32 = grads(torch.float32, "auto"), grads(torch.float32, "graph")
    for fast, plain, e in zip(fast32, plain32, exact, strict=True):
        scale = float(e.abs().max())
        err_fast = float((fast.double() - e).abs().max()) / scale
        err_plain = float((plain.double() - e).abs().max()) / scale
        assert err_fast <= max(2.0 * err_plain, 1e-5), (err_fast, err_plain)


@pytest.mark.parametrize("T", [64, 100, 1000])
def test_steady_scan_equals_the_loop_and_doubles_its_head_until_settled(T, monkeypatch):
    """Constant matrices, nothing missing, no autograd: the covariance pass scans its head and
    expands the steady state (_steady_scan). Equal to the loop to 1e-12; a system that settles
    slowly (a marginally damped mode, the loop's steady state after several hundred steps)
    doubles the head until its last quarter has settled, and still equals the loop."""
    rng = np.random.default_rng(T)
    n, m = 4, 2
    fast_F = np.kron(np.eye(2), np.array([[1.0, 0.1], [0.0, 1.0]]))
    slow_F = np.diag([0.999, 0.5, 0.3, 0.2])  # an unobserved, barely damped first component
    H_slow = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0]])
    H_fast = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    calls = []
    real = parallel._covariance_scan  # a spy: how many steps each scan of the head covers
    monkeypatch.setattr(parallel, "_covariance_scan", lambda *a: calls.append(a[-1]) or real(*a))
    for F, H in ((fast_F, H_fast), (slow_F, H_slow)):
        zs = rng.standard_normal((2, T, m))
        args = _t(zs, F, H, 0.01 * np.eye(n), 0.5 * np.eye(m), np.zeros(n), np.eye(n))
        calls.clear()
        assert torchkf.strategy(*args).covariance == "steady_scan"
        scanned = torchkf.kalman_filter(*args)
        assert calls and calls[0] == min(T, torchkf.THRESHOLDS.steady_scan_head)
        with torchkf.forced(covariance="loop"):
            loop = torchkf.kalman_filter(*args)
        for a, b in zip(scanned, loop, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
        if F is slow_F and T == 1000:
            assert len(calls) > 1 and calls[-1] > torchkf.THRESHOLDS.steady_scan_head  # doubled
    P0 = torch.eye(n, dtype=torch.float64)
    zs, x0 = torch.zeros(64, m, dtype=torch.float64), torch.zeros(n, dtype=torch.float64)
    mats = (P0, P0[:m], P0, P0[:m, :m])

    def chosen(zs=zs, P0=P0, **kw):
        return torchkf.strategy(zs, *mats, x0, P0, **kw).covariance

    assert chosen() == "steady_scan"
    assert chosen(zs[:63]) == "loop"  # too short
    assert chosen(P0=P0.expand(3, n, n)) == "loop"  # a prior per sequence
    assert chosen(mask=torch.ones(64, dtype=torch.bool)) == "loop"  # a mask: a pattern


@pytest.mark.parametrize("where, doubles", [(-32, True), (-3, True), (-33, False)])
def test_steady_scan_settles_on_the_last_quarter_of_its_head(where, doubles, monkeypatch):
    """_steady_scan's head has settled when P over its last quarter stays within
    THRESHOLDS.steady_scan_tol ulps of its last value: a head whose last two steps agree but
    one step of the quarter before them (where = -32 or -3 of 128) does not is scanned again,
    twice as long; a step just before the quarter (-33) does not count. The head's P is
    perturbed by hand in its first scan (a real system cannot be tuned to agree at two steps)."""
    F, H, Q, R, x0, P0, _ = _system()
    args = _t(np.random.default_rng(0).standard_normal((2, 1000, 2)), F, H, Q, R, x0, P0)
    head = torchkf.THRESHOLDS.steady_scan_head
    assert head == 128  # the quarter is the last 32 steps
    real = parallel._covariance_scan
    calls = []

    def scan(*a):
        out = real(*a)
        calls.append(a[-1])
        if len(calls) == 1:
            out[1][where] *= 1 + 1e-9  # one step of the head that has not settled
        return out

    assert torchkf.strategy(*args).covariance == "steady_scan"
    with torchkf.forced(covariance="loop"):
        loop = torchkf.kalman_filter(*args)
    monkeypatch.setattr(parallel, "_covariance_scan", lambda *a: calls.append(a[-1]) or real(*a))
    torchkf.kalman_filter(*args)
    assert calls == [head]  # the system settles within the first head
    calls.clear()
    monkeypatch.setattr(parallel, "_covariance_scan", scan)
    scanned = torchkf.kalman_filter(*args)
    assert calls == ([head, 2 * head] if doubles else [head])
    if doubles:  # the second head was not perturbed: the loop's result to rounding
        for a, b in zip(scanned, loop, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("module", [reference, torchkf], ids=["numpy", "torch"])
def test_an_ill_conditioned_update_keeps_its_posterior_variance(module):
    """A near-noiseless measurement of a vague state, P⁻ = diag(1e8, 1), H = [1, 0],
    R = 1e-8: by hand the posterior variance of the first component is 1 / (1/P⁻ + 1/R) and
    the second keeps 1. The gain rounds to exactly 1, so the simple form (1 - K) P⁻ would give
    0 (a singular posterior); the Joseph form (1 - K)² P⁻ + K² R keeps R. Over three steps
    with F = I and Q = 0 the variance is 1 / (1/P0 + k/R) after k measurements."""
    conv = _t if module is torchkf else (lambda *a: a)
    P0, H, R = np.diag([1e8, 1.0]), np.array([[1.0, 0.0]]), np.array([[1e-8]])
    u = module.update(*conv(np.zeros(2), P0, np.array([0.5]), H, R))
    np.testing.assert_allclose(np.asarray(u.P), np.diag([1 / (1e-8 + 1e8), 1.0]), rtol=1e-12)
    zs = np.array([[0.5], [0.4], [0.6]])
    r = module.kalman_filter(*conv(zs, np.eye(2), H, np.zeros((2, 2)), R, np.zeros(2), P0))
    P = np.asarray(r.P)
    np.testing.assert_allclose(P[:, 0, 0], 1 / (1e-8 + np.arange(1, 4) * 1e8), rtol=1e-12)
    np.testing.assert_allclose(P[:, 1, 1], 1.0, rtol=1e-12)
    assert np.isfinite(np.asarray(r.log_likelihood)).all()


def test_the_reference_predict_adds_the_control_input():
    """x⁻ = F x + B u and P⁻ = F P Fᵀ + Q by hand, through the step function and the wrapper;
    a control input given without its matrix (or the matrix without it) is refused."""
    F, _H, Q, _R, x0, P0, _zs = _system()
    B, u = np.array([[0.5], [0.0], [1.0], [-2.0]]), np.array([3.0])
    x, P = reference.predict(x0, P0, F, Q, B, u)
    np.testing.assert_allclose(x, F @ x0 + B @ u, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(P, F @ P0 @ F.T + Q, rtol=1e-14, atol=1e-14)
    kf = KalmanFilter(4, 2, dim_u=1)
    assert kf.B.shape == (4, 1) and KalmanFilter(4, 2).B is None
    kf.F, kf.Q, kf.B, kf.x, kf.P = F, Q, B, x0.copy(), P0.copy()
    kf.predict(u)
    np.testing.assert_allclose(kf.x, x, rtol=1e-14, atol=1e-14)
    kf.predict()  # no input this step: x⁻ = F x
    np.testing.assert_allclose(kf.x, F @ x, rtol=1e-14, atol=1e-14)
    for b, v in ((B, None), (None, u)):
        with pytest.raises(ValueError, match=r"^B and u: expected both or neither$"):
            reference.predict(x0, P0, F, Q, b, v)


def test_the_wrappers_filter_is_the_step_functions_from_its_state():
    """KalmanFilter.filter runs kalman_filter from its own x, P and matrices: with controls
    (its B), without them, and with B set but no inputs (then no B u term)."""
    F, H, Q, R, x0, P0, zs = _system(3)
    B, us = np.array([[0.5], [0.0], [1.0], [-2.0]]), np.linspace(-1.0, 1.0, 30)[:, None]
    kf = KalmanFilter(4, 2, dim_u=1)
    kf.F, kf.H, kf.Q, kf.R, kf.x, kf.P, kf.B = F, H, Q, R, x0.copy(), 2.0 * P0, B
    for got, want in (
        (kf.filter(zs, us), reference.kalman_filter(zs, F, H, Q, R, x0, 2.0 * P0, B, us)),
        (kf.filter(zs), reference.kalman_filter(zs, F, H, Q, R, x0, 2.0 * P0)),
    ):
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a, b)
    with_u = kf.filter(zs, us).x
    assert not np.allclose(with_u, kf.filter(zs).x)  # the inputs move the state


@pytest.mark.parametrize("module", [reference, torchkf], ids=["numpy", "torch"])
def test_a_missing_step_may_have_a_singular_innovation_covariance(module):
    """A step without an observation is not updated, so its H_k and R_k do not matter: zeros
    there (S_k = 0, no Cholesky factor) give the filter of any other H_k and R_k."""
    conv = _t if module is torchkf else (lambda *a: a)
    F, H, Q, R, x0, P0, zs = _system(T=6)
    zs = zs.copy()
    zs[3] = np.nan
    Hs, Rs = np.repeat(H[None], 6, axis=0), np.repeat(R[None], 6, axis=0)
    Hs[3], Rs[3] = 0.0, 0.0
    for P0b in (P0, np.broadcast_to(P0, (2, 3, 4, 4))):  # and in a batch of two dimensions
        got = module.kalman_filter(*conv(zs, F, Hs, Q, Rs, x0, P0b))
        want = module.kalman_filter(*conv(zs, F, H, Q, R, x0, P0b))
        for name in ("x", "P", "log_likelihood"):
            np.testing.assert_allclose(
                np.asarray(getattr(got, name)), np.asarray(getattr(want, name)), rtol=1e-12
            )


def test_a_batch_with_a_missing_pattern_per_sequence_equals_each_filtered_alone():
    """Sequences missing different steps (or entries) keep their own patterns; a batch of one
    is its sequence."""
    F, H, Q, R, x0, P0, zs = _system(4, T=8)
    batch = np.stack([zs, zs + 1.0])
    batch[0, 2] = np.nan
    batch[1, 4] = np.nan
    batch[1, 6, 0] = np.nan  # one entry only: a partial update
    r = reference.kalman_filter(batch, F, H, Q, R, x0, P0)
    for i in range(2):
        one = reference.kalman_filter(batch[i], F, H, Q, R, x0, P0)
        for name in ("x", "P", "log_likelihoods", "nis"):
            np.testing.assert_allclose(getattr(r, name)[i], getattr(one, name), rtol=1e-12)
        first = reference.kalman_filter(batch[i : i + 1], F, H, Q, R, x0, P0)
        np.testing.assert_allclose(first.x[0], one.x, rtol=1e-12)


def test_the_reference_update_with_a_mask_skips_the_masked_elements():
    """mask False: x and P unchanged, log-likelihood 0, NIS NaN; mask True: the plain update;
    per batch element; a mask not bool or 0/1 is refused by name."""
    _F, H, _Q, R, x0, P0, zs = _system(5)
    plain = reference.update(x0, P0, zs[0], H, R)
    both = reference.update(np.stack([x0, x0]), P0, np.stack([zs[0], zs[0]]), H, R,
                            mask=np.array([True, False]))  # fmt: skip
    np.testing.assert_allclose(both.x[0], plain.x, rtol=1e-14)
    np.testing.assert_allclose(both.P[0], plain.P, rtol=1e-14)
    assert both.log_likelihood[0] == pytest.approx(float(plain.log_likelihood), rel=1e-14)
    np.testing.assert_array_equal(both.x[1], x0)
    np.testing.assert_array_equal(both.P[1], P0)
    assert both.log_likelihood[1] == 0.0 and np.isnan(both.nis[1])
    skipped = reference.update(x0, P0, zs[0], H, R, mask=np.array(False))
    np.testing.assert_array_equal(skipped.x, x0)
    with pytest.raises(ValueError, match=r"^mask: "):
        reference.update(x0, P0, zs[0], H, R, mask=np.array([0.5]))


def test_the_reference_update_takes_its_batch_from_x_p_and_the_mask():
    """The batch shape is that of x, P and the mask together; a masked element needs no
    positive-definite S (H = 0 and R = 0 there)."""
    _F, H, _Q, R, x0, P0, zs = _system(6)
    u = reference.update(np.stack([x0, x0]), P0, zs[0], H, R)
    assert u.x.shape == (2, 4) and u.P.shape == (2, 4, 4)
    u = reference.update(x0, np.stack([P0, 2 * P0]), zs[0], H, R)
    assert u.x.shape == (2, 4) and u.P.shape == (2, 4, 4)
    u = reference.update(x0, P0, zs[0], H, R, mask=np.array([True, False, True]))
    assert (u.x.shape, u.P.shape, u.S.shape, u.K.shape) == ((3, 4), (3, 4, 4), (3, 2, 2), (3, 4, 2))
    skipped = reference.update(x0, P0, zs[0], 0 * H, 0 * R, mask=np.array(False))
    np.testing.assert_array_equal(skipped.x, x0)
    np.testing.assert_array_equal(skipped.P, P0)


def _tiled(T: int, *mats):
    """Each matrix repeated at every step: the same system with step reuse turned off."""
    return [np.broadcast_to(a, (T, *a.shape)).copy() for a in mats]


def test_the_reference_filters_float32_inputs_in_float64():
    """Every input is cast to float64 before any arithmetic: float32 arguments (the control
    input's B and u included) give the float64 call's numbers exactly, as float64."""
    F, H, Q, R, x0, P0, zs = _system(seed=5)
    B = np.random.default_rng(1).standard_normal((4, 1)) / 3
    us = np.random.default_rng(2).standard_normal((30, 1))
    args = [zs, F, H, Q, R, x0, P0, B, us]
    low = [a.astype(np.float32) for a in args]
    ref = reference.kalman_filter(*[a.astype(np.float64) for a in low])
    got = reference.kalman_filter(*low)
    for name in ("x", "P", "x_prior", "P_prior", "log_likelihoods"):
        assert getattr(got, name).dtype == np.float64, name
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)


def test_a_mask_of_zeros_and_ones_is_the_bool_mask():
    F, H, Q, R, x0, P0, zs = _system(seed=6)
    mask = np.ones(30, dtype=bool)
    mask[[3, 4, 17]] = False
    ref = reference.kalman_filter(zs, F, H, Q, R, x0, P0, mask=mask)
    got = reference.kalman_filter(zs, F, H, Q, R, x0, P0, mask=mask.astype(np.int64))
    for name in ("x", "P", "log_likelihoods", "nis"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)


def test_validate_false_skips_the_value_checks_only():
    """``validate=False`` (for callers that checked already) runs on a Q that is asymmetric by
    1e-3, which the default refuses; the shapes are still checked."""
    F, H, Q, R, x0, P0, zs = _system(seed=7)
    Q_bad = Q.copy()
    Q_bad[0, 1] += 1e-3
    with pytest.raises(ValueError, match="Q"):
        reference.kalman_filter(zs, F, H, Q_bad, R, x0, P0)
    assert np.isfinite(reference.kalman_filter(zs, F, H, Q_bad, R, x0, P0, validate=False).x).all()
    with pytest.raises(ValueError, match="F"):
        reference.kalman_filter(zs, F[:3], H, Q, R, x0, P0, validate=False)


def test_missing_steps_after_the_steady_state_are_not_reused_from_it():
    """Constant matrices reach the bitwise steady state (here at step 32); missing
    steps after it must be predict-only steps, not copies of the steady step (with the steady
    state frozen only when nothing is missing). Compared with the same system given per step,
    which reuses nothing."""
    F, H, Q, R, x0, P0, zs = _system(seed=5, T=300)
    mask = np.ones(300, dtype=bool)
    mask[[250, 251, 280]] = False
    got = reference.kalman_filter(zs, F, H, Q, R, x0, P0, mask=mask)
    ref = reference.kalman_filter(zs, *_tiled(300, F, H, Q, R), x0, P0, mask=mask)
    steady = reference.kalman_filter(zs[:200], F, H, Q, R, x0, P0).P
    assert np.array_equal(steady[-1], steady[-2])  # the bitwise steady state is reached
    assert not np.allclose(got.P[250], got.P[249])  # a missing step widens P
    np.testing.assert_allclose(got.P, ref.P, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(got.x, ref.x, rtol=1e-10, atol=1e-12)


def test_a_partial_step_is_not_reused_from_a_full_one_with_the_same_prior():
    """From the bitwise steady state P*, a fully observed step leaves P* as it is, and a later
    step seeing only z's first entry starts from that same P*: the reuse index must tell the
    two apart by which entries are seen, not by the prior and the step's being observed."""
    F, H, Q, R, x0, P0, zs = _system(seed=1, T=100)
    P_star = reference.kalman_filter(zs, F, H, Q, R, x0, P0).P[-1]  # steady from step 55
    zp = zs[:6].copy()
    zp[3, 1] = np.nan  # step 3 sees z's first entry only
    got = reference.kalman_filter(zp, F, H, Q, R, x0, P_star)
    ref = reference.kalman_filter(zp, *_tiled(6, F, H, Q, R), x0, P_star)
    np.testing.assert_array_equal(got.P[2], P_star)  # full steps keep P* bit for bit
    assert not np.allclose(got.P[3], P_star)
    np.testing.assert_allclose(got.P, ref.P, rtol=1e-12, atol=1e-14)


def test_an_update_of_a_batch_of_vectors_with_one_covariance_gives_each_ones_statistics():
    """x and z batched, P one matrix: S and its factor are shared and the batch of innovations is
    solved against it at once; each element's log-likelihood and NIS are its own update's."""
    _F, H, _Q, R, x0, P0, zs = _system(10)
    xs = np.stack([x0, x0 + 1.0, x0 - 2.0])
    both = reference.update(xs, P0, zs[:3], H, R)
    for i in range(3):
        one = reference.update(xs[i], P0, zs[i], H, R)
        np.testing.assert_allclose(both.log_likelihood[i], one.log_likelihood, rtol=1e-13)
        np.testing.assert_allclose(both.nis[i], one.nis, rtol=1e-13)
        np.testing.assert_allclose(both.x[i], one.x, rtol=1e-13)


def test_a_partial_update_with_a_measurement_noise_per_sequence_and_step():
    """R of shape (2, 2, T, m, m), two batch axes, with entries missing: each sequence is its own
    filter (the unobserved rows' placeholder is I of R's size, not of a batch axis)."""
    F, H, Q, _R, x0, P0, zs = _system(11, m=3, T=5)
    rng = np.random.default_rng(0)
    G = rng.standard_normal((2, 2, 5, 3, 3))
    R = 0.3 * np.eye(3) + 0.1 * G @ np.swapaxes(G, -1, -2)
    batch = np.stack([np.stack([zs, zs - 0.5]), np.stack([zs + 0.5, zs * 2])])
    batch[0, 0, 1, 2] = np.nan
    batch[1, 0, 3, 0] = np.nan
    batch[0, 1, 2, 1] = np.nan
    r = reference.kalman_filter(batch, F, H, Q, R, x0, P0)
    for i in range(2):
        for j in range(2):
            one = reference.kalman_filter(batch[i, j], F, H, Q, R[i, j], x0, P0)
            for name in ("x", "P", "log_likelihoods"):
                np.testing.assert_allclose(getattr(r, name)[i, j], getattr(one, name), rtol=1e-12)


def test_the_reference_update_gives_s_at_a_masked_element_too():
    """S = H P⁻ Hᵀ + R is the innovation covariance whether or not z is used (a gate that decides
    to mask z reads it first); a masked element's x and P stay as they were."""
    _F, H, _Q, R, x0, P0, zs = _system(12)
    P1 = 2.0 * P0
    up = reference.update(np.stack([x0, x0]), np.stack([P0, P1]), np.stack([zs[0], zs[1]]), H, R,
                          mask=np.array([True, False]))  # fmt: skip
    np.testing.assert_allclose(up.S[0], H @ P0 @ H.T + R, rtol=1e-14)
    np.testing.assert_allclose(up.S[1], H @ P1 @ H.T + R, rtol=1e-14)
    np.testing.assert_array_equal(up.P[1], P1)
