"""Kalman filter throughput: steps per second (B·T / seconds), all measured in one run.

    python benchmarks/filter_speed.py --json [--threads 1] [--repeats 3] [--tiny]

Sizes (B, T) = (1, 1000), (256, 200), (1024, 200) with n=4, m=2 (``--tiny``: two small sizes,
one repeat, for CI). Cases, each for our filters and for every peer that can run it:

- ``shared``: F, H, Q, R, P0 shared by the batch, nothing missing (one covariance pass).
- ``general``: a per-sequence P0, so that every covariance is batched.
- ``missing_shared``: 20% of the steps missing, the same steps in every sequence (synchronised
  sensor dropouts; the covariance pass stays shared).
- ``missing_per_sequence``: 20% of the steps missing, drawn per sequence (batched covariances).
- ``forward_backward``: forward plus the gradient of the summed log-likelihood with respect to F
  (the training cost), shared matrices.

Peers, when installed (the ``bench`` extra): filterpy (one ``KalmanFilter`` per sequence,
predict/update in a loop; timed on at most ``--filterpy-sequences`` sequences, its cost is linear
in B), torch-kf (float32; it has no missing-data path), simdkalman, and dynamax (JAX, float32,
``jit(vmap(lgssm_filter))``; a missing step is an emission with H = 0 at that step, the usual
way to feed it gaps: the same states, its log-likelihood then counts log N(z; 0, R) there).
JAX runs with one intra-op thread, as torch does (``--threads``); by default the whole process
is pinned to one core (``--no-pin`` to leave it).

Every figure is the best of ``--repeats`` runs after a warm-up (JIT compilation excluded). Each
row has the ratio of every figure to filterpy's, and of ours to each peer's in the same case.

``long``: B=1, T=100,000, n=2, m=1 (``--tiny``: T=2,000): reference and torch float64 with none,
20% random and every-fifth-step missing observations (time, µs per step, and the ratio to none
missing); and torch float64 forward + backward over the whole sequence (nothing missing), with
its peak resident memory, in a fresh process.

``nonlinear``: the torch UKF, CKF and EKF batched at B=1024, T=200, n=4, m=2 (a range-bearing
radar tracker) against filterpy's UnscentedKalmanFilter run one sequence at a time and, unless
``--no-peers``, dynamax's UKF and EKF (jit, vmapped over the sequences)
(``--no-nonlinear`` to skip; ``--tiny``: B=16, T=20).

``torch32_shared_covariance_pass`` is the rate of the shared case's covariance pass alone, as
``kalman_filter`` runs it without autograd (the prefix scan of its head, then the steady state),
``torch32_shared_covariance_loop`` that of the step-by-step loop it replaces (the path under
autograd), and ``torch32_steps_to_steady_state`` the steps the loop computes before the bitwise
steady state (the rest of the shared case's time is the mean pass).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import os
import platform
import resource
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from kalmanbc.filters import reference, torchkf

N, M = 4, 2
SIZES = ((1, 1000), (256, 200), (1024, 200))
TINY_SIZES = ((1, 50), (16, 20))
MISSING = 0.2
CASES = ("shared", "general", "missing_shared", "missing_per_sequence", "forward_backward")


def _system() -> dict[str, np.ndarray]:
    dt = 0.1
    F = np.kron(np.eye(2), np.array([[1.0, dt], [0.0, 1.0]]))
    H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    Q = 0.01 * np.eye(N)
    R = 0.5 * np.eye(M)
    return {"F": F, "H": H, "Q": Q, "R": R, "x0": np.zeros(N), "P0": np.eye(N)}


def _best(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm up (allocations, lazy imports, JIT compilation)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def _filterpy(sys_: dict[str, np.ndarray], zs: np.ndarray) -> None:
    from filterpy.kalman import KalmanFilter

    for seq in zs:
        kf = KalmanFilter(dim_x=N, dim_z=M)
        kf.F, kf.H, kf.Q, kf.R = sys_["F"], sys_["H"], sys_["Q"], sys_["R"]
        kf.x, kf.P = sys_["x0"][:, None].copy(), sys_["P0"].copy()
        for z in seq:
            kf.predict()
            kf.update(z[:, None])


def _data(rng: np.random.Generator, B: int, T: int) -> dict[str, np.ndarray]:
    zs = rng.standard_normal((B, T, M))
    shared = rng.random(T) >= MISSING  # True where observed, every sequence
    per_seq = rng.random((B, T)) >= MISSING
    return {"zs": zs, "mask_shared": shared, "mask_per_sequence": per_seq}


def _ours(
    sys_: dict[str, np.ndarray], data: dict[str, np.ndarray], repeats: int
) -> dict[str, float]:
    B, T, _ = data["zs"].shape
    steps = B * T
    P0b = np.broadcast_to(sys_["P0"], (B, N, N)).copy()
    zs = data["zs"]
    out = {}
    nan_shared = np.where(data["mask_shared"][:, None], zs, np.nan)
    nan_per_seq = np.where(data["mask_per_sequence"][..., None], zs, np.nan)
    ref_cases = {
        "shared": lambda: reference.kalman_filter(zs, **sys_),
        "general": lambda: reference.kalman_filter(zs, **(sys_ | {"P0": P0b})),
        "missing_shared": lambda: reference.kalman_filter(nan_shared, **sys_),
        "missing_per_sequence": lambda: reference.kalman_filter(nan_per_seq, **sys_),
    }
    for case, fn in ref_cases.items():
        out[f"reference_{case}"] = steps / _best(fn, repeats)
    for dtype, tag in ((torch.float64, "64"), (torch.float32, "32")):
        t = {k: torch.as_tensor(v, dtype=dtype) for k, v in sys_.items()}
        zt = torch.as_tensor(zs, dtype=dtype)
        P0t = torch.as_tensor(P0b, dtype=dtype)
        zsh = torch.as_tensor(nan_shared, dtype=dtype)
        zps = torch.as_tensor(nan_per_seq, dtype=dtype)
        cases = {
            "shared": lambda zt=zt, t=t: torchkf.kalman_filter(zt, **t, validate=False),
            "general": lambda zt=zt, t=t, P0t=P0t: torchkf.kalman_filter(
                zt, **(t | {"P0": P0t}), validate=False
            ),
            "missing_shared": lambda z=zsh, t=t: torchkf.kalman_filter(z, **t, validate=False),
            "missing_per_sequence": lambda z=zps, t=t: torchkf.kalman_filter(
                z, **t, validate=False
            ),
        }
        if tag == "32":
            # Where the shared case's time goes: the covariance pass alone (the rest is the
            # mean pass), as kalman_filter runs it and as the loop it replaces, and how many
            # of the loop's steps precede the bitwise steady state.
            mats = (t["F"], t["H"], t["Q"], t["R"], t["P0"])

            def loop(mats=mats):
                with torchkf.forced(covariance="loop"):
                    return torchkf.covariances(*mats, T, validate=False)

            def scanned(mats=mats):  # the strategy kalman_filter picks (the steady-state scan)
                return torchkf.covariances(*mats, T, validate=False)

            P = loop()[1]
            out["torch32_shared_covariance_pass"] = steps / _best(scanned, repeats)
            out["torch32_shared_covariance_loop"] = steps / _best(loop, repeats)
            same = [k for k in range(1, T) if torch.equal(P[k], P[k - 1])]
            out["torch32_steps_to_steady_state"] = same[0] if same else T
            Fg = t["F"].clone().requires_grad_(True)

            def fwd_bwd(zt=zt, t=t, Fg=Fg):
                r = torchkf.kalman_filter(zt, **(t | {"F": Fg}), validate=False)
                r.log_likelihood.sum().backward()

            cases["forward_backward"] = fwd_bwd
        for case, fn in cases.items():
            out[f"torch{tag}_{case}"] = steps / _best(fn, repeats)
    return out


def _torch_kf(sys_: dict[str, np.ndarray], zs: np.ndarray, repeats: int) -> dict[str, float]:
    try:
        import torch_kf
    except ImportError:
        return {}
    t = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in sys_.items()}
    kf = torch_kf.KalmanFilter(t["F"], t["H"], t["Q"], t["R"], joseph_update=True)
    B, T, _ = zs.shape
    state = torch_kf.GaussianState(t["x0"].expand(B, N)[..., None], t["P0"])
    meas = torch.as_tensor(zs, dtype=torch.float32).transpose(0, 1)[..., None].contiguous()
    rate = (
        B * T / _best(lambda: kf.filter(state, meas, update_first=False, return_all=True), repeats)
    )
    # torch-kf always carries one covariance per sequence: its shared and general cases coincide.
    return {"torch_kf32_shared": rate, "torch_kf32_general": rate}


def _simdkalman(sys_: dict[str, np.ndarray], zs: np.ndarray, repeats: int) -> dict[str, float]:
    try:
        import simdkalman
    except ImportError:
        return {}
    kf = simdkalman.KalmanFilter(sys_["F"], sys_["Q"], sys_["H"], sys_["R"])
    B, T, _ = zs.shape

    def run() -> None:
        kf.compute(zs, 0, sys_["x0"], sys_["P0"], smoothed=False, filtered=True)

    return {"simdkalman_general": B * T / _best(run, repeats)}


def _dynamax(
    sys_: dict[str, np.ndarray], data: dict[str, np.ndarray], repeats: int
) -> dict[str, float]:
    try:
        import jax
        import jax.numpy as jnp
        from dynamax.linear_gaussian_ssm.inference import (
            ParamsLGSSM,
            ParamsLGSSMDynamics,
            ParamsLGSSMEmissions,
            ParamsLGSSMInitial,
            lgssm_filter,
        )
    except ImportError:
        return {}
    f32 = jnp.float32
    zs = jnp.asarray(data["zs"], dtype=f32)
    B, T, _ = zs.shape
    F, H, Q, R = (jnp.asarray(sys_[k], dtype=f32) for k in ("F", "H", "Q", "R"))
    # dynamax's initial distribution is the prior of the first observation: x⁻_1, P⁻_1.
    m1 = F @ jnp.asarray(sys_["x0"], dtype=f32)
    P1 = F @ jnp.asarray(sys_["P0"], dtype=f32) @ F.T + Q

    def params(F, H, P1):
        return ParamsLGSSM(
            initial=ParamsLGSSMInitial(mean=m1, cov=P1),
            dynamics=ParamsLGSSMDynamics(
                weights=F, bias=jnp.zeros(N, f32), input_weights=jnp.zeros((N, 0), f32), cov=Q
            ),
            emissions=ParamsLGSSMEmissions(
                weights=H, bias=jnp.zeros(M, f32), input_weights=jnp.zeros((M, 0), f32), cov=R
            ),
        )

    def ll(F, H, P1, z):
        return lgssm_filter(params(F, H, P1), z).marginal_loglik

    def filt(F, H, P1, z):
        post = lgssm_filter(params(F, H, P1), z)
        return post.marginal_loglik, post.filtered_means, post.filtered_covariances

    def timed(fn, *args) -> float:
        return B * T / _best(lambda: jax.block_until_ready(fn(*args)), repeats)

    out = {}
    shared = jax.jit(jax.vmap(filt, in_axes=(None, None, None, 0)))
    out["dynamax32_shared"] = timed(shared, F, H, P1, zs)
    general = jax.jit(jax.vmap(filt, in_axes=(None, None, 0, 0)))
    out["dynamax32_general"] = timed(general, F, H, jnp.broadcast_to(P1, (B, N, N)), zs)
    # Missing steps: H_t = 0 where z_t is missing (time-varying emission weights).
    H_sh = jnp.where(jnp.asarray(data["mask_shared"])[:, None, None], H, 0.0)
    out["dynamax32_missing_shared"] = timed(shared, F, H_sh, P1, zs)
    H_ps = jnp.where(jnp.asarray(data["mask_per_sequence"])[..., None, None], H, 0.0)
    per_seq = jax.jit(jax.vmap(filt, in_axes=(None, 0, None, 0)))
    out["dynamax32_missing_per_sequence"] = timed(per_seq, F, H_ps, P1, zs)
    grad = jax.jit(
        jax.grad(lambda F, z: jax.vmap(ll, in_axes=(None, None, None, 0))(F, H, P1, z).sum())
    )
    out["dynamax32_forward_backward"] = timed(grad, F, zs)
    return out


def _long(tiny: bool, repeats: int) -> dict[str, Any]:
    """B=1, n=2, m=1 over a long sequence: the cost of missing steps."""
    T = 2000 if tiny else 100_000
    rng = np.random.default_rng(1)
    sys_ = {
        "F": np.array([[1.0, 0.1], [0.0, 1.0]]),
        "H": np.array([[1.0, 0.0]]),
        "Q": 0.01 * np.eye(2),
        "R": 0.5 * np.eye(1),
        "x0": np.zeros(2),
        "P0": np.eye(2),
    }
    z = rng.standard_normal((T, 1))
    zs = {"none": z, "random_20pct": z.copy(), "every_5th": z.copy()}
    zs["random_20pct"][rng.random(T) < MISSING] = np.nan
    zs["every_5th"][::5] = np.nan
    out: dict[str, Any] = {"B": 1, "T": T, "n": 2, "m": 1}
    for name, module, conv in (
        ("reference", reference, lambda a: a),
        ("torch64", torchkf, lambda a: torch.as_tensor(a, dtype=torch.float64)),
    ):
        kw = {k: conv(v) for k, v in sys_.items()}
        if module is torchkf:
            kw["validate"] = False
        for case, zc in zs.items():
            zc = conv(zc)
            run = lambda z=zc, f=module.kalman_filter, kw=kw: f(z, **kw)  # noqa: E731
            out[f"{name}_{case}_s"] = _best(run, max(1, repeats - 2))
        for case in ("random_20pct", "every_5th"):
            out[f"{name}_{case}_over_none"] = out[f"{name}_{case}_s"] / out[f"{name}_none_s"]
        for case in zs:
            out[f"{name}_{case}_us_per_step"] = 1e6 * out[f"{name}_{case}_s"] / T
    # Forward + backward (d loglik / dF) over the whole sequence, in a fresh process so that its
    # peak resident memory is its own.
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        out |= pool.apply(_forward_backward_memory, (sys_, z))
    return out


def _dynamax_nonlinear(
    zs: np.ndarray, Q: np.ndarray, R: np.ndarray, x0: np.ndarray, P0: np.ndarray, repeats: int
) -> dict[str, float]:
    """dynamax's UKF (the same Merwe points, α=0.5, β=2, κ=0) and EKF (Jacobians by JAX's
    forward mode) on the range-bearing model, float32, jit-compiled and vmapped over the B
    sequences: steps per second, best of ``repeats`` after a compiling call."""
    try:
        import jax
        import jax.numpy as jnp
        from dynamax.nonlinear_gaussian_ssm.inference_ekf import extended_kalman_filter
        from dynamax.nonlinear_gaussian_ssm.inference_ukf import (
            UKFHyperParams,
            unscented_kalman_filter,
        )
        from dynamax.nonlinear_gaussian_ssm.models import ParamsNLGSSM
    except ImportError:
        return {}
    f32 = jnp.float32
    A = jnp.kron(jnp.eye(2, dtype=f32), jnp.array([[1.0, 0.1], [0.0, 1.0]], dtype=f32))

    def f(x):
        return A @ x

    def h(x):
        return jnp.stack([jnp.sqrt(x[0] ** 2 + x[2] ** 2), jnp.arctan2(x[2], x[0])])

    Qj, Rj = jnp.asarray(Q, f32), jnp.asarray(R, f32)
    # dynamax's initial distribution is the prior of the first observation: x⁻_1, P⁻_1.
    params = ParamsNLGSSM(
        initial_mean=A @ jnp.asarray(x0, f32),
        initial_covariance=A @ jnp.asarray(P0, f32) @ A.T + Qj,
        dynamics_function=f,
        dynamics_covariance=Qj,
        emission_function=h,
        emission_covariance=Rj,
    )
    fields = ["filtered_means", "filtered_covariances"]
    hyper = UKFHyperParams(alpha=0.5, beta=2.0, kappa=0.0)
    ukf = jax.jit(
        jax.vmap(lambda z: unscented_kalman_filter(params, z, hyper, output_fields=fields))
    )
    ekf = jax.jit(jax.vmap(lambda z: extended_kalman_filter(params, z, output_fields=fields)))
    z = jnp.asarray(zs, f32)
    B, T, _ = zs.shape
    out = {}
    for name, fn in (("dynamax32_ukf", ukf), ("dynamax32_ekf", ekf)):
        out[name] = B * T / _best(lambda fn=fn: jax.block_until_ready(fn(z)), repeats)
    return out


def _nonlinear(
    tiny: bool, repeats: int, filterpy_sequences: int, peers: bool = True
) -> dict[str, Any]:
    """The non-linear filters at B=1024, T=200, n=4, m=2 (``--tiny``: B=16, T=20): a radar
    tracking (px, vx, py, vy) at constant velocity by range and bearing (validate's
    ``RangeBearingModel``). Ours: the torch UKF (Merwe points α=0.5, β=2, κ=0), CKF and EKF
    (Jacobians by torch.func) batched over the sequences, float32 and float64, and the numpy
    reference UKF batched; filterpy's UnscentedKalmanFilter one sequence at a time (timed on
    at most ``--filterpy-sequences`` of them: its cost is linear in B); with ``peers``, dynamax's
    UKF and EKF (:func:`_dynamax_nonlinear`) and our float32 UKF and EKF as multiples of them."""
    from filterpy.kalman import MerweScaledSigmaPoints as FilterpyMerwe
    from filterpy.kalman import UnscentedKalmanFilter

    from kalmanbc.evaluation.validate import RangeBearingModel
    from kalmanbc.filters import nonlinear
    from kalmanbc.filters.torchkf import nonlinear as tnl

    B, T = (16, 20) if tiny else (1024, 200)
    n, m = 4, 2
    rng = np.random.default_rng(2)
    md = RangeBearingModel()
    Q = 0.01 * np.eye(n)
    R = np.diag([0.5**2, 0.01**2])
    x0, P0 = np.array([50.0, 5.0, 30.0, -2.0]), np.diag([4.0, 1.0, 4.0, 1.0])
    # B trajectories of the model itself, from states drawn from the prior
    x = x0 + rng.standard_normal((B, n)) @ np.sqrt(P0)
    zs = np.empty((B, T, m))
    for t in range(T):
        x = md.f(x) + rng.standard_normal((B, n)) @ np.sqrt(Q)
        zs[:, t] = md.h(x) + rng.standard_normal((B, m)) @ np.sqrt(R)
    steps = B * T
    out: dict[str, Any] = {"B": B, "T": T, "n": n, "m": m, "model": "range-bearing"}

    def filterpy_run(k: int = min(B, filterpy_sequences)) -> None:
        for seq in zs[:k]:
            pts = FilterpyMerwe(n, 0.5, 2.0, 0.0)
            kf = UnscentedKalmanFilter(n, m, 1.0, md.h, lambda x, dt: md.f(x), pts)
            kf.x, kf.P, kf.Q, kf.R = x0.copy(), P0.copy(), Q, R
            for z in seq:
                kf.predict()
                kf.update(z)

    nfp = min(B, filterpy_sequences)
    out["filterpy_ukf"] = nfp * T / _best(filterpy_run, 1)
    pts = nonlinear.MerweScaledSigmaPoints(n, 0.5, 2.0, 0.0)
    ref = lambda: nonlinear.unscented_kalman_filter(zs, md.f, md.h, Q, R, x0, P0, pts)  # noqa: E731
    out["reference_ukf"] = steps / _best(ref, max(1, repeats - 2))
    for dtype, tag in ((torch.float32, "32"), (torch.float64, "64")):
        a = [torch.as_tensor(v, dtype=dtype) for v in (zs, Q, R, x0, P0)]
        args = (a[0], md.f, md.h, *a[1:])
        cases = {
            "ukf": lambda args=args: tnl.unscented_kalman_filter(*args, pts, validate=False),
            "ckf": lambda args=args: tnl.cubature_kalman_filter(*args, validate=False),
            "ekf": lambda args=args: tnl.extended_kalman_filter(*args, validate=False),
        }
        for case, fn in cases.items():
            out[f"torch{tag}_{case}"] = steps / _best(fn, repeats)
    for k in [k for k in out if k.startswith(("torch", "reference"))]:
        out[f"{k}_vs_filterpy_ukf"] = out[k] / out["filterpy_ukf"]
    if peers:
        out |= _dynamax_nonlinear(zs, Q, R, x0, P0, repeats)
        for case in ("ukf", "ekf"):
            if f"dynamax32_{case}" in out:
                out[f"torch32_{case}_vs_dynamax32"] = (
                    out[f"torch32_{case}"] / out[f"dynamax32_{case}"]
                )
    return out


def _forward_backward_memory(sys_: dict[str, np.ndarray], z: np.ndarray) -> dict[str, float]:
    """Seconds and peak resident memory (MB above the resident memory before it) of one torch
    float64 forward + backward pass over z (T, m)."""
    torch.set_num_threads(1)
    t = {k: torch.as_tensor(v, dtype=torch.float64) for k, v in sys_.items()}
    zt = torch.as_tensor(z, dtype=torch.float64)
    F = t.pop("F").requires_grad_(True)
    before = _reset_peak_kib()
    t0 = time.perf_counter()
    torchkf.kalman_filter(zt, F, **t, validate=False).log_likelihood.backward()
    seconds = time.perf_counter() - t0
    return {
        "torch64_forward_backward_s": seconds,
        "torch64_forward_backward_peak_mb": (_peak_kib() - before) / 1024,
    }


def _status_kib(field: str) -> float | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return float(line.split()[1])
    except OSError:
        pass
    return None


def _reset_peak_kib() -> float:
    """Reset the peak resident memory to the current one and return it, in KiB. (Linux; a
    spawned process's ru_maxrss starts at its parent's size at the fork, so the peak is read
    from /proc after clearing it. Elsewhere ru_maxrss, an upper bound.)"""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        return 0.0
    return _status_kib("VmRSS") or 0.0


def _peak_kib() -> float:
    peak = _status_kib("VmHWM")
    return peak if peak is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--threads", type=int, default=1, help="torch/JAX intra-op threads (default 1)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--filterpy-sequences", type=int, default=16)
    p.add_argument("--tiny", action="store_true", help="small sizes, one repeat (seconds; CI)")
    p.add_argument("--no-pin", action="store_true", help="do not pin the process to one core")
    p.add_argument("--no-long", action="store_true", help="skip the long-sequence rows")
    p.add_argument("--no-peers", action="store_true", help="kalmanbc and filterpy only")
    p.add_argument("--no-nonlinear", action="store_true", help="skip the non-linear filters' row")
    args = p.parse_args()
    if args.threads == 1:
        os.environ.setdefault(
            "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
        )
    if not args.no_pin and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    torch.set_num_threads(args.threads)
    sizes = TINY_SIZES if args.tiny else SIZES
    repeats = 1 if args.tiny else args.repeats
    rng = np.random.default_rng(0)
    sys_ = _system()
    results = []
    for B, T in sizes:
        data = _data(rng, B, T)
        row: dict[str, Any] = {"B": B, "T": T}
        nfp = min(B, args.filterpy_sequences)
        row["filterpy"] = nfp * T / _best(lambda d=data, n=nfp: _filterpy(sys_, d["zs"][:n]), 1)
        row |= _ours(sys_, data, repeats)
        if not args.no_peers:
            row |= _torch_kf(sys_, data["zs"], repeats)
            row |= _simdkalman(sys_, data["zs"], repeats)
            row |= _dynamax(sys_, data, repeats)
        fp = row["filterpy"]
        rates = {
            k: v
            for k, v in row.items()
            if k not in ("B", "T", "filterpy", "torch32_steps_to_steady_state")
        }
        row |= {f"{k}_vs_filterpy": v / fp for k, v in rates.items()}
        for case in CASES:
            ours = row.get(f"torch32_{case}")
            for peer in ("dynamax32", "torch_kf32"):
                if ours and row.get(f"{peer}_{case}"):
                    row[f"torch32_{case}_vs_{peer}"] = ours / row[f"{peer}_{case}"]
        results.append(row)
        if not args.json:
            print(f"B={B} T={T} done", flush=True)
    out = {
        "benchmark": "filter_speed",
        "unit": "steps per second (B*T / seconds), best of repeats",
        "n": N,
        "m": M,
        "missing_fraction": MISSING,
        "torch_threads": args.threads,
        "pinned_to_one_core": not args.no_pin,
        "load_average_at_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "peers": _versions(),
        "machine": platform.machine(),
        "results": results,
    }
    if not args.no_long:
        out["long"] = _long(args.tiny, args.repeats)
    if not args.no_nonlinear:
        out["nonlinear"] = _nonlinear(
            args.tiny, repeats, args.filterpy_sequences, peers=not args.no_peers
        )
    out["load_average_at_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for r in results:
            print(f"B={r['B']:>5} T={r['T']:>5}")
            for k, v in r.items():
                if k in ("B", "T") or "_vs_" in k:
                    continue
                ratio = r.get(f"{k}_vs_filterpy")
                extra = f"  ({ratio:.1f}x filterpy)" if ratio else ""
                print(f"  {k:<34} {v:>14,.0f}{extra}")
            for k, v in r.items():
                if "_vs_" in k and not k.endswith("_vs_filterpy"):
                    print(f"  {k:<50} {v:6.2f}")
        for key in ("long", "nonlinear"):
            if key in out:
                print(json.dumps(out[key], indent=2))


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("filterpy", "torch-kf", "simdkalman", "dynamax", "jax"):
        with contextlib.suppress(PackageNotFoundError):
            out[name] = version(name)
    return out


if __name__ == "__main__":
    main()
