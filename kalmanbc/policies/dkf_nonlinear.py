"""The non-linear DKF's latent transition and its filter (``dynamics="mlp"`` of
:class:`kalmanbc.policies.dkf.DKFPolicy`).

The latent transition mean gains a learned drift g_θ over the step::

    x⁻_k = f(x_{k-1}, u_k) = F x_{k-1} + B u_k + dt · g_θ(x_{k-1}, u_k)
    g_θ(x, u) = W₂ tanh(W₁ [x | u] + b₁) + b₂          (W₂ = 0, b₂ = 0 at initialisation)
    z_k = H x_k + v_k                                  (the observation stays linear)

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

from kalmanbc.filters.nonlinear import MerweScaledSigmaPoints
from kalmanbc.filters.torchkf import nonlinear as torch_nonlinear

__all__ = [
    "DYNAMICS",
    "FILTERS",
    "LatentDrift",
    "nonlinear_filter",
    "transition",
    "transition_jacobian",
]

#: the DKF's latent dynamics: the linear model, or the linear model plus an MLP drift
DYNAMICS = ("linear", "mlp")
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


def transition(policy: Any, x: Tensor, u: Tensor | None) -> Tensor:
    """f(x, u) = F x + B u + dt · g_θ(x, u) for x (..., n), u (..., A) (None: no control)."""
    xp = x @ policy.F.mT
    if u is not None and policy.B is not None:
        xp = xp + u @ policy.B.mT
    return xp + policy.dt * policy.drift(x, u)


def transition_jacobian(policy: Any, x: Tensor, u: Tensor | None) -> Tensor:
    """∂f/∂x (..., n, n) = F + dt · ∂g_θ/∂x at x (..., n)."""
    return policy.F + policy.dt * policy.drift.jacobian(x, u)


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
        return torch_nonlinear.extended_kalman_filter(
            z,
            f,
            h,
            Q,
            R,
            x,
            P,
            F_jac=lambda xs, us=None: transition_jacobian(policy, xs, us),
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
