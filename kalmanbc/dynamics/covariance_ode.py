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
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as nnf
from torch import Tensor, nn
from torchdiffeq import odeint
from torchdiffeq._impl.odeint import SOLVERS

from kalmanbc.core.checks import check_positive_int
from kalmanbc.dynamics.cholesky import covariance, isotropic_params, num_params

MODES = ("autonomous", "innovation")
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


class CovarianceODE(nn.Module):
    """Q(t) (n×n) and R(t) (m×m) from a Neural ODE on their Cholesky parameters.

    Args:
        n: state dimension (Q is n×n).
        m: observation dimension (R is m×m).
        mode: ``"autonomous"`` or ``"innovation"`` (module docstring).
        diagonal: diagonal-only Q and R (θ has n + m entries instead of n(n+1)/2 + m(m+1)/2).
        hidden: width of f_φ's hidden layers.
        depth: number of hidden layers of f_φ (≥ 1; the thesis used up to 3 for Acrobot).
        activation: ``tanh`` (default, bounded), ``relu``, ``silu`` or ``softplus``.
        time_input: feed t (seconds since the first real step) to f_φ.
        method, step_size, rtol, atol: ``torchdiffeq.odeint`` solver settings.
        min_eigenvalue: ε, the floor on every eigenvalue of Q and R.
        q_init, r_init: Q(0) = q_init·I and R(0) = r_init·I at initialisation.
        relaxation: κ ≥ 0, rate (1/s) pulling θ back to θ₀.
        zero_init: zero f_φ's last layer (Q, R constant until trained).
        seed: seed of the weight initialisation (the global RNG is not touched).
    """

    def __init__(
        self,
        n: int,
        m: int,
        *,
        mode: str = "autonomous",
        diagonal: bool = False,
        hidden: int = 32,
        depth: int = 1,
        activation: str = "tanh",
        time_input: bool = False,
        method: str = "rk4",
        step_size: float | None = None,
        rtol: float = 1e-5,
        atol: float = 1e-7,
        min_eigenvalue: float = 1e-4,
        q_init: float = 0.01,
        r_init: float = 0.1,
        relaxation: float = 0.0,
        zero_init: bool = True,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.n = check_positive_int("n", n)
        self.m = check_positive_int("m", m)
        if mode not in MODES:
            raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
        if activation not in ACTIVATIONS:
            raise ValueError(
                f"activation: expected one of {tuple(ACTIVATIONS)}, got {activation!r}"
            )
        if method not in SOLVERS:
            raise ValueError(
                f"method: expected a torchdiffeq method {tuple(SOLVERS)}, got {method!r}"
            )
        if step_size is not None:
            _positive_float("step_size", step_size)
            if method not in FIXED_STEP_METHODS:
                raise ValueError(
                    f"step_size: only for fixed-step methods {FIXED_STEP_METHODS}, "
                    f"got step_size={step_size!r} with method={method!r}"
                )
        self.mode = mode
        self._activation = _ACTIVATION_FNS[activation]
        self.diagonal = bool(diagonal)
        self.time_input = bool(time_input)
        self.method = method
        self.step_size = None if step_size is None else float(step_size)
        self.rtol = _positive_float("rtol", rtol)
        self.atol = _positive_float("atol", atol)
        self.min_eigenvalue = _positive_float("min_eigenvalue", min_eigenvalue)
        self.relaxation = _positive_float("relaxation", relaxation, allow_zero=True)
        for name, v in (("q_init", q_init), ("r_init", r_init)):
            if not (isinstance(v, (int, float)) and v > self.min_eigenvalue):
                raise ValueError(
                    f"{name}: expected a number > min_eigenvalue={self.min_eigenvalue}, got {v!r}"
                )
        self.p_q = num_params(self.n, self.diagonal)
        self.p_r = num_params(self.m, self.diagonal)
        self.p = self.p_q + self.p_r
        in_dim = self.p + (self.m if mode == "innovation" else 0) + (1 if self.time_input else 0)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            layers: list[nn.Module] = []
            width = in_dim
            for _ in range(check_positive_int("depth", depth)):
                layers += [
                    nn.Linear(width, check_positive_int("hidden", hidden)),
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
        out = self._odeint(lambda s, y: self.vector_field(t0 + s, y, c), theta, grid)
        return out[-1]
