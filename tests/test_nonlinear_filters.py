"""The non-linear filters (EKF, UKF, CKF and their smoothers): the numpy reference against
filterpy and the linear filter, the torch twin against the reference, gradients, and bad input.

Small sizes throughout; the 200 random systems are `kalmanbc validate`'s."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kalmanbc.evaluation import validate as v
from kalmanbc.filters import nonlinear as nl
from kalmanbc.filters import reference
from kalmanbc.filters.torchkf import nonlinear as tnl

KEYS = ("x_prior", "P_prior", "x", "P", "log_likelihoods", "nis")


@pytest.fixture(autouse=True)
def _one_thread():
    # 5×5 matrices: a second intra-op thread only adds synchronisation (validate does the same)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _err(ours: dict, theirs: dict, keys=KEYS) -> float:
    return max(v.compare.relative_error(ours[k], theirs[k]) for k in keys)


def _radar(T: int = 60) -> v.NonlinearSystem:
    return v.nonlinear_scenarios(np.random.default_rng(0), T)[0]


def _random_systems(count: int, seed: int = 3, T: int = 25) -> list[v.NonlinearSystem]:
    rng = np.random.default_rng(seed)
    return [v.random_nonlinear_system(rng, T, i) for i in range(count)]


# ------------------------------------------------------------------------ against filterpy


@pytest.mark.parametrize("kind", ["ekf", "merwe", "julier", "ckf_redraw"])
def test_reference_matches_filterpy(kind):
    systems = [_radar(), *v.nonlinear_scenarios(np.random.default_rng(1), 40)[1:]]
    systems += _random_systems(4)
    fp_kind = {"ekf": None, "ckf_redraw": "cubature"}.get(kind, kind)
    for s in systems:
        ours = v.oracles.run_nonlinear(s, kind)
        fp = v.oracles.filterpy_ekf(s) if kind == "ekf" else v.oracles.filterpy_sigma(s, fp_kind)
        assert _err(ours, fp) < v.TOL_NONLINEAR, s.name
        if kind in ("merwe", "julier") and "smoothed_x" in fp:
            assert _err(ours, fp, v.compare.SMOOTHER_KEYS) < v.TOL_NONLINEAR, s.name


def test_cubature_filter_matches_filterpy():
    for s in [_radar(), *_random_systems(3)]:
        ours = v.oracles.run_nonlinear(s, "ckf")
        with v.oracles.filterpy_ckf_moments_by_unscented_transform():
            fp = v.oracles.filterpy_sigma(s, "ckf")
        assert _err(ours, fp) < v.TOL_NONLINEAR, s.name
    # as is, filterpy's Σ X Xᵀ/2n - x̄ x̄ᵀ loses digits in proportion to |x̄|² (the radar's 2,000)
    fp = v.oracles.filterpy_sigma(_radar(200), "ckf")
    err = _err(v.oracles.run_nonlinear(_radar(200), "ckf"), fp)
    x2 = float(np.max(fp["x_prior"] ** 2))
    assert err < v.TOL_NONLINEAR * max(1.0, x2 / 1e4)


class _ScaledJacobian:
    """A model whose F_jac is off by 1 %: the EKF must then disagree with filterpy's."""

    def __init__(self, model, scale: float) -> None:
        self.model, self.scale = model, scale
        self.f, self.h, self.H_jac = model.f, model.h, model.H_jac

    def F_jac(self, x, u=None):
        return self.scale * self.model.F_jac(x, u)


def test_wrong_jacobian_or_weights_fail_the_comparison():
    s = _random_systems(1, seed=5)[0]
    fp = v.oracles.filterpy_ekf(s)
    assert _err(v.oracles.run_nonlinear(s, "ekf"), fp) < v.TOL_NONLINEAR
    bad = v.NonlinearSystem(**{**s.__dict__, "model": _ScaledJacobian(s.model, 1.01)})
    assert _err(v.oracles.run_nonlinear(bad, "ekf"), fp) > 1e-6
    # wrong sigma weights: Wc_0 of Merwe's points moved by 0.01
    fp = v.oracles.filterpy_sigma(s, "merwe")
    pts = nl.MerweScaledSigmaPoints(s.x0.shape[0], *s.merwe)
    md = s.model
    args = (s.zs, md.f, md.h, s.Q, s.R, s.x0, s.P0)
    r = nl.unscented_kalman_filter(*args, pts, us=s.us)
    assert _err(r._asdict(), fp) < v.TOL_NONLINEAR
    pts.Wc = pts.Wc.copy()
    pts.Wc[0] += 0.01
    r = nl.unscented_kalman_filter(*args, pts, us=s.us)
    assert _err(r._asdict(), fp) > 1e-6


# ----------------------------------------------------------------------- the linear filter


def _linear(seed: int = 0, T: int = 30):
    rng = np.random.default_rng(seed)
    n, m, k = 3, 2, 1
    F = v.systems.random_transition(rng, n)
    H = rng.standard_normal((m, n))
    B = rng.standard_normal((n, k))
    Q, R, P0 = (
        0.1 * v.systems.random_spd(rng, n),
        v.systems.random_spd(rng, m),
        v.systems.random_spd(rng, n),
    )
    x0, us = rng.standard_normal(n), rng.standard_normal((T, k))
    zs = rng.standard_normal((T, m))
    zs[4] = np.nan  # a missing step
    zs[7, 1] = np.nan  # a partial one
    return F, H, B, Q, R, x0, P0, us, zs


def test_linear_f_and_h_give_the_linear_filter():
    F, H, B, Q, R, x0, P0, us, zs = _linear()
    lin = reference.kalman_filter(zs, F, H, Q, R, x0, P0, B, us)._asdict()

    def f(x, u):
        return x @ F.T + u @ B.T

    def h(x):
        return x @ H.T

    def F_jac(x, u):
        return F

    args = (zs, f, h, Q, R, x0, P0)
    n = F.shape[0]
    runs = {
        "ekf": nl.extended_kalman_filter(*args, F_jac, lambda x: H, us=us),
        "merwe": nl.unscented_kalman_filter(
            *args, nl.MerweScaledSigmaPoints(n, 1.0, 2.0, 0.0), us=us
        ),
        "julier": nl.unscented_kalman_filter(*args, nl.JulierSigmaPoints(n, 1.0), us=us),
        "ckf": nl.cubature_kalman_filter(*args, us=us),
    }
    for name, r in runs.items():
        assert _err(r._asdict(), lin) < v.TOL_LINEAR_EQUAL, name
        assert r.log_likelihoods[4] == 0 and np.isnan(r.nis[4])
        assert np.array_equal(r.x[4], r.x_prior[4]) and np.array_equal(r.P[4], r.P_prior[4])
    sm = nl.extended_rts_smoother(runs["ekf"])
    ref = reference.rts_smoother(reference.kalman_filter(zs, F, H, Q, R, x0, P0, B, us), F)
    assert (
        v.compare.relative_error(sm.x, ref.x) < 1e-12
        and v.compare.relative_error(sm.P, ref.P) < 1e-12
    )
    # the test can fail: an f that is off by 1e-6 does
    off = nl.extended_kalman_filter(zs, lambda x, u: f(x, u) + 1e-6, h, Q, R, x0, P0, F_jac,
                                    lambda x: H, us=us)  # fmt: skip
    assert _err(off._asdict(), lin) > v.TOL_LINEAR_EQUAL


def test_finite_differences_and_per_vector_functions():
    s = _random_systems(1, seed=7)[0]
    md = s.model
    args = (s.zs, md.f, md.h, s.Q, s.R, s.x0, s.P0)
    exact = nl.extended_kalman_filter(*args, md.F_jac, md.H_jac, us=s.us)
    fd = nl.extended_kalman_filter(*args, us=s.us, jacobian="finite-difference")
    assert _err(fd._asdict(), exact._asdict()) < v.TOL_FINITE_DIFFERENCE
    assert np.abs(fd.F - exact.F).max() < 1e-7
    one = nl.extended_kalman_filter(*args, md.F_jac, md.H_jac, us=s.us, vectorized=False)
    assert _err(one._asdict(), exact._asdict()) == 0.0


def test_a_constant_jacobian_serves_a_batch():
    F, H, _, Q, R, x0, P0, _, zs = _linear(T=10)
    zs2, x02 = np.stack([zs, zs + 1.0]), np.stack([x0, -x0])
    args = (zs2, lambda x: x @ F.T, lambda x: x @ H.T, Q, R, x02, P0)
    r = nl.extended_kalman_filter(*args, lambda x: F, lambda x: H)
    lin = reference.kalman_filter(zs2, F, H, Q, R, x02, P0)
    assert _err(r._asdict(), lin._asdict()) < v.TOL_LINEAR_EQUAL and r.F.shape == (2, 10, 3, 3)
    targs = (_t(zs2), lambda x: x @ _t(F).T, lambda x: x @ _t(H).T, _t(Q), _t(R), _t(x02), _t(P0))
    rt = tnl.extended_kalman_filter(*targs, lambda x: _t(F), lambda x: _t(H))
    assert _err({k: getattr(rt, k).numpy() for k in KEYS}, lin._asdict()) < v.TOL_LINEAR_EQUAL
    with pytest.raises(ValueError, match=r"F_jac: F_jac\(x0\) should return shape \(2, 3, 3\)"):
        nl.extended_kalman_filter(*args, lambda x: np.zeros((4, 3, 3)), lambda x: H)


def test_batched_equals_one_sequence_at_a_time():
    s = _random_systems(1, seed=11)[0]
    md, rng = s.model, np.random.default_rng(0)
    zs = np.stack([s.zs, s.zs + 0.1 * rng.standard_normal(s.zs.shape)])
    x0 = np.stack([s.x0, s.x0 + 0.5])
    pts = nl.JulierSigmaPoints(s.x0.shape[0], 1.0)
    both = nl.unscented_kalman_filter(zs, md.f, md.h, s.Q, s.R, x0, s.P0, pts, us=s.us)
    sm = nl.unscented_rts_smoother(both, md.f, s.Q, pts, us=s.us)
    for b in range(2):
        one = nl.unscented_kalman_filter(zs[b], md.f, md.h, s.Q, s.R, x0[b], s.P0, pts, us=s.us)
        for k in KEYS:
            np.testing.assert_allclose(getattr(both, k)[b], getattr(one, k), rtol=1e-13, atol=1e-13)
        sm1 = nl.unscented_rts_smoother(one, md.f, s.Q, pts, us=s.us)
        np.testing.assert_allclose(sm.x[b], sm1.x, rtol=1e-13, atol=1e-13)


# ------------------------------------------------------------------------------ torch twin


def _t(a, dtype=torch.float64):
    return None if a is None else torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.float32, 1e-3)])
def test_torch_matches_reference(dtype, tol):
    for s in _random_systems(3, seed=13):
        for kind in ("ekf_autodiff", "merwe", "julier", "ckf", "ckf_redraw"):
            if dtype == torch.float32 and kind == "merwe":
                continue  # its 1/α² weights cancel in float32 (validate's row leaves it out)
            ref = v.oracles.run_nonlinear(s, "ekf" if kind == "ekf_autodiff" else kind)
            tor = v.oracles.run_nonlinear(s, kind, tnl, dtype)
            assert _err(tor, ref, (*KEYS, *v.compare.SMOOTHER_KEYS)) < tol, (s.name, kind)


def test_torch_jacobians_forward_vmap_and_given_agree():
    s = _random_systems(1, seed=17)[0]
    md = s.model
    args = (_t(s.zs), md.f, md.h, _t(s.Q), _t(s.R), _t(s.x0), _t(s.P0))
    fwd = tnl.extended_kalman_filter(*args, us=_t(s.us))
    vm = tnl.extended_kalman_filter(*args, us=_t(s.us), jacobian="vmap")
    given = tnl.extended_kalman_filter(*args, md.F_jac, md.H_jac, us=_t(s.us))
    # the same derivatives; products batched differently round differently
    assert (fwd.F - vm.F).abs().max() < 1e-14 and (fwd.x - vm.x).abs().max() < 1e-12
    assert (fwd.F - given.F).abs().max() < 1e-14 and (fwd.x - given.x).abs().max() < 1e-12


def test_torch_learned_f_gets_gradients_in_every_input():
    torch.manual_seed(0)
    n, m, T, B = 3, 2, 8, 4
    net = torch.nn.Sequential(torch.nn.Linear(n, 8), torch.nn.Tanh(), torch.nn.Linear(8, n))
    h = torch.nn.Linear(n, m)
    zs = torch.randn(B, T, m).requires_grad_(True)
    zs_in = zs.clone()
    with torch.no_grad():
        zs_in[0, 2] = float("nan")
    Q = (0.1 * torch.eye(n)).requires_grad_(True)
    R = torch.eye(m).requires_grad_(True)
    x0 = torch.zeros(B, n).requires_grad_(True)
    P0 = torch.eye(n).requires_grad_(True)
    pts = nl.MerweScaledSigmaPoints(n, 0.5, 2.0, 0.0)
    for run in (
        lambda zs: tnl.extended_kalman_filter(zs, net, h, Q, R, x0, P0),
        lambda zs: tnl.unscented_kalman_filter(zs, net, h, Q, R, x0, P0, pts),
    ):
        for a in (zs, Q, R, x0, P0, *net.parameters(), *h.parameters()):
            a.grad = None
        r = run(zs_in + 0 * zs)
        assert r.x.dtype == torch.float32 and r.x.shape == (B, T, n)
        r.log_likelihood.sum().backward()
        for a in (zs, Q, R, x0, P0, *net.parameters(), *h.parameters()):
            assert a.grad is not None and torch.isfinite(a.grad).all()
            assert a.grad.abs().sum() > 0
        assert (zs.grad[0, 2] == 0).all()  # a missing step adds nothing


@pytest.mark.slow
def test_gradcheck_torch_ekf_and_ukf():
    assert v.gradcheck_nonlinear(seed=0)["passed"]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    s = _random_systems(1, seed=19)[0]
    md = s.model
    out = {}
    for dev in ("cpu", "cuda"):

        def t(a, dev=dev):
            return None if a is None else _t(a).to(dev)

        args = (t(s.zs), md.f, md.h, t(s.Q), t(s.R), t(s.x0), t(s.P0))
        r = tnl.unscented_kalman_filter(*args, nl.JulierSigmaPoints(s.x0.shape[0]), us=t(s.us))
        e = tnl.extended_kalman_filter(*args, us=t(s.us))
        assert r.x.device.type == dev
        out[dev] = (r.x.cpu(), e.x.cpu())
    for a, b in zip(out["cpu"], out["cuda"], strict=True):
        assert (a - b).abs().max() < 1e-10


# ------------------------------------------------------------------------------- bad input


def _model_args(n=3, m=2, T=5):
    rng = np.random.default_rng(0)
    return {
        "zs": rng.standard_normal((T, m)),
        "Q": 0.1 * np.eye(n),
        "R": np.eye(m),
        "x0": np.zeros(n),
        "P0": np.eye(n),
    }


class _Counting:
    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, *a):
        self.calls += 1
        return self.fn(*a)


def test_bad_model_functions_are_named_before_any_work():
    a = _model_args()
    good_f, good_h = (lambda x: x), (lambda x: x[..., :2])
    F_jac = lambda x: np.broadcast_to(np.eye(3), (*x.shape[:-1], 3, 3))  # noqa: E731
    H_jac = lambda x: np.broadcast_to(np.eye(3)[:2], (*x.shape[:-1], 2, 3))  # noqa: E731
    f = _Counting(lambda x: x[..., :2])
    with pytest.raises(ValueError, match=r"f: f\(x0\) should return shape \(3,\), got \(2,\)"):
        nl.extended_kalman_filter(f=f, h=good_h, F_jac=F_jac, H_jac=H_jac, **a)
    assert f.calls == 1
    with pytest.raises(ValueError, match=r"h: h\(x0\) should return shape \(2,\), got \(3,\)"):
        nl.unscented_kalman_filter(f=good_f, h=good_f, points=nl.JulierSigmaPoints(3), **a)
    with pytest.raises(ValueError, match=r"f: f\(x0\), per vector, should return shape \(3,\)"):
        pts = nl.JulierSigmaPoints(3)
        nl.unscented_kalman_filter(f=lambda x: x[:2], h=good_h, points=pts, vectorized=False, **a)
    nan_jac = lambda x: np.full((*x.shape[:-1], 2, 3), np.nan)  # noqa: E731
    with pytest.raises(ValueError, match=r"H_jac: H_jac\(x0\) returned a non-finite value nan"):
        nl.extended_kalman_filter(f=good_f, h=good_h, F_jac=F_jac, H_jac=nan_jac, **a)
    with pytest.raises(ValueError, match=r"F_jac: expected the Jacobian as a callable"):
        nl.extended_kalman_filter(f=good_f, h=good_h, H_jac=H_jac, **a)
    with pytest.raises(ValueError, match=r"jacobian: expected one of"):
        nl.extended_kalman_filter(f=good_f, h=good_h, jacobian="exact", **a)
    with pytest.raises(ValueError, match=r"points: expected sigma points for n=3 \(from x0\)"):
        nl.unscented_kalman_filter(f=good_f, h=good_h, points=nl.JulierSigmaPoints(2), **a)
    with pytest.raises(ValueError, match=r"zs: expected shape \(\.\.\., T, m\)"):
        nl.cubature_kalman_filter(f=good_f, h=good_h, **(a | {"zs": np.zeros(2)}))
    with pytest.raises(ValueError, match=r"Q: expected a positive semi-definite matrix"):
        nl.cubature_kalman_filter(f=good_f, h=good_h, **(a | {"Q": -np.eye(3)}))
    # a Jacobian that turns non-finite later is named with its step
    late = lambda x: np.where(np.abs(x[..., :1, None]) > 0.5, np.nan, 1.0) * np.eye(3)[:2]  # noqa: E731
    zs = np.full((5, 2), 3.0)
    with pytest.raises(ValueError, match=r"H_jac: H_jac\(x⁻\[\d\]\) at step \d returned a non"):
        nl.extended_kalman_filter(f=good_f, h=good_h, F_jac=F_jac, H_jac=late, **(a | {"zs": zs}))


def test_bad_model_functions_torch():
    a = {k: torch.as_tensor(val) for k, val in _model_args().items()}
    with pytest.raises(ValueError, match=r"f: f\(x0\) should return shape \(3,\), got \(2,\)"):
        tnl.extended_kalman_filter(f=lambda x: x[..., :2], h=lambda x: x[..., :2], **a)
    with pytest.raises(ValueError, match=r"h: h\(x0\) should return shape \(2,\), got \(3,\)"):
        pts = nl.CubatureSigmaPoints(3)
        tnl.unscented_kalman_filter(f=lambda x: x, h=lambda x: x, points=pts, **a)
    nan_jac = lambda x: torch.full((*x.shape[:-1], 2, 3), float("nan"), dtype=x.dtype)  # noqa: E731
    with pytest.raises(ValueError, match=r"H_jac: H_jac\(x0\) returned a non-finite value"):
        tnl.extended_kalman_filter(f=lambda x: x, h=lambda x: x[..., :2], H_jac=nan_jac, **a)
    with pytest.raises(ValueError, match=r"jacobian: expected one of"):
        tnl.extended_kalman_filter(f=lambda x: x, h=lambda x: x[..., :2], jacobian="fd", **a)
    with pytest.raises(ValueError, match=r"zs: expected a torch.Tensor"):
        tnl.extended_kalman_filter(f=lambda x: x, h=lambda x: x, **(a | {"zs": np.zeros((5, 2))}))


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda: nl.MerweScaledSigmaPoints(3, 0.0, 2.0), r"alpha: expected 0 < alpha <= 1, got 0"),
        (lambda: nl.MerweScaledSigmaPoints(3, 1.5, 2.0), r"alpha: expected 0 < alpha <= 1"),
        (lambda: nl.MerweScaledSigmaPoints(3, 0.5, -1.0), r"beta: expected beta >= 0"),
        (lambda: nl.MerweScaledSigmaPoints(3, 0.5, 2.0, -3.0), r"kappa: expected n \+ kappa > 0"),
        (lambda: nl.MerweScaledSigmaPoints(3, float("nan"), 2.0), r"alpha: expected a finite"),
        (lambda: nl.JulierSigmaPoints(3, -3.5), r"kappa: expected n \+ kappa > 0, i.e. kappa > -3"),
        (lambda: nl.JulierSigmaPoints(0), r"n: expected the state dimension, an int >= 1, got 0"),
        (lambda: nl.CubatureSigmaPoints(2.5), r"n: expected the state dimension"),
    ],
)
def test_sigma_point_parameters_out_of_range(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_sigma_points_and_weights_are_filterpys():
    from filterpy import kalman as fk

    rng = np.random.default_rng(0)
    x, P = rng.standard_normal(4), v.systems.random_spd(rng, 4)
    for ours, theirs in (
        (
            nl.MerweScaledSigmaPoints(4, 0.3, 2.0, -1.0),
            fk.MerweScaledSigmaPoints(4, 0.3, 2.0, -1.0),
        ),
        (nl.JulierSigmaPoints(4, 2.0), fk.JulierSigmaPoints(4, 2.0)),
        (nl.CubatureSigmaPoints(4), v.oracles.FilterpyCubaturePoints(4)),
    ):
        np.testing.assert_allclose(ours.sigma_points(x, P), theirs.sigma_points(x, P), rtol=1e-14)
        np.testing.assert_array_equal(ours.Wm, theirs.Wm)
        np.testing.assert_array_equal(ours.Wc, theirs.Wc)
        assert ours.num_sigmas() == theirs.num_sigmas()
    with pytest.raises(ValueError, match=r"P is not positive definite.*Cholesky"):
        nl.JulierSigmaPoints(2).sigma_points(np.zeros(2), np.diag([1.0, -1.0]))


@pytest.mark.slow
def test_validate_nonlinear_rows_pass_and_can_fail(monkeypatch):
    # (the gradcheck row has its own test above)
    monkeypatch.setattr(v.run, "gradcheck_nonlinear", lambda seed: {"passed": True, "cases": 0})
    rng = np.random.default_rng(0)
    lin = [v.random_system(rng, 20, i) for i in range(6)]
    report = v.run_nonlinear_validation(2, 20, 0, lin, progress=False)
    rows = report["comparisons"]
    assert all(r["passed"] for r in rows.values()), {k: r.get("worst") for k, r in rows.items()}
    for name in ("ekf_vs_filterpy", "ukf_merwe_vs_filterpy", "ukf_julier_vs_filterpy",
                 "ckf_vs_filterpy", "urts_vs_filterpy", "linear_through_nonlinear"):  # fmt: skip
        assert rows[name]["cases"] > 0, name
    monkeypatch.setattr(v.run, "TOL_NONLINEAR", 1e-300)
    report = v.run_nonlinear_validation(1, 10, 0, [], progress=False)
    assert not report["comparisons"]["ekf_vs_filterpy"]["passed"]


def test_torch_ukf_with_a_linear_h_given_as_a_matrix():
    """h = H (a matrix): the linear, Joseph-form update, equal to h = x ↦ H x through the sigma
    points to 1e-10 in float64, with missing steps and entries; a wrong shape is named."""
    g = torch.Generator().manual_seed(3)
    B, T, n, m = 3, 12, 4, 2
    A = 0.3 * torch.randn(n, n, generator=g, dtype=torch.float64)
    H = torch.randn(m, n, generator=g, dtype=torch.float64)

    def f(x, u=None):
        return 0.9 * x + torch.sin(x) @ A.mT

    zs = torch.randn(B, T, m, generator=g, dtype=torch.float64)
    zs[0, 3] = float("nan")
    zs[1, 5, 0] = float("nan")
    mask = torch.ones(B, T, dtype=torch.bool)
    mask[2, 7:9] = False
    Q = 0.1 * torch.eye(n, dtype=torch.float64)
    R = 0.5 * torch.eye(m, dtype=torch.float64)
    x0 = torch.randn(B, n, generator=g, dtype=torch.float64)
    P0 = torch.eye(n, dtype=torch.float64)
    pts = nl.MerweScaledSigmaPoints(n, 1.0, 2.0, 0.0)
    a = tnl.unscented_kalman_filter(zs, f, H, Q, R, x0, P0, pts, mask=mask)
    b = tnl.unscented_kalman_filter(zs, f, lambda x: x @ H.mT, Q, R, x0, P0, pts, mask=mask)
    for k in ("x_prior", "P_prior", "x", "P", "log_likelihoods", "nis"):
        torch.testing.assert_close(getattr(a, k), getattr(b, k), rtol=0, atol=1e-10, equal_nan=True)
    with pytest.raises(ValueError, match=r"h: expected a callable or a matrix H shaped \(m, n\)"):
        tnl.unscented_kalman_filter(zs, f, H.mT, Q, R, x0, P0, pts)
