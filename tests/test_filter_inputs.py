"""Bad input: a ValueError naming the argument, the expected and the given, before any work."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from filterpy.common import Q_discrete_white_noise

from kalmanbc.filters import KalmanFilter, nonlinear, reference, torchkf

n, m, T = 3, 2, 10


def _good():
    rng = np.random.default_rng(0)
    return {
        "zs": rng.standard_normal((T, m)),
        "F": np.eye(n),
        "H": rng.standard_normal((m, n)),
        "Q": 0.1 * np.eye(n),
        "R": np.eye(m),
        "x0": np.zeros(n),
        "P0": np.eye(n),
    }


def _call(module, **kw):
    if module is torchkf:
        kw = {k: None if v is None else torch.as_tensor(v) for k, v in kw.items()}
    return module.kalman_filter(**kw)


def _asym(k: int) -> np.ndarray:
    A = np.eye(k)
    A[0, -1] += 0.5
    return A


BAD = [
    ("zs", np.zeros(m), r"zs: expected shape \(\.\.\., T, m\), got \(2,\)"),
    ("F", np.eye(n + 1), r"F: expected shape \(3, 3\) or \(\.\.\., T=10, 3, 3\), got \(4, 4\)"),
    ("H", np.ones((m, n + 1)), r"H: expected shape \(2, 3\)"),
    ("R", np.eye(m + 1), r"R: expected shape \(2, 2\)"),
    ("Q", np.tile(np.eye(n), (T + 1, 1, 1)), r"Q: a time-varying Q needs T=10 on axis -3"),
    ("P0", np.eye(n + 1), r"P0: expected shape \(\.\.\., 3, 3\) with n=3 from x0, got \(4, 4\)"),
    ("x0", np.zeros(()), r"x0: expected shape \(\.\.\., n\), got \(\)"),
    ("Q", _asym(n), r"Q: expected a symmetric matrix"),
    ("R", _asym(m), r"R: expected a symmetric matrix"),
    ("P0", _asym(n), r"P0: expected a symmetric matrix"),
    ("Q", np.diag([1.0, -0.5, 1.0]), r"Q: expected a positive semi-definite matrix, got .* -0.5"),
    ("P0", -np.eye(n), r"P0: expected a positive semi-definite matrix"),
    ("R", np.diag([1.0, -1.0]), r"R: expected a positive semi-definite matrix"),
    ("F", np.full((n, n), np.nan), r"F: expected finite entries, got a non-finite value nan at"),
    ("x0", np.array([0.0, np.inf, 0.0]), r"x0: expected finite entries"),
    ("zs", np.full((T, m), np.inf), r"zs: expected finite entries, got a infinite value"),
]  # fmt: skip


@pytest.mark.parametrize("module", [reference, torchkf], ids=["numpy", "torch"])
@pytest.mark.parametrize(
    ("arg", "value", "message"), BAD, ids=[f"{b[0]}-{i}" for i, b in enumerate(BAD)]
)
def test_bad_argument_is_named(module, arg, value, message):
    kw = _good() | {arg: value}
    with pytest.raises(ValueError, match=message):
        _call(module, **kw)


@pytest.mark.parametrize("module", [reference, torchkf], ids=["numpy", "torch"])
def test_control_and_mask_shapes(module):
    with pytest.raises(ValueError, match="B and us: expected both or neither"):
        _call(module, **_good(), B=np.ones((n, 1)))
    with pytest.raises(ValueError, match=r"us: expected shape \(\.\.\., T=10, k=1\), got \(9, 1\)"):
        _call(module, **_good(), B=np.ones((n, 1)), us=np.ones((T - 1, 1)))
    with pytest.raises(ValueError, match=r"mask: expected shape \(\.\.\., T=10\)"):
        _call(module, **_good(), mask=np.ones(T + 1, bool))
    with pytest.raises(ValueError, match="batch dimensions do not broadcast"):
        _call(module, **_good() | {"zs": np.zeros((4, T, m)), "x0": np.zeros((3, n))})


@pytest.mark.parametrize("module", [reference, torchkf], ids=["numpy", "torch"])
def test_singular_psd_q_and_p0_are_accepted(module):
    Q = np.zeros((n, n))
    Q[:2, :2] = Q_discrete_white_noise(2, 0.1, 1.0)  # rank 1 in a 3x3 matrix
    P0 = np.diag([1.0, 0.0, 1.0])
    r = _call(module, **_good() | {"Q": Q, "P0": P0})
    assert np.isfinite(np.asarray(r.log_likelihood))


@pytest.mark.parametrize("module", [reference, torchkf], ids=["numpy", "torch"])
def test_innovation_covariance_not_pd_names_the_step(module):
    """Zero R and an H that sees nothing at step 6 make S = 0 there."""
    H = np.tile(np.eye(m, n), (T, 1, 1))
    H[6] = 0.0
    R = np.tile(np.eye(m), (T, 1, 1))
    R[6] = 0.0
    with pytest.raises(ValueError) as info:
        _call(module, **_good() | {"H": H, "R": R})
    assert str(info.value) == (
        "innovation covariance S = H P⁻ Hᵀ + R is not positive definite at step 6; check that R "
        "is positive definite or that H P⁻ Hᵀ is"
    )


def test_a_sigma_point_filter_names_its_own_innovation_covariance() -> None:
    """A constant h and R = 0 make the cubature filter's S = Σ Wc (Z - ẑ)(Z - ẑ)ᵀ + R zero at
    step 0; the refusal names that formula, which the filter passes to the reference's
    factorisation, not the linear filter's default."""
    with pytest.raises(ValueError) as info:
        nonlinear.cubature_kalman_filter(np.zeros((3, m)), lambda x, u=None: x,
                                         lambda x: 0.0 * x[..., :m], 0.1 * np.eye(n),
                                         np.zeros((m, m)), np.zeros(n), np.eye(n))  # fmt: skip
    assert str(info.value) == (
        "innovation covariance S = Σ Wc (Z - ẑ)(Z - ẑ)ᵀ + R is not positive definite at step 0; "
        "check that R is positive definite or that H P⁻ Hᵀ is"
    )


def test_the_reference_filter_names_each_complex_argument() -> None:
    good = _good() | {"B": np.ones((n, 1)), "us": np.ones((T, 1))}
    for name, value in good.items():
        with pytest.raises(ValueError, match=rf"^{name}: expected real values, got complex"):
            reference.kalman_filter(**good | {name: value + 0j})


def test_the_reference_smoother_names_its_transition_matrix() -> None:
    res = _call(reference, **_good())
    with pytest.raises(ValueError, match=r"^F: expected real values, got complex"):
        reference.rts_smoother(res, np.eye(n) + 0j)
    with pytest.raises(ValueError) as info:
        reference.rts_smoother(res, np.eye(2))
    assert str(info.value) == "F: expected shape (3, 3) or (..., T=10, 3, 3), got (2, 2)"
    F = np.tile(np.eye(n, dtype=np.float32), (T, 1, 1))  # one F a step, float32: cast
    assert reference.rts_smoother(res, F).x.dtype == np.float64
    batch = _call(reference, **_good() | {"zs": np.stack([_good()["zs"]] * 2)})
    sm = reference.rts_smoother(batch, np.eye(n))  # T and n from the end of x's shape
    assert (sm.x.shape, sm.P.shape, sm.G.shape) == ((2, T, n), (2, T, n, n), (2, T, n, n))


def test_step_functions_check_shapes():
    x = np.zeros(n)
    with pytest.raises(ValueError, match=r"P: expected shape \(\.\.\., 3, 3\) with n=3 from x"):
        reference.predict(x, np.eye(2), np.eye(n), np.eye(n))
    with pytest.raises(ValueError, match=r"H: expected shape \(\.\.\., 2, 3\), got \(2, 2\)"):
        torchkf.update(torch.zeros(n), torch.eye(n), torch.zeros(m), torch.eye(m), torch.eye(m))
    with pytest.raises(ValueError, match="Q: expected a symmetric matrix"):
        torchkf.predict(torch.zeros(n), torch.eye(n), torch.eye(n), torch.as_tensor(_asym(n)))


def _rank_one_covariance() -> np.ndarray:
    """A PSD rank-1 matrix v vᵀ whose Cholesky factorisation fails although its smallest
    eigenvalue, as eigvalsh computes it, is positive (2.8e-19): round-off either way."""
    rng = np.random.default_rng(0)
    for _ in range(4):
        v = rng.standard_normal((3, 1))
    S = v @ v.T
    return (S + S.T) / 2


def test_singular_innovation_in_a_batch_is_a_value_error() -> None:
    S = _rank_one_covariance()
    assert np.linalg.eigvalsh(S)[0] > 0  # the case eigvalsh alone does not catch
    P0 = np.stack([np.eye(3), S])  # batch element 1 gives S = P⁻ (H = I, R = 0, F = I, Q = 0)
    zero3 = np.zeros((3, 3))
    msg = r"not positive definite at step 0 \(batch index \(1,\)\)"
    with pytest.raises(ValueError, match=msg):
        reference.update(np.zeros((2, 3)), P0, np.zeros((2, 3)), np.eye(3), zero3)
    with pytest.raises(ValueError, match=msg):
        reference.kalman_filter(np.zeros((4, 3)), np.eye(3), np.eye(3), zero3, zero3,
                                np.zeros((2, 3)), P0)  # fmt: skip
    # a missing observation in the bad element: nothing to factorise there, so no error
    zs = np.zeros((2, 4, 3))
    zs[1, 0] = np.nan
    res = reference.kalman_filter(zs, np.eye(3), np.eye(3), zero3, np.eye(3), np.zeros(3), P0)
    assert np.isfinite(res.x).all()


def test_torch_filter_refuses_numpy_arrays() -> None:
    kw = {k: torch.as_tensor(v) for k, v in _good().items()}
    kw["F"] = np.eye(n)
    with pytest.raises(ValueError, match=r"F: expected a torch.Tensor, got numpy.ndarray"):
        torchkf.kalman_filter(**kw)
    with pytest.raises(ValueError, match=r"x: expected a torch.Tensor, got list"):
        torchkf.predict([0.0] * n, kw["P0"], kw["Q"], kw["Q"])


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_torch_filter_refuses_half_precision(dtype: torch.dtype) -> None:
    kw = {k: torch.as_tensor(v) for k, v in _good().items()}
    kw["zs"] = kw["zs"].to(dtype)
    with pytest.raises(ValueError, match=rf"zs: expected float32 or float64, got {dtype}"):
        torchkf.kalman_filter(**kw)


def test_complex_input_is_refused_not_cast() -> None:
    good = _good()
    kw = {k: torch.as_tensor(v) for k, v in good.items()}
    kw["zs"] = kw["zs"].to(torch.complex128)
    with pytest.raises(ValueError, match=r"zs: expected real values, got torch.complex128"):
        torchkf.kalman_filter(**kw)
    good["R"] = good["R"] + 0j
    with pytest.raises(ValueError, match=r"R: expected real values, got complex128"):
        reference.kalman_filter(**good)


def test_the_reference_step_functions_name_each_bad_argument() -> None:
    """predict and update refuse each argument by its name, and compute in float64 whatever
    the input's dtype."""
    x, P, z = np.zeros(2), np.eye(2), np.zeros(1)
    steps = {
        reference.predict: {"x": x, "P": P, "F": np.eye(2), "Q": np.eye(2),
                            "B": np.ones((2, 1)), "u": np.ones(1)},
        reference.update: {"x": x, "P": P, "z": z, "H": np.ones((1, 2)), "R": np.eye(1)},
    }  # fmt: skip
    for step, good in steps.items():
        for name, value in good.items():
            with pytest.raises(ValueError, match=rf"^{name}: expected real values, got complex"):
                step(**good | {name: value + 0j})
        matrices = [k for k in ("F", "Q", "H", "R") if k in good]
        for name in matrices:
            with pytest.raises(ValueError, match=rf"^{name}: expected shape \(\.\.\., "):
                step(**good | {name: np.eye(3)})
            bad = good[name].copy()
            bad[0, -1] = np.inf
            with pytest.raises(ValueError, match=rf"^{name}: "):
                step(**good | {name: bad})
        if "Q" in good:
            with pytest.raises(ValueError, match=r"^Q: expected a symmetric matrix"):
                step(**good | {"Q": np.array([[1.0, 0.5], [0.0, 1.0]])})
        if "R" in good:
            with pytest.raises(ValueError, match=r"^R: "):
                step(**good | {"R": -np.eye(1)})
            with pytest.raises(ValueError, match=r"^z: "):
                step(**good | {"z": np.array([np.inf])})
            with pytest.raises(ValueError, match=r"^z: expected shape \(\.\.\., m\), got \(\)$"):
                step(**good | {"z": np.float64(0.0)})
        with pytest.raises(ValueError, match=r"^x: "):  # the state, by its own name
            step(**good | {"x": np.array([0.0, np.inf])})
        with pytest.raises(ValueError, match=r"^P: "):
            step(**good | {"P": -np.eye(2)})
    for dtype in (np.int64, np.float32):
        xp, Pp = reference.predict(np.array([1, 2], dtype), np.eye(2, dtype=dtype),
                                   np.eye(2, dtype=dtype), np.eye(2, dtype=dtype))  # fmt: skip
        u = reference.update(np.array([1, 2], dtype), np.eye(2, dtype=dtype), np.array([1], dtype),
                             np.ones((1, 2), dtype), np.eye(1, dtype=dtype))  # fmt: skip
        assert {a.dtype for a in (xp, Pp, u.x, u.P, u.y, u.S, u.K)} == {np.dtype(np.float64)}


def test_the_wrapper_starts_from_textbook_defaults_and_checks_its_dimensions() -> None:
    kf = KalmanFilter(3, 2)
    start = {"x": np.zeros(3), "P": np.eye(3), "F": np.eye(3), "H": np.zeros((2, 3)),
             "Q": np.eye(3), "R": np.eye(2), "y": np.zeros(2), "S": np.zeros((2, 2)),
             "K": np.zeros((3, 2))}  # fmt: skip
    for name, value in start.items():
        got = getattr(kf, name)
        # shape and dtype as well as values (numpy's strict=True, which numpy < 1.24 lacks)
        assert (got.shape, got.dtype) == (value.shape, value.dtype), name
        np.testing.assert_array_equal(got, value, err_msg=name)
    assert kf.log_likelihood == 0.0 and np.isnan(kf.nis) and kf.B is None
    assert KalmanFilter(1, 1).P.shape == (1, 1)  # the smallest
    for dims in ((0, 1), (1, 0), (1, 1, -1)):
        got = ", ".join(map(str, (*dims, 0)[:3]))
        with pytest.raises(
            ValueError, match=rf"^dim_x, dim_z >= 1 and dim_u >= 0 expected, got {got}$"
        ):
            KalmanFilter(*dims)
