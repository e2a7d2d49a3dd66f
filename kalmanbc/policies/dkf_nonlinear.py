"""The non-linear DKF (``dynamics="mlp"`` or ``"ode"`` of
:class:`kalmanbc.policies.dkf.DKFPolicy`): its latent transition and filter, the checks of its
arguments, its window pass and streaming step.

The latent transition mean gains a learned increment Δ_θ over the step::

    x⁻_k = f(x_{k-1}, u_k) = F x_{k-1} + B u_k + Δ_θ(x_{k-1}, u_k)
    g_θ(x, u) = W₂ tanh(W₁ [x | u] + b₁) + b₂          (W₂ = 0, b₂ = 0 at initialisation)
    z_k = H x_k + v_k                                  (the observation stays linear)

with Δ_θ(x, u) = dt · g_θ(x, u) for ``dynamics="mlp"`` (one Euler step of the drift), or, for
``dynamics="ode"``, Δ_θ(x, u) = φ_dt(x; u) − x, where φ_s solves the Neural ODE
dy/ds = g_θ(y, u), y(0) = x, over the step (u held, s in [0, dt]) by torchdiffeq's fixed-grid
``dynamics_solver`` (Euler, midpoint or RK4) in ``dynamics_steps`` equal steps. Its Jacobian
∂φ_dt/∂x comes from the variational equation dJ/ds = ∂g_θ/∂y(y(s)) J, J(0) = I, integrated with
the same solver on the same grid as y: for an explicit Runge-Kutta method that is the exact
Jacobian of the discrete map, not an approximation of it (tested against ``torch.func``). With
one Euler step, "ode" is "mlp" (to rounding, tested).

with Q(t_k), R(t_k) from the covariance ODE as in the linear DKF, and the mean and covariance
propagated by the torch EKF (``filter="ekf"``: F_k = ∂f/∂x at x_{k-1}, in closed form, as
``torch.func`` gives it at a twentieth of the cost) or UKF (``filter="ukf"``: Van der Merwe's
sigma points with α = 1, β = 2, κ = 0, so every weight is positive and P⁻ stays SPD in float32,
and h = H given as its matrix, so the update is the linear Joseph form)
of :mod:`kalmanbc.filters.torchkf.nonlinear`; the Kalman step itself lives there. With W₂ = 0
and b₂ = 0, f is linear and both filters are the linear DKF's filter (to rounding;
``tests/test_policies_dkf.py`` checks 1e-10 in float64).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn
from torchdiffeq import odeint

from kalmanbc.core.checks import check_positive_int
from kalmanbc.filters.nonlinear import MerweScaledSigmaPoints
from kalmanbc.filters.torchkf import nonlinear as torch_nonlinear

__all__ = [
    "DYNAMICS",
    "FILTERS",
    "SOLVERS",
    "LatentDrift",
    "LatentFlow",
    "check_dynamics",
    "check_dynamics_with",
    "filter_window",
    "make_drift",
    "nonlinear_filter",
    "step",
    "transition",
    "transition_and_jacobian",
    "transition_jacobian",
]

#: the DKF's latent dynamics: the linear model, or the linear model plus an MLP drift taken as
#: one Euler step ("mlp") or integrated as a Neural ODE over the step ("ode")
DYNAMICS = ("linear", "mlp", "ode")
#: torchdiffeq's fixed-grid solvers for ``dynamics="ode"``
SOLVERS = ("euler", "midpoint", "rk4")
#: the filters of the non-linear dynamics
FILTERS = ("ekf", "ukf")


class LatentDrift(nn.Module):
    """g_θ(x (..., n)[, u (..., k)]) -> (..., n) = W₂ tanh(W₁ [x | u] + b₁) + b₂, acting on the
    last axis (u broadcast against x's batch); the last layer starts at zero, so a new
    non-linear DKF starts as the linear one."""

    def __init__(self, n: int, k: int, hidden: int) -> None:
        super().__init__()
        self.k = k
        self.net = nn.Sequential(nn.Linear(n + k, hidden), nn.Tanh(), nn.Linear(hidden, n))
        self.zero_last_layer_()

    @property
    def last(self) -> nn.Linear:
        """The output layer (W₂, b₂)."""
        return self.net[2]

    def zero_last_layer_(self) -> None:
        """W₂ = 0, b₂ = 0: g_θ ≡ 0 and the transition is linear."""
        with torch.no_grad():
            self.last.weight.zero_()
            self.last.bias.zero_()

    def _input(self, x: Tensor, u: Tensor | None) -> Tensor:
        if not self.k:
            return x
        if u is None:
            u = x.new_zeros(self.k)
        return torch.cat([x, u.expand(*x.shape[:-1], self.k)], -1)

    def forward(self, x: Tensor, u: Tensor | None = None) -> Tensor:
        return self.net(self._input(x, u))

    def jacobian(self, x: Tensor, u: Tensor | None = None) -> Tensor:
        """∂g/∂x (..., n, n) = W₂ diag(1 - tanh²(W₁ [x | u] + b₁)) W₁ₓ, W₁ₓ the columns of W₁
        that read x: in closed form, since torch.func's forward mode costs ~20x more here."""
        first = self.net[0]
        s = 1.0 - torch.tanh(first(self._input(x, u))).square()  # (..., h)
        return (self.last.weight * s.unsqueeze(-2)) @ first.weight[:, : x.shape[-1]]

    def increment(self, x: Tensor, u: Tensor | None, dt: float) -> Tensor:
        """Δ(x, u) (..., n) = dt · g_θ(x, u): the drift's share of the step."""
        return dt * self(x, u)

    def increment_jacobian(self, x: Tensor, u: Tensor | None, dt: float) -> Tensor:
        """∂Δ/∂x (..., n, n) = dt · ∂g_θ/∂x."""
        return dt * self.jacobian(x, u)

    def increment_and_jacobian(
        self, x: Tensor, u: Tensor | None, dt: float
    ) -> tuple[Tensor, Tensor]:
        """(Δ, ∂Δ/∂x) at once: what the EKF needs at every step."""
        return self.increment(x, u, dt), self.increment_jacobian(x, u, dt)


class LatentFlow(LatentDrift):
    """The drift as a Neural ODE over the step: Δ(x, u) = φ_dt(x; u) − x with dy/ds = g_θ(y, u),
    y(0) = x, solved by torchdiffeq's ``solver`` on ``steps`` equal steps of [0, dt]."""

    def __init__(self, n: int, k: int, hidden: int, solver: str, steps: int) -> None:
        super().__init__(n, k, hidden)
        self.solver = solver
        self.steps = steps

    def _grid(self, x: Tensor, dt: float) -> Tensor:
        return torch.linspace(0.0, dt, self.steps + 1, dtype=x.dtype, device=x.device)

    def increment(self, x: Tensor, u: Tensor | None, dt: float) -> Tensor:
        """Δ(x, u) (..., n) = φ_dt(x; u) − x."""
        y = odeint(lambda s, y: self(y, u), x, self._grid(x, dt), method=self.solver)
        return y[-1] - x

    def increment_jacobian(self, x: Tensor, u: Tensor | None, dt: float) -> Tensor:
        """∂Δ/∂x (..., n, n) = J(dt) − I: see :meth:`increment_and_jacobian`."""
        return self.increment_and_jacobian(x, u, dt)[1]

    def increment_and_jacobian(
        self, x: Tensor, u: Tensor | None, dt: float
    ) -> tuple[Tensor, Tensor]:
        """(Δ, ∂Δ/∂x) in one solve: J from the variational equation dJ/ds = ∂g/∂y · J,
        J(0) = I, stepped beside y by the same solver (the discrete map's exact Jacobian)."""
        eye = torch.eye(x.shape[-1], dtype=x.dtype, device=x.device).expand(*x.shape, x.shape[-1])

        def field(s: Tensor, state: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
            y, J = state
            return self(y, u), self.jacobian(y, u) @ J

        y, J = odeint(field, (x, eye.clone()), self._grid(x, dt), method=self.solver)
        return y[-1] - x, J[-1] - eye


def _linear_part(policy: Any, x: Tensor, u: Tensor | None) -> Tensor:
    """F x + B u (B u left out without control)."""
    xp = x @ policy.F.mT
    if u is not None and policy.B is not None:
        xp = xp + u @ policy.B.mT
    return xp


def transition(policy: Any, x: Tensor, u: Tensor | None) -> Tensor:
    """f(x, u) = F x + B u + Δ_θ(x, u) for x (..., n), u (..., A) (None: no control)."""
    return _linear_part(policy, x, u) + policy.drift.increment(x, u, policy.dt)


def transition_jacobian(policy: Any, x: Tensor, u: Tensor | None) -> Tensor:
    """∂f/∂x (..., n, n) = F + ∂Δ_θ/∂x at x (..., n)."""
    return policy.F + policy.drift.increment_jacobian(x, u, policy.dt)


def transition_and_jacobian(policy: Any, x: Tensor, u: Tensor | None) -> tuple[Tensor, Tensor]:
    """(f(x, u), ∂f/∂x) in one pass of the drift (one ODE solve for ``dynamics="ode"``)."""
    d, J = policy.drift.increment_and_jacobian(x, u, policy.dt)
    return _linear_part(policy, x, u) + d, policy.F + J


def nonlinear_filter(
    policy: Any,
    z: Tensor,
    u: Tensor | None,
    Q: Tensor,
    R: Tensor,
    x: Tensor,
    P: Tensor,
    mask: Tensor | None = None,
) -> torch_nonlinear.NonlinearFilterResult:
    """Filter z (B, T, m) from (x (B, n) or (n,), P (B, n, n) or (n, n)) with the policy's
    transition f and h(x) = H x, by its ``filter``: Q (T, n, n) or (B, T, n, n), R likewise,
    u (B, T, A) or None, mask (B, T) bool (False: predicted, not updated) or None."""

    def f(xs: Tensor, us: Tensor | None = None) -> Tensor:
        return transition(policy, xs, us)

    def h(xs: Tensor) -> Tensor:
        return xs @ policy.H.mT

    us = u if policy.control else None
    if policy.filter == "ekf":
        # The EKF asks for f(x, u) and then ∂f/∂x at the same (x, u): both come from one pass of
        # the drift, the Jacobian kept for the call that follows (one ODE solve, not two).
        last: dict[str, Any] = {}

        def f_keep(xs: Tensor, us: Tensor | None = None) -> Tensor:
            value, last["J"] = transition_and_jacobian(policy, xs, us)
            last["at"] = (xs, us)
            return value

        def F_jac(xs: Tensor, us: Tensor | None = None) -> Tensor:
            at = last.pop("at", None)
            if at is not None and at[0] is xs and at[1] is us:
                return last.pop("J")
            return transition_jacobian(policy, xs, us)

        return torch_nonlinear.extended_kalman_filter(
            z,
            f_keep,
            h,
            Q,
            R,
            x,
            P,
            F_jac=F_jac,
            H_jac=lambda xs: policy.H,
            us=us,
            mask=mask,
            validate=False,
        )
    points = MerweScaledSigmaPoints(policy.n, alpha=1.0, beta=2.0, kappa=0.0)
    # h is linear: given as the matrix H, the UKF's update is the linear one (Joseph form),
    # which keeps P positive definite in float32 where P⁻ - K S Kᵀ lost it in training.
    return torch_nonlinear.unscented_kalman_filter(
        z, f, policy.H, Q, R, x, P, points, us=us, mask=mask, validate=False
    )


def check_dynamics(
    dynamics: str,
    filter: str,
    dynamics_hidden: int,
    dynamics_solver: str = "rk4",
    dynamics_steps: int = 1,
) -> None:
    """ValueError unless ``dynamics`` is one of :data:`DYNAMICS`, ``filter`` one of
    :data:`FILTERS` (``"ekf"``, the default, with linear dynamics), ``dynamics_hidden`` and
    ``dynamics_steps`` positive ints and ``dynamics_solver`` one of :data:`SOLVERS`: the
    DKFPolicy arguments of this module."""
    if dynamics not in DYNAMICS:
        raise ValueError(f"dynamics: expected one of {DYNAMICS}, got {dynamics!r}")
    if filter not in FILTERS:
        raise ValueError(f"filter: expected one of {FILTERS}, got {filter!r}")
    check_positive_int("dynamics_hidden", dynamics_hidden)
    if dynamics_solver not in SOLVERS:
        raise ValueError(f"dynamics_solver: expected one of {SOLVERS}, got {dynamics_solver!r}")
    check_positive_int("dynamics_steps", dynamics_steps)
    if dynamics == "linear" and filter != "ekf":
        raise ValueError(
            f"filter: applies with dynamics='mlp' or 'ode' (linear dynamics are filtered "
            f"exactly), got filter={filter!r} with dynamics='linear'"
        )


def make_drift(
    dynamics: str, n: int, k: int, hidden: int, solver: str, steps: int
) -> LatentDrift | None:
    """The increment Δ_θ of ``dynamics``: None for linear dynamics, a :class:`LatentDrift`
    (one Euler step) for "mlp", a :class:`LatentFlow` (the Neural ODE over the step) for "ode"."""
    if dynamics == "linear":
        return None
    if dynamics == "mlp":
        return LatentDrift(n, k, hidden)
    return LatentFlow(n, k, hidden, solver, steps)


def check_dynamics_with(dynamics: str, ode_mode: Any, mode: str, memory_weight: float) -> None:
    """ValueError where non-linear dynamics meet what needs the linear ones: an ODE mode
    without shared covariances (``mode`` other than 'autonomous'), or ``memory_weight`` > 0
    (the linear filter's closed-loop matrix)."""
    if dynamics != "linear" and not ode_mode.shared_covariances:
        raise ValueError(f"dynamics: {dynamics!r} needs mode='autonomous', got mode={mode!r}")
    if dynamics != "linear" and memory_weight > 0:
        raise ValueError(
            "memory_weight: needs dynamics='linear' (its closed-loop matrix (I - K H) F is "
            f"the linear filter's), got dynamics={dynamics!r}"
        )


def filter_window(
    policy: Any, z: Tensor, u: Tensor | None, lengths: Tensor, padded: bool
) -> tuple[Tensor, Tensor, Tensor]:
    """Filter windows' real steps z (B, T, m), shifted to the front (row b has ``lengths[b]``
    real steps), from the prior (x_0, P_0): ``(x (B, T, n), P (B, T, n, n), log-likelihoods
    (B, T))``. P depends on the means, so it is per window; steps past a row's length are
    predicted but not updated, and never read."""
    T = z.shape[1]
    Q, R = policy.covariance_grid(T)
    steps = torch.arange(T, device=z.device)
    real = steps < lengths.unsqueeze(-1) if padded else None
    res = nonlinear_filter(policy, z, u, Q[:T], R[:T], policy.x0, policy.P0(), real)
    return res.x, res.P, res.log_likelihoods


def step(policy: Any, obs: Tensor, u: Tensor | None) -> Tensor:
    """One streaming step of the non-linear filter for every stream of ``policy._state``
    (updated in place), at its own step count k (B,): Q(t_k), R(t_k) gathered per stream
    unless every stream is at one step. The logits (B, A)."""
    s = policy._state
    assert s is not None
    k = s["steps"]
    Qg, Rg = policy.covariance_grid(int(k.max()) + 1)
    if bool((k == k[0]).all()):
        Q, R = Qg[int(k[0])], Rg[int(k[0])]
    else:
        Q, R = Qg[k].unsqueeze(-3), Rg[k].unsqueeze(-3)  # (B, T=1, ., .)
    res = nonlinear_filter(
        policy, obs[:, None], None if u is None else u[:, None], Q, R, s["x"], s["P"]
    )
    x, P = res.x[:, 0], res.P[:, 0]
    s["x"], s["P"], s["steps"] = x, P, k + 1
    return policy._head(x, P, obs)
