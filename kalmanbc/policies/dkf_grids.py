"""The autonomous DKF's cached grids: Q(t_j), R(t_j) and the covariance pass over step counts.

In the autonomous ODE mode Q(t) and R(t) depend on the time t_j = j·dt since an episode's first
real step only, so the filter's covariance recursion P_j, K_j (from P_0, with Q(t_j), R(t_j)) is
a function of the step count j alone. :func:`covariance_grid` holds (Q_j, R_j) and
:func:`gain_grid` the pass (P_j, K_j) after real step j; outside autograd both are cached on the
:class:`~kalmanbc.policies.dkf.DKFPolicy` (``_grid_cache``, ``_gain_cache``), extended by
doubling (continuing the same recursion, so an extended grid equals the one-shot one bit for
bit) and recomputed when a weight, the dtype or the device changes. Windows
(:func:`window_covariances`) and streams at different step counts (:func:`step_by_count`,
:func:`state_covariance`) read their covariances from them instead of each running its own pass.

The policy's methods of the same names (``DKFPolicy.covariance_grid`` …) call these; ``policy``
is the :class:`~kalmanbc.policies.dkf.DKFPolicy` acting.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from kalmanbc.filters import torchkf

__all__ = [
    "covariance_grid",
    "gain_grid",
    "on_grid",
    "state_covariance",
    "step_by_count",
    "window_covariances",
]


def covariance_grid(policy: Any, T: int) -> tuple[Tensor, Tensor]:
    """Autonomous mode: (Q (≥T, n, n), R (≥T, m, m)) at t_j = j·dt, j = 0, 1, ….

    With autograd on, computed afresh (training: the weights change every step). Without it
    (evaluation, streaming), the grid is cached, extended by doubling, and recomputed when
    any ODE weight changes (tracked by tensor versions) or the dtype or device does; this
    makes a streaming step O(1) and the extended grid equals the one-shot grid exactly.
    """
    ode = policy.ode
    if torch.is_grad_enabled():
        theta = ode.trajectory(T, policy.dt)
        return ode.covariances(theta)
    params = list(ode.parameters())
    key = (
        tuple(p._version for p in params),
        tuple(id(p) for p in params),
        params[0].dtype,
        params[0].device,
        torch.is_inference_mode_enabled(),
    )
    cache = policy._grid_cache
    if cache is None or cache["key"] != key:
        theta = ode.trajectory(max(T, 64), policy.dt)
        Q, R = ode.covariances(theta)
        cache = policy._grid_cache = {"key": key, "theta": theta, "Q": Q, "R": R}
    K = cache["theta"].shape[0]
    if K < T:
        K_new = max(T, 2 * K)
        more = ode.trajectory(
            K_new - K + 1, policy.dt, theta_start=cache["theta"][-1], start_step=K - 1
        )[1:]
        Q, R = ode.covariances(more)
        cache["theta"] = torch.cat([cache["theta"], more])
        cache["Q"] = torch.cat([cache["Q"], Q])
        cache["R"] = torch.cat([cache["R"], R])
    return cache["Q"], cache["R"]


def gain_grid(policy: Any, T: int) -> tuple[Tensor, Tensor]:
    """Autonomous mode, outside autograd: (P (≥T, n, n), K (≥T, n, m)) after real step j.

    The covariances of an episode depend on its step count only (every episode starts
    from P_0 and sees Q(t_j), R(t_j) at its j-th step), so streams that are at different
    steps (after ``reset_where``) read them from one covariance pass instead of each
    carrying its own. Cached like :func:`covariance_grid` (extended by continuing the same
    recursion, so the extended grid equals the one-shot one) and recomputed when a weight
    changes.
    """
    Qg, Rg = policy.covariance_grid(T)
    params = (policy.F, policy.H, policy.p0_theta, *policy.ode.parameters())
    key = (tuple(p._version for p in params), tuple(id(p) for p in params), Qg.shape[0])
    cache = policy._gain_cache
    if cache is None or cache["key"][:2] != key[:2] or cache["P"].shape[0] < T:
        start = 0 if cache is None or cache["key"][:2] != key[:2] else cache["P"].shape[0]
        stop = max(T, 2 * start, 64)
        Qg, Rg = policy.covariance_grid(stop)
        P = policy.P0() if start == 0 else cache["P"][-1]
        # The step loop: continuing it from the last P gives the one-shot grid bit for bit
        # (a scan of the pass would agree with it to rounding only).
        with torchkf.forced(covariance="loop"):
            cov = torchkf.covariances(
                policy.F, policy.H, Qg[start:stop], Rg[start:stop], P, stop - start, validate=False
            )
        if start:
            cov = torchkf.Covariances(
                *(torch.cat([a, b]) for a, b in zip(cache["cov"], cov, strict=True))
            )
        cache = policy._gain_cache = {"key": key, "P": cov.P, "K": cov.K, "cov": cov}
    return cache["P"], cache["K"]


def window_covariances(policy: Any, T: int) -> torchkf.Covariances:
    """Autonomous mode, outside autograd: the covariance pass of a window of T real steps,
    the first T steps of :func:`gain_grid`'s (every window starts from P_0 at t = 0 and
    sees Q(t_j), R(t_j) at its j-th step, so the pass is the same for every window and
    every call; the same loop, so the same bits as filtering the window afresh)."""
    policy.gain_grid(T)
    assert policy._gain_cache is not None
    return torchkf.Covariances(*(a[:T] for a in policy._gain_cache["cov"]))


def step_by_count(policy: Any, obs: Tensor, u: Tensor | None, k: Tensor) -> Tensor:
    """One autonomous step for streams at steps k (B,): x_k = x⁻ + K_k (z − H x⁻) with the
    gain of step count k from :func:`gain_grid` (the filter's mean update, batched gains).
    Only the gain is gathered: the state keeps the step counts, from which
    :func:`state_covariance` reads P when it is asked for."""
    s = policy._state
    assert s is not None
    K = policy.gain_grid(int(k.max()) + 1)[1][k]  # (B, n, m), m ≪ n, not P's (B, n, n)
    xp = s["x"] @ policy.F.mT
    if u is not None:
        xp = xp + u @ policy.B.mT
    return torchkf.mean_update(xp, obs, policy.H, K)


def state_covariance(policy: Any, state: dict[str, Tensor]) -> Tensor:
    """The filtered P (B, n, n) of a stream state. A state without "P" (autonomous mode,
    every stream on the covariance grid: P depends on its step count c only) reads it
    from the grid, P_0 at c = 0 and the grid's P after real step c − 1 otherwise; a
    broadcast view when all streams are at one step."""
    if "P" in state:
        return state["P"]
    k = state["steps"]
    B, n = k.shape[0], policy.n
    c, together = int(k.max()), bool((k == k[0]).all())
    if together and c > 0:
        return policy.gain_grid(c)[0][c - 1].expand(B, n, n)
    with torch.no_grad():
        P0 = policy.P0()
    if together:
        return P0.expand(B, n, n)
    P_grid = policy.gain_grid(c)[0]
    return torch.where((k == 0).view(B, 1, 1), P0, P_grid[(k - 1).clamp(min=0)])


def on_grid(policy: Any, state: dict[str, Tensor]) -> bool:
    """Whether every stream's P is known to be the grid's P of its step count: the
    autonomous mode, linear dynamics, and P either read from the grid or still the batch's
    one shared recursion (a step under autograd writes each stream's own P)."""
    return (
        policy.drift is None
        and policy.ode_mode.shared_covariances
        and ("P" not in state or state["P"].stride(0) == 0)
    )
