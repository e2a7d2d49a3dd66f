"""The DKF's two ODE modes, one object each: what filtering a window, starting a stream and one
streaming step do in each (:class:`kalmanbc.policies.dkf.DKFPolicy` holds the mode of its
:class:`~kalmanbc.dynamics.ODEConfig` as ``policy.ode_mode``).

``autonomous`` (:class:`AutonomousMode`)
    Q(t), R(t) depend on the time since the episode's first real step only, so the covariance
    recursion depends on the step count only: one covariance pass (the policy's cached grids)
    serves every window, and every stream at one step (:attr:`ODEMode.shared_covariances`).
``innovation`` (:class:`InnovationMode`)
    The ODE is driven by the previous step's normalised innovation, so Q and R differ per
    episode and the ODE is integrated step by step beside the filter; a stream also carries the
    ODE state θ and the last innovation c.

The modes call the policy's own pieces (its grids, head and filter parameters); they hold no
state of their own.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch import Tensor

from kalmanbc.dynamics import normalised_innovation
from kalmanbc.filters import torchkf

__all__ = ["ODE_MODES", "AutonomousMode", "InnovationMode", "ODEMode"]


class ODEMode:
    """One ODE mode of a DKF (module docstring). ``policy`` is the
    :class:`~kalmanbc.policies.dkf.DKFPolicy` acting."""

    #: the :class:`~kalmanbc.dynamics.ODEConfig` ``mode`` this object implements
    name: ClassVar[str] = ""
    #: whether the covariances depend on the step count only (one pass shared by the batch)
    shared_covariances: ClassVar[bool] = False

    def filter_window(
        self, policy: Any, z: Tensor, u: Tensor | None, T: int
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Filter the windows' real steps ``z (B, T, m)`` (shifted to the front) from the prior:
        ``(x (B, T, n), P (B, T, n, n) or a broadcast view, log-likelihoods (B, T))``."""
        raise NotImplementedError

    def initial_state(self, policy: Any, state: dict[str, Tensor], batch_size: int) -> None:
        """Add this mode's entries to a fresh stream state (x and P are there)."""

    def step(self, policy: Any, obs: Tensor, u: Tensor | None) -> Tensor:
        """One streaming step of every stream from ``policy._state``, updated in place: the
        logits ``(B, A)``."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class AutonomousMode(ODEMode):
    """``autonomous``: Q(t_j), R(t_j) on the policy's cached grid, one covariance pass."""

    name = "autonomous"
    shared_covariances = True

    def filter_window(
        self, policy: Any, z: Tensor, u: Tensor | None, T: int
    ) -> tuple[Tensor, Tensor, Tensor]:
        Q, R = policy.covariance_grid(T)
        # Outside autograd (deployment) the covariance pass is read from the grid: it is the
        # same for every window, and was most of a deployed step's cost.
        cov = None if torch.is_grad_enabled() else policy.window_covariances(T)
        # Steps past a row's length are filtered padding: finite, and never read.
        res = torchkf.kalman_filter(
            z,
            policy.F,
            policy.H,
            Q[:T],
            R[:T],
            policy.x0,
            policy.P0(),
            B=policy.B,
            us=u,
            validate=False,
            covariances=cov,
        )
        if policy.memory_weight > 0 and policy.training and torch.is_grad_enabled():
            policy._penalty = policy.memory_weight * policy._window_memory(
                res.P_prior[(0,) * (res.P_prior.dim() - 3) + (T - 1,)], R[T - 1]
            )
        return res.x, res.P, res.log_likelihoods

    def step(self, policy: Any, obs: Tensor, u: Tensor | None) -> Tensor:
        s = policy._state
        k = s["steps"]
        together = bool((k == k[0]).all())
        if not together and policy._on_grid(s) and not torch.is_grad_enabled():
            x = policy._step_by_count(obs, u, k)
            s.pop("P", None)
            s["x"], s["steps"] = x, k + 1
            P_k = policy._state_covariance(s) if "logvar" in policy.head_inputs else None
            return policy._head(x, P_k, obs)
        Qg, Rg = policy.covariance_grid(int(k.max()) + 1)
        P = policy._state_covariance(s)
        synchronised = together and P.stride(0) == 0
        if synchronised:
            k0 = int(k[0])  # in step: one shared covariance recursion
            Q, R, P = Qg[k0], Rg[k0], P[0]
        else:
            Q, R = Qg[k].unsqueeze(-3), Rg[k].unsqueeze(-3)  # (B, T=1, ., .)
        res = torchkf.kalman_filter(
            obs[:, None],
            policy.F,
            policy.H,
            Q,
            R,
            s["x"],
            P,
            B=policy.B,
            us=None if u is None else u[:, None],
            validate=False,
        )
        x, P = res.x[:, 0], res.P[:, 0]
        s["x"], s["P"], s["steps"] = x, P, k + 1
        return policy._head(x, P, obs)


class InnovationMode(ODEMode):
    """``innovation``: θ driven by the filter's innovations, integrated step by step."""

    name = "innovation"
    shared_covariances = False

    def filter_window(
        self, policy: Any, z: Tensor, u: Tensor | None, T: int
    ) -> tuple[Tensor, Tensor, Tensor]:
        # θ depends on the filter's innovations, so integrate step by step.
        ode, dt = policy.ode, policy.dt
        x, P = policy.x0.expand(z.shape[0], policy.n), policy.P0()
        theta = ode.theta0.expand(z.shape[0], ode.p)
        c = None
        xs, Ps, lls = [], [], []
        for j in range(T):
            if j > 0:
                theta = ode.advance(theta, dt, c=c, t=(j - 1) * dt)
            Q, R = ode.covariances(theta)
            x, P = torchkf.predict(
                x, P, policy.F, Q, policy.B, None if u is None else u[:, j], validate=False
            )
            up = torchkf.update(x, P, z[:, j], policy.H, R, validate=False)
            x, P = up.x, up.P
            c = normalised_innovation(up.y, up.S)
            xs.append(x)
            Ps.append(P)
            lls.append(up.log_likelihood)
        return torch.stack(xs, 1), torch.stack(Ps, 1), torch.stack(lls, 1)

    def initial_state(self, policy: Any, state: dict[str, Tensor], batch_size: int) -> None:
        P0 = state["P"]
        state["theta"] = policy.ode.theta0.detach().expand(batch_size, policy.ode.p)
        state["c"] = torch.zeros(batch_size, policy.m, dtype=P0.dtype, device=P0.device)

    def step(self, policy: Any, obs: Tensor, u: Tensor | None) -> Tensor:
        s = policy._state
        k = s["steps"]
        adv = policy.ode.advance(
            s["theta"], policy.dt, c=s["c"], t=(k - 1).clamp(min=0).to(s["c"].dtype) * policy.dt
        )
        theta = torch.where((k > 0).unsqueeze(-1), adv, s["theta"])
        Q, R = policy.ode.covariances(theta)
        x, P = torchkf.predict(s["x"], s["P"], policy.F, Q, policy.B, u, validate=False)
        up = torchkf.update(x, P, obs, policy.H, R, validate=False)
        x, P = up.x, up.P
        s["theta"] = theta
        s["c"] = normalised_innovation(up.y, up.S)
        s["x"], s["P"], s["steps"] = x, P, k + 1
        return policy._head(x, P, obs)


#: ``ODEConfig.mode`` -> its mode object
ODE_MODES: dict[str, ODEMode] = {m.name: m for m in (AutonomousMode(), InnovationMode())}
