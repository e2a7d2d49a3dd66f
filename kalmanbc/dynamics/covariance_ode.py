"""Neural-ODE process and measurement noise covariances Q(t), R(t) for a Kalman filter.

The ODE state θ (..., p) holds the Cholesky parameters (:mod:`kalmanbc.dynamics.cholesky`) of
Q (n×n) followed by those of R (m×m)::

    θ = [θ_Q, θ_R],   Q(t) = L_Q L_Qᵀ + ε I,   R(t) = L_R L_Rᵀ + ε I

so Q(t) and R(t) are symmetric positive definite, with every eigenvalue ≥ ε, for every θ. θ
evolves by

    dθ/dt = f_φ(t, θ, c) - κ (θ - θ₀),     θ(0) = θ₀ (a learned parameter)

where f_φ is a small MLP (``depth`` hidden layers of ``hidden`` units, bounded activation by
default) on the concatenation [θ, c, t] (c and t only in the modes that use them), and κ ≥ 0 is
an optional relaxation rate (``relaxation``, 1/s, default 0: the pure Neural ODE) that keeps
|θ - θ₀| ≤ sup|f_φ| / κ over arbitrarily long horizons. Time t is physical: seconds since the
first real step, the step being the environment's dt (0.02 s CartPole, 0.2 s Acrobot).

Two modes:

``autonomous``
    c is absent; the thesis's "the parameters evolve by their own dynamics". θ(t) is the same for
    every sequence, so :meth:`CovarianceODE.trajectory` integrates it once over the whole grid
    t_k = k·dt, k = 0..T-1.
``innovation``
    c is the previous step's normalised innovation L_S⁻¹ y (m-dimensional, whitened by the
    Cholesky factor of S), so the noise adapts to what the filter sees. θ is integrated step by
    step with :meth:`CovarianceODE.advance` over [t_{k-1}, t_k] with c_{k-1} held constant.

Zeroing the vector field: :meth:`CovarianceODE.zero_vector_field_` (or ``zero_init=True``, the
default) sets the MLP's last layer to zero. Then f_φ ≡ 0, θ₀ is a fixed point (the relaxation
term vanishes there too), every solver step adds exactly 0, and Q(t) = Q(0), R(t) = R(0)
bitwise: the model reduces to a classical Kalman filter with constant noise. Training starts
from there and learns the deviations (the last layer still gets gradients).

Solver: any ``torchdiffeq.odeint`` method; ``rk4`` with one step per dt is the default (fixed
cost, the same arithmetic whether integrated over the whole grid or step by step).
``step_size`` sets a smaller fixed step; ``rtol``/``atol`` are for adaptive methods (dopri5...).
:meth:`CovarianceODE.advance` and :meth:`CovarianceODE.trajectory` with ``euler`` or ``rk4`` and
one step per dt (no ``step_size``) take those steps directly, in one graph (:func:`fixed_step`:
torchdiffeq's arithmetic, operation for operation, so the same numbers, without odeint's per-call
and per-step overhead); ``fixed_step = False`` on the module forces ``odeint`` (the reference
path, which adaptive methods always take).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from typing import Any

import torch
import torch.nn.functional as nnf
from torch import Tensor, nn
from torchdiffeq import odeint

from kalmanbc.core.checks import check_choice, check_positive_int
from kalmanbc.dynamics.cholesky import covariance, isotropic_params, num_params

__all__ = [
    "ACTIVATIONS",
    "DIRECT_METHODS",
    "FIXED_STEP_METHODS",
    "METHODS",
    "MODES",
    "CovarianceODE",
    "ODEConfig",
    "fixed_step",
    "normalised_innovation",
]

MODES = ("autonomous", "innovation")
DIRECT_METHODS = ("euler", "rk4")  # advance() steps these itself (see fixed_step)
ACTIVATIONS: dict[str, Callable[[], nn.Module]] = {
    "tanh": nn.Tanh,
    "relu": nn.ReLU,
    "silu": nn.SiLU,
    "softplus": nn.Softplus,
}
_ACTIVATION_FNS: dict[str, Callable[[Tensor], Tensor]] = {
    "tanh": torch.tanh,
    "relu": torch.relu,
    "silu": nnf.silu,
    "softplus": nnf.softplus,
}
# Methods whose step is fixed: "step_size" applies, tolerances do not.
FIXED_STEP_METHODS = (
    "euler",
    "midpoint",
    "heun2",
    "heun3",
    "rk4",
    "explicit_adams",
    "implicit_adams",
    "fixed_adams",
)
#: every ``torchdiffeq.odeint`` method (its documented list; a test runs each one)
METHODS = ("dopri8", "dopri5", "bosh3", "fehlberg2", "adaptive_heun", *FIXED_STEP_METHODS)


def fixed_step(
    func: Callable[[Tensor, Tensor], Tensor], method: str, y0: Tensor, t0: Tensor, t1: Tensor
) -> Tensor:
    """One step y(t1) from y(t0) = y0 of dy/dt = func(t, y): ``euler`` or ``rk4``.

    The arithmetic of torchdiffeq's fixed-grid solvers over one grid interval [t0, t1],
    operation for operation (its ``rk4`` is Kutta's 3/8 rule, ``rk4_alt_step_func``), so the
    result equals ``odeint(func, y0, [t0, t1], method=method)[-1]``; t0, t1 are 0-d tensors of
    y0's dtype.
    """
    dt = t1 - t0
    k1 = func(t0, y0)
    if method == "euler":
        return y0 + dt * k1
    if method != "rk4":
        raise ValueError(f"method: expected one of {DIRECT_METHODS}, got {method!r}")
    third = 1.0 / 3.0
    k2 = func(t0 + dt * third, y0 + dt * k1 * third)
    k3 = func(t0 + dt * (2.0 / 3.0), y0 + dt * (k2 - k1 * third))
    k4 = func(t1, y0 + dt * (k1 - k2 + k3))
    return y0 + (k1 + 3 * (k2 + k3) + k4) * dt * 0.125


def normalised_innovation(y: Tensor, S: Tensor) -> Tensor:
    """L_S⁻¹ y (..., m) for the innovation y (..., m) and its covariance S = L_S L_Sᵀ (..., m, m).

    Whitened: N(0, I) when the filter is consistent; its squared norm is the NIS yᵀ S⁻¹ y.
    """
    L = torch.linalg.cholesky(S)
    return torch.linalg.solve_triangular(L, y.unsqueeze(-1), upper=False).squeeze(-1)


def _positive_float(name: str, v: object, allow_zero: bool = False) -> float:
    ok = (
        isinstance(v, (int, float))
        and not isinstance(v, bool)
        and (v >= 0 if allow_zero else v > 0)
    )
    if not ok:
        raise ValueError(
            f"{name}: expected a {'non-negative' if allow_zero else 'positive'} number, got {v!r}"
        )
    return float(v)


@dataclass(frozen=True)
class ODEConfig:
    """The settings of the Neural ODE, declared once for :class:`CovarianceODE` and
    :class:`kalmanbc.policies.DKFPolicy` (which names ``hidden``, ``depth`` and ``activation``
    ``ode_hidden``, ``ode_depth`` and ``ode_activation``). Bad values are a ValueError."""

    mode: str = field(
        default="autonomous", metadata={"help": f"how θ evolves, one of {MODES} (module doc)"}
    )
    diagonal: bool = field(
        default=False, metadata={"help": "diagonal Q and R (θ has n + m entries)"}
    )
    hidden: int = field(default=32, metadata={"help": "width of f_φ's hidden layers"})
    depth: int = field(default=1, metadata={"help": "hidden layers of f_φ (>= 1)"})
    activation: str = field(
        default="tanh", metadata={"help": f"f_φ's activation, one of {tuple(ACTIVATIONS)}"}
    )
    time_input: bool = field(
        default=False, metadata={"help": "feed t (seconds since the first real step) to f_φ"}
    )
    method: str = field(default="rk4", metadata={"help": "the torchdiffeq.odeint method"})
    step_size: float | None = field(
        default=None, metadata={"help": "a fixed step smaller than dt (fixed-step methods)"}
    )
    rtol: float = field(default=1e-5, metadata={"help": "relative tolerance (adaptive methods)"})
    atol: float = field(default=1e-7, metadata={"help": "absolute tolerance (adaptive methods)"})
    min_eigenvalue: float = field(
        default=1e-4, metadata={"help": "ε, the floor on every eigenvalue of Q and R"}
    )
    q_init: float = field(default=0.01, metadata={"help": "Q(0) = q_init·I at initialisation"})
    r_init: float = field(default=0.1, metadata={"help": "R(0) = r_init·I at initialisation"})
    relaxation: float = field(
        default=0.0, metadata={"help": "κ >= 0, the rate (1/s) pulling θ back to θ₀"}
    )
    zero_init: bool = field(
        default=True, metadata={"help": "zero f_φ's last layer: Q, R constant until trained"}
    )

    def __post_init__(self) -> None:
        check_choice("mode", self.mode, MODES)
        check_choice("activation", self.activation, tuple(ACTIVATIONS))
        check_positive_int("hidden", self.hidden)
        check_positive_int("depth", self.depth)
        if self.method not in METHODS:
            raise ValueError(
                f"method: expected a torchdiffeq method {METHODS}, got {self.method!r}"
            )
        if self.step_size is not None:
            _positive_float("step_size", self.step_size)
            if self.method not in FIXED_STEP_METHODS:
                raise ValueError(
                    f"step_size: only for fixed-step methods {FIXED_STEP_METHODS}, "
                    f"got step_size={self.step_size!r} with method={self.method!r}"
                )
        _positive_float("rtol", self.rtol)
        _positive_float("atol", self.atol)
        _positive_float("min_eigenvalue", self.min_eigenvalue)
        _positive_float("relaxation", self.relaxation, allow_zero=True)
        for name in ("q_init", "r_init"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > self.min_eigenvalue):
                raise ValueError(
                    f"{name}: expected a number > min_eigenvalue={self.min_eigenvalue}, got {v!r}"
                )

    @classmethod
    def from_kwargs(cls, base: ODEConfig | None = None, **kwargs: Any) -> ODEConfig:
        """``base`` (default: the defaults) with the given fields replaced; an unknown name is a
        ValueError listing the known ones."""
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(kwargs) - set(known))
        if unknown:
            raise ValueError(f"ODE settings: unknown {unknown}; expected names from {known}")
        return replace(base or cls(), **kwargs)


class CovarianceODE(nn.Module):
    """Q(t) (n×n) and R(t) (m×m) from a Neural ODE on their Cholesky parameters.

    Args:
        n: state dimension (Q is n×n).
        m: observation dimension (R is m×m).
        config: the ODE's settings (:class:`ODEConfig`); keyword arguments named after its
            fields (``mode=...``, ``hidden=...``) replace single settings.
        seed: seed of the weight initialisation (the global RNG is not touched).
    """

    def __init__(
        self,
        n: int,
        m: int,
        config: ODEConfig | None = None,
        *,
        seed: int = 0,
        **settings: Any,
    ) -> None:
        super().__init__()
        self.n = check_positive_int("n", n)
        self.m = check_positive_int("m", m)
        cfg = ODEConfig.from_kwargs(config, **settings)
        self.config = cfg
        self.mode = cfg.mode
        self._activation = _ACTIVATION_FNS[cfg.activation]
        self.diagonal = bool(cfg.diagonal)
        self.time_input = bool(cfg.time_input)
        self.method = cfg.method
        self.fixed_step = True  # advance() steps euler/rk4 itself; False: always odeint
        self.step_size = None if cfg.step_size is None else float(cfg.step_size)
        self.rtol = float(cfg.rtol)
        self.atol = float(cfg.atol)
        self.min_eigenvalue = float(cfg.min_eigenvalue)
        self.relaxation = float(cfg.relaxation)
        hidden, depth, activation = cfg.hidden, cfg.depth, cfg.activation
        q_init, r_init, zero_init = cfg.q_init, cfg.r_init, cfg.zero_init
        self.p_q = num_params(self.n, self.diagonal)
        self.p_r = num_params(self.m, self.diagonal)
        self.p = self.p_q + self.p_r
        in_dim = (
            self.p + (self.m if self.mode == "innovation" else 0) + (1 if self.time_input else 0)
        )
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            layers: list[nn.Module] = []
            width = in_dim
            for _ in range(depth):
                layers += [
                    nn.Linear(width, hidden),
                    ACTIVATIONS[activation](),
                ]
                width = hidden
            layers.append(nn.Linear(width, self.p))
            self.net = nn.Sequential(*layers)
        self.theta0 = nn.Parameter(
            torch.cat(
                [
                    isotropic_params(self.n, float(q_init), self.diagonal, self.min_eigenvalue),
                    isotropic_params(self.m, float(r_init), self.diagonal, self.min_eigenvalue),
                ]
            )
        )
        if zero_init:
            self.zero_vector_field_()

    # ------------------------------------------------------------------ the vector field
    def zero_vector_field_(self) -> CovarianceODE:
        """Set f_φ ≡ 0 (zero last layer): Q(t), R(t) then stay at Q(0), R(0) exactly."""
        last = self.net[-1]
        assert isinstance(last, nn.Linear)
        with torch.no_grad():
            last.weight.zero_()
            last.bias.zero_()
        return self

    def vector_field(self, t: Tensor, theta: Tensor, c: Tensor | None = None) -> Tensor:
        """dθ/dt = f_φ(t, θ, c) - κ (θ - θ₀), shape (..., p); t broadcastable to θ's batch."""
        parts = [theta]
        if self.mode == "innovation":
            assert c is not None
            parts.append(c.expand(*theta.shape[:-1], self.m))
        if self.time_input:
            tt = torch.as_tensor(t, dtype=theta.dtype, device=theta.device)
            parts.append(tt.reshape(*tt.shape, 1).expand(*theta.shape[:-1], 1))
        h = parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)
        # The layers called functionally: this runs 4 times per solver step on tiny tensors, so
        # the nn.Module call overhead is a visible share of the DKF's training step.
        for layer in self.net:
            h = (
                nnf.linear(h, layer.weight, layer.bias)
                if isinstance(layer, nn.Linear)
                else (self._activation(h))
            )
        dtheta = h
        if self.relaxation:
            dtheta = dtheta - self.relaxation * (theta - self.theta0)
        return dtheta

    # ------------------------------------------------------------------ covariances
    def covariances(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """(Q (..., n, n), R (..., m, m)) from θ (..., p)."""
        if theta.shape[-1] != self.p:
            raise ValueError(f"theta: expected shape (..., {self.p}), got {tuple(theta.shape)}")
        Q = covariance(theta[..., : self.p_q], self.n, self.diagonal, self.min_eigenvalue)
        R = covariance(theta[..., self.p_q :], self.m, self.diagonal, self.min_eigenvalue)
        return Q, R

    def initial_covariances(self) -> tuple[Tensor, Tensor]:
        """(Q(0), R(0)) = covariances(θ₀)."""
        return self.covariances(self.theta0)

    # ------------------------------------------------------------------ integration
    def _direct(self) -> bool:
        """Whether fixed steps are taken here rather than by odeint (module docstring)."""
        return self.fixed_step and self.step_size is None and self.method in DIRECT_METHODS

    def _odeint(self, func: Callable[[Tensor, Tensor], Tensor], y0: Tensor, t: Tensor) -> Tensor:
        options = None if self.step_size is None else {"step_size": self.step_size}
        return odeint(
            func, y0, t, method=self.method, rtol=self.rtol, atol=self.atol, options=options
        )

    def trajectory(
        self, num_steps: int, dt: float, theta_start: Tensor | None = None, start_step: int = 0
    ) -> Tensor:
        """θ at t_k = (start_step + k)·dt for k = 0..num_steps-1, shape (num_steps, p).

        Autonomous mode only: one ``odeint`` call over the whole grid, from ``theta_start``
        (default θ₀) at t_0 = start_step·dt. Integrating [0, K] then [K, K'] gives the same
        values as [0, K'] (the grid points and the solver's steps are the same).
        """
        if self.mode != "autonomous":
            raise ValueError(f"trajectory: only for mode='autonomous', this model is {self.mode!r}")
        check_positive_int("num_steps", num_steps)
        dt = _positive_float("dt", dt)
        y0 = self.theta0 if theta_start is None else theta_start
        if y0.shape != (self.p,):
            raise ValueError(f"theta_start: expected shape ({self.p},), got {tuple(y0.shape)}")
        if num_steps == 1:
            return y0.unsqueeze(0)
        grid = (torch.arange(num_steps, dtype=y0.dtype, device=y0.device) + start_step) * dt
        if self._direct():
            # One graph of fixed steps over the grid, as odeint takes them.
            ys, y = [y0], y0
            for k in range(num_steps - 1):
                y = fixed_step(self.vector_field, self.method, y, grid[k], grid[k + 1])
                ys.append(y)
            return torch.stack(ys)
        return self._odeint(lambda t, y: self.vector_field(t, y), y0, grid)

    def advance(
        self, theta: Tensor, dt: float, c: Tensor | None = None, t: Tensor | float = 0.0
    ) -> Tensor:
        """θ(t + dt) from θ(t) (..., p), with c (..., m) held over the interval (innovation mode).

        ``t`` (scalar or (...)) is the start time of the interval; it matters only with
        ``time_input``. The ODE is integrated over s ∈ [0, dt] with f_φ evaluated at t + s.
        """
        dt = _positive_float("dt", dt)
        if theta.dim() < 1 or theta.shape[-1] != self.p:
            raise ValueError(f"theta: expected shape (..., {self.p}), got {tuple(theta.shape)}")
        if self.mode == "innovation":
            if c is None or c.shape[-1] != self.m:
                got = None if c is None else tuple(c.shape)
                raise ValueError(f"c: expected shape (..., {self.m}) in innovation mode, got {got}")
        elif c is not None:
            raise ValueError("c: expected None in autonomous mode (the vector field has no input)")
        t0 = torch.as_tensor(t, dtype=theta.dtype, device=theta.device)
        grid = torch.tensor([0.0, dt], dtype=theta.dtype, device=theta.device)
        field = lambda s, y: self.vector_field(t0 + s, y, c)  # noqa: E731
        if self._direct():
            return fixed_step(field, self.method, theta, grid[0], grid[1])
        return self._odeint(field, theta, grid)[-1]
