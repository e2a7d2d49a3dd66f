"""The Deep Kalman Filter policy: a learned linear-Gaussian latent model, filtered exactly.

Model, latent state x ∈ Rⁿ (n = ``latent_dim``, the thesis's "hidden nodes"), observation
z = o ∈ R^d::

    x_k = F x_{k-1} + B u_k + w_k,   w_k ~ N(0, Q(t_k))      u_k = one-hot(a_{k-1}) (``control``)
    z_k = H x_k + v_k,               v_k ~ N(0, R(t_k))
    (x_0, P_0) the prior before the first real step;  t_k = k·dt, k = 0, 1, … over real steps

F (initialised near the identity, stable), H, B, x_0 and P_0 (Cholesky-parameterised, SPD) are
learned; Q(t) and R(t) come from the Neural ODE :class:`kalmanbc.dynamics.CovarianceODE`
(autonomous, or driven by the previous step's normalised innovation). A window of L observations
is filtered by the torch Kalman filter :mod:`kalmanbc.filters.torchkf` (predict, then update, at
every real step), and the last filtered state goes through a linear head (or, with
``head_hidden``, a one-hidden-layer MLP; with ``head_residual`` as well, the sum of the two)::

    logits = W [x_L | log diag P_L | F x_L | z_L] + b        (the parts named in ``head_inputs``)

where z_L is the window's last (current) observation: with ``"obs"`` the head sees the current
measurement beside the filter's estimate of what it does not show.

Padding. A padded step (mask False, at the front of a window) is neither predicted nor updated
and does not advance ODE time: the filter starts from (x_0, P_0) at the window's first real step.
So streaming (:meth:`DKFPolicy.step`) over the first k ≤ L steps of an episode gives the logits
of :meth:`DKFPolicy.forward` on the left-padded window. Internally each window is shifted so that
its real steps come first; real step j then has ODE time j·dt in every row, so in the autonomous
mode Q(t_j), R(t_j) are shared by the whole batch and the filter's covariance recursion runs once
per step for the batch (only the means are batched).

Zeroed vector field (``zero_init=True``, the default, or ``policy.ode.zero_vector_field_()``):
Q(t) ≡ Q(0), R(t) ≡ R(0) and the DKF is exactly the classical Kalman filter with (F, H, Q(0),
R(0), x_0, P_0); :func:`kalmanbc.policies.dkf_regression_check` checks this against
the numpy reference filter and filterpy.

Non-linear dynamics (``dynamics="mlp"`` or ``"ode"``, :mod:`kalmanbc.policies.dkf_nonlinear`): the
transition mean gains a learned drift, x⁻_k = F x_{k-1} + B u_k + Δ_θ(x_{k-1}, u_k) with
Δ_θ = dt · g_θ (one Euler step) or the Neural ODE dy/ds = g_θ(y, u) integrated over the step,
propagated by the
torch EKF or UKF (``filter``) of :mod:`kalmanbc.filters.torchkf.nonlinear`, with the same Q(t),
R(t), padding and streaming; P then depends on the means, so it is per window and per stream
(no shared covariance pass). g_θ's last layer starts at zero, and with it zeroed the model is
the linear DKF above.

The thesis's Algorithm 9 is a sketch (it adds ODE outputs to the weights, not a Kalman filter);
this module implements the filter it describes in words.

This module holds the policy class and the linear DKF's window, sequence and streaming passes;
beside it, private modules hold the pieces it delegates to: the heads
(:mod:`kalmanbc.policies.dkf_heads`), the autonomous mode's cached Q/R and covariance grids
(:mod:`kalmanbc.policies.dkf_grids`), the ODE modes (:mod:`kalmanbc.policies.dkf_modes`) and the
non-linear variant's transition, checks, window pass and streaming step
(:mod:`kalmanbc.policies.dkf_nonlinear`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, fields
from typing import Any, NamedTuple

import torch
import torch.nn.functional as nnf
from torch import Tensor, nn

from kalmanbc.core.checks import check_number, check_positive_int
from kalmanbc.core.windows import shift_real_steps_first
from kalmanbc.dynamics import CovarianceODE, ODEConfig
from kalmanbc.dynamics.cholesky import covariance, isotropic_params
from kalmanbc.filters import torchkf
from kalmanbc.policies import dkf_grids, dkf_nonlinear
from kalmanbc.policies.base import Policy
from kalmanbc.policies.dkf_heads import HEAD_INPUTS, check_head, make_head
from kalmanbc.policies.dkf_modes import ODE_MODES
from kalmanbc.policies.dkf_nonlinear import transition as _transition

__all__ = ["HEAD_INPUTS", "DKFPolicy", "DKFWindow", "FilteredWindow"]
#: the policy's names of the ODEConfig fields whose bare names would be ambiguous in a policy
_ODE_PREFIXED = {"hidden": "ode_hidden", "depth": "ode_depth", "activation": "ode_activation"}


def _ode_arg(name: str) -> str:
    """The DKFPolicy argument of the ODEConfig field ``name``."""
    return _ODE_PREFIXED.get(name, name)


#: DKFPolicy argument -> ODEConfig field
_ODE_FIELD = {_ode_arg(f.name): f.name for f in fields(ODEConfig)}


class FilteredWindow(NamedTuple):
    """Result of :meth:`DKFPolicy.filter_window`, aligned with the window (B, L).

    At padded steps the state is the prior (x_0, P_0) (untouched) and the log-likelihood is 0.
    """

    x: Tensor  # (B, L, n) filtered means
    P: Tensor  # (B, L, n, n) filtered covariances
    log_likelihoods: Tensor  # (B, L) log N(y_k; 0, S_k)
    x_last: Tensor  # (B, n) filtered mean at the last step
    P_last: Tensor  # (B, n, n) filtered covariance at the last step


class _Run(NamedTuple):
    # Filter outputs in shifted order: index j is the j-th real step of each row.
    x: Tensor  # (B, T, n)
    P: Tensor  # (B, T, n, n), possibly an expanded view
    log_likelihoods: Tensor  # (B, T)
    lengths: Tensor  # (B,) number of real steps


class DKFPolicy(Policy):
    """Deep Kalman Filter policy (module docstring).

    Args:
        obs_dim: d (= m, the observation dimension of the filter). n_actions: A.
        dt: the environment's time step in seconds (dataset ``metadata["dt"]``: 0.02 CartPole,
            0.2 Acrobot). Required.
        latent_dim: n. window: the training context L (for deployment's sliding window).
        ode: the :class:`~kalmanbc.dynamics.ODEConfig` of the
            :class:`~kalmanbc.dynamics.CovarianceODE` (default: its defaults). Its mode's object
            (:mod:`kalmanbc.policies.dkf_modes`) is ``policy.ode_mode``.
        **ode_fields: ODEConfig's fields by their flat names, applied over ``ode``: mode,
            diagonal, ode_hidden, ode_depth, ode_activation, time_input, method, step_size,
            rtol, atol, min_eigenvalue, q_init, r_init, relaxation, zero_init (``ode_*`` are
            its ``hidden``, ``depth`` and ``activation``). The policy's ``config`` (and so its
            file) stores these flat names, and ``--policy-arg ode_hidden=32`` gives one.
        p0_init: P_0 = p0_init·I at initialisation.
        control: use u_k = one-hot(previous action) with a learned B (zero-initialised).
        head_inputs: which of ``("mean", "logvar", "prediction", "obs")`` feed the head (x_L,
            log diag P_L, F x_L, z_L).
        head_hidden: 0 for the linear head W [...] + b; h > 0 for one hidden layer of h ReLU
            units, W₂ ReLU(W₁ [...] + b₁) + b₂ (a non-linear policy of the filtered state).
        head_residual: with ``head_hidden`` h > 0, the sum of the two heads,
            W [...] + b + W₂ ReLU(W₁ [...] + b₁) + b₂, with W₂ and b₂ zero at initialisation:
            training starts from the linear head (a linear feedback of the filtered state) and
            the hidden layer learns a correction to it.
        f_init_scale: s in F = (1 - s) I + s G / √n, G ~ N(0, 1)ⁿˣⁿ, at initialisation.
        nll_weight: λ ≥ 0. Training on whole episodes adds λ · (−log N(z_k; H x⁻_k, S_k)) / m
            at every step to the behavioural-cloning loss: the filter's own negative
            log-likelihood of the observations, which ties the latent to the observed dynamics
            (system identification) instead of leaving it any linear recurrent feature.
        memory_weight: μ ≥ 0. Training on windows adds μ ‖A^L‖_F² to the loss, where
            A = (I − K H) F is the mean recursion's closed-loop matrix at the window's last step
            (K its gain) and L the window: the part of what the filter knew L steps ago that
            survives a window. A window policy never sees older information, so this costs it
            nothing it could use, and it makes the streamed filter (which starts at the
            episode's start) forget as fast as a window does, so the two deployments agree.
        dynamics: ``"linear"`` (x⁻ = F x + B u, filtered exactly), ``"mlp"``
            (x⁻ = F x + B u + dt · g_θ(x, u), g_θ a one-hidden-layer tanh MLP whose last layer
            starts at zero: :mod:`kalmanbc.policies.dkf_nonlinear`) or ``"ode"`` (x⁻ = F x + B u
            + φ_dt(x) − x, φ the flow of the Neural ODE dy/ds = g_θ(y, u) over the step), with
            mode='autonomous'.
        filter: with non-linear dynamics, ``"ekf"`` or ``"ukf"``: the torch extended or
            unscented Kalman filter of :mod:`kalmanbc.filters.torchkf.nonlinear` that
            propagates it.
        dynamics_hidden: the hidden width of g_θ (non-linear dynamics).
        dynamics_solver: ``dynamics="ode"``: torchdiffeq's fixed-grid solver, ``"euler"``,
            ``"midpoint"`` or ``"rk4"`` (the default).
        dynamics_steps: ``dynamics="ode"``: the solver's equal steps over one time step dt.
        seed: seed of the initialisation.
        action_space: a Box (continuous actions): the head gives the 2k parameters of the
            squashed Gaussian (:mod:`kalmanbc.policies.gaussian`), from the same inputs as
            the logits (``"logvar"`` brings the filter's covariance to the action's spread).
    """

    kind = "dkf"

    def __init__(
        self,
        obs_dim: int,
        n_actions: int,
        *,
        dt: float | None = None,
        latent_dim: int = 16,
        window: int = 16,
        p0_init: float = 1.0,
        control: bool = False,
        head_inputs: Sequence[str] = ("mean",),
        head_hidden: int = 0,
        head_residual: bool = False,
        f_init_scale: float = 0.01,
        nll_weight: float = 0.0,
        memory_weight: float = 0.0,
        dynamics: str = "linear",
        filter: str = "ekf",
        dynamics_hidden: int = 32,
        dynamics_solver: str = "rk4",
        dynamics_steps: int = 1,
        seed: int = 0,
        ode: ODEConfig | None = None,
        action_space: dict[str, Any] | None = None,
        **ode_fields: Any,
    ) -> None:
        finite = isinstance(dt, (int, float)) and not isinstance(dt, bool) and math.isfinite(dt)
        if not finite or dt <= 0:  # inf or NaN would surface later as a bad innovation covariance
            raise ValueError(
                "dt: expected the environment's time step in seconds (finite, > 0; the "
                f"dataset's metadata['dt'], 0.02 for CartPole), got {dt!r}"
            )
        head_inputs = check_head(head_inputs, head_hidden, head_residual)
        check_number("f_init_scale", f_init_scale, strict=False)
        dkf_nonlinear.check_dynamics(
            dynamics, filter, dynamics_hidden, dynamics_solver, dynamics_steps
        )
        unknown = sorted(set(ode_fields) - set(_ODE_FIELD))
        if unknown:
            raise TypeError(f"DKFPolicy() got unexpected keyword arguments {unknown}")
        if ode is not None and not isinstance(ode, ODEConfig):
            raise TypeError(f"ode: expected an ODEConfig, got {type(ode).__name__}")
        ode_cfg = ODEConfig.from_kwargs(ode, **{_ODE_FIELD[k]: v for k, v in ode_fields.items()})
        min_eigenvalue = ode_cfg.min_eigenvalue
        ode_mode = ODE_MODES[ode_cfg.mode]
        # Both terms read the covariance pass that only the autonomous mode shares.
        for name, weight in (("nll_weight", nll_weight), ("memory_weight", memory_weight)):
            check_number(name, weight, strict=False)
            if weight > 0 and not ode_mode.shared_covariances:
                raise ValueError(f"{name}: needs mode='autonomous', got mode={ode_cfg.mode!r}")
        if action_space is not None and control:
            raise ValueError(
                "control: the control input u_k = one-hot(a_{k-1}) needs discrete actions; "
                "a Box action space takes control=False"
            )
        dkf_nonlinear.check_dynamics_with(dynamics, ode_mode, ode_cfg.mode, memory_weight)
        super().__init__(
            obs_dim,
            n_actions,
            action_space=action_space,
            dt=float(dt),
            latent_dim=latent_dim,
            window=window,
            p0_init=p0_init,
            control=control,
            head_inputs=head_inputs,
            head_hidden=head_hidden,
            head_residual=head_residual,
            f_init_scale=f_init_scale,
            nll_weight=float(nll_weight),
            memory_weight=float(memory_weight),
            dynamics=dynamics,
            filter=filter,
            dynamics_hidden=dynamics_hidden,
            dynamics_solver=dynamics_solver,
            dynamics_steps=dynamics_steps,
            seed=seed,
            **{_ode_arg(k): v for k, v in asdict(ode_cfg).items()},
        )
        n = self.n = check_positive_int("latent_dim", latent_dim)
        self.m = obs_dim
        self.dt = float(dt)
        self.window = check_positive_int("window", window)
        self.control = bool(control)
        self.uses_prev_action = self.control
        self.head_inputs = tuple(head_inputs)
        self.min_eigenvalue = float(min_eigenvalue)
        self.nll_weight = float(nll_weight)
        self.memory_weight = float(memory_weight)
        self.dynamics = dynamics
        self.filter = filter
        self._penalty: Tensor | None = None
        if not (isinstance(p0_init, (int, float)) and p0_init > min_eigenvalue):
            raise ValueError(
                f"p0_init: expected a number > min_eigenvalue={min_eigenvalue}, got {p0_init!r}"
            )
        # The ODE has its own seeded initialisation; derive its seed so that it differs from
        # ours but is fixed by ours.
        self.ode = CovarianceODE(n, obs_dim, ode_cfg, seed=seed + 1)
        #: the ODE mode's object (:mod:`kalmanbc.policies.dkf_modes`)
        self.ode_mode = ode_mode
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            # Eigenvalues in the disc of centre 1 - s, radius ≈ s: near the identity and
            # |λ| ≲ 1, so unobservable latent directions do not blow up P over long episodes.
            self.F = nn.Parameter(
                (1.0 - f_init_scale) * torch.eye(n) + f_init_scale * torch.randn(n, n) / n**0.5
            )
            self.H = nn.Parameter(torch.randn(obs_dim, n) / n**0.5)
            self.x0 = nn.Parameter(torch.zeros(n))
            self.p0_theta = nn.Parameter(
                isotropic_params(n, float(p0_init), False, self.min_eigenvalue)
            )
            self.B = nn.Parameter(torch.zeros(n, n_actions)) if self.control else None
            features = sum(obs_dim if h == "obs" else n for h in self.head_inputs)
            # n_actions logits, or the Gaussian's 2k (mean, log-std) for a Box action space.
            out = self.out_dim
            self.head: nn.Module = make_head(features, head_hidden, head_residual, out)
            # Drawn after every linear DKF parameter, so that a seed gives the non-linear DKF
            # the linear one's F, H, B, head and ODE.
            self.drift = dkf_nonlinear.make_drift(
                dynamics,
                n,
                n_actions if self.control else 0,
                dynamics_hidden,
                dynamics_solver,
                dynamics_steps,
            )
        self._grid_cache: dict[str, Any] | None = None
        self._gain_cache: dict[str, Any] | None = None

    @property
    def context_length(self) -> int:
        return self.window

    # ------------------------------------------------------------------ model pieces
    def P0(self) -> Tensor:
        """The prior covariance P_0 (n, n), SPD by construction."""
        return covariance(self.p0_theta, self.n, False, self.min_eigenvalue)

    def controls(self, prev_action: Tensor | None) -> Tensor | None:
        """u = one-hot(prev_action) (..., A) in the model's dtype; zeros where prev_action is -1."""
        if not self.control:
            return None
        assert prev_action is not None
        u = nnf.one_hot(prev_action.clamp(min=0), self.n_actions).to(self._dtype())
        return u * (prev_action >= 0).unsqueeze(-1).to(u.dtype)

    # The autonomous mode's cached grids (:mod:`kalmanbc.policies.dkf_grids`); methods, so that
    # the ODE modes and deployment reach them through the policy. The Q, R grid, the gain grid
    # and a window's covariance pass are public: benchmarks and validation scripts use them.
    def covariance_grid(self, T: int) -> tuple[Tensor, Tensor]:
        """(Q (≥T, n, n), R (≥T, m, m)) at t_j = j·dt: :func:`~.dkf_grids.covariance_grid`."""
        return dkf_grids.covariance_grid(self, T)

    def gain_grid(self, T: int) -> tuple[Tensor, Tensor]:
        """(P (≥T, n, n), K (≥T, n, m)) after real step j: :func:`~.dkf_grids.gain_grid`."""
        return dkf_grids.gain_grid(self, T)

    def window_covariances(self, T: int) -> torchkf.Covariances:
        """A window's covariance pass from the grid: :func:`~.dkf_grids.window_covariances`."""
        return dkf_grids.window_covariances(self, T)

    def _step_by_count(self, obs: Tensor, u: Tensor | None, k: Tensor) -> Tensor:
        """The mean step of streams at steps k (B,): :func:`~.dkf_grids.step_by_count`."""
        return dkf_grids.step_by_count(self, obs, u, k)

    def _state_covariance(self, state: dict[str, Tensor]) -> Tensor:
        """The filtered P (B, n, n) of a stream state: :func:`~.dkf_grids.state_covariance`."""
        return dkf_grids.state_covariance(self, state)

    def _on_grid(self, state: dict[str, Tensor]) -> bool:
        """Whether every stream's P is the grid's: :func:`~.dkf_grids.on_grid`."""
        return dkf_grids.on_grid(self, state)

    # ------------------------------------------------------------------ window filtering
    def _run(self, obs: Tensor, mask: Tensor, prev_action: Tensor | None) -> _Run:
        """Filter the real steps of each (checked) window, shifted to the front."""
        L = mask.shape[1]
        lengths = mask.sum(1)
        padded = not bool(mask.all())
        T = int(lengths.max()) if padded else L
        z = shift_real_steps_first(obs, lengths)[:, :T] if padded else obs
        u = self.controls(prev_action)
        if u is not None and padded:
            u = shift_real_steps_first(u, lengths)[:, :T]
        if self.drift is None:
            x, P, log_likelihoods = self.ode_mode.filter_window(self, z, u, T)
        else:  # P depends on the means: per window
            x, P, log_likelihoods = dkf_nonlinear.filter_window(self, z, u, lengths, padded)
        return _Run(x, P, log_likelihoods, lengths)

    def _window_memory(self, P_prior: Tensor, R: Tensor) -> Tensor:
        """‖A^L‖_F² with A = (I − K H) F, K = P⁻ Hᵀ S⁻¹ the filter's gain at P⁻
        (:func:`kalmanbc.filters.torchkf.gain`): the closed-loop memory of one window at the gain
        of step L (``memory_weight``)."""
        K = torchkf.gain(P_prior, self.H, R, validate=False).K
        A = (torch.eye(self.n, dtype=K.dtype, device=K.device) - K @ self.H) @ self.F
        return torch.linalg.matrix_power(A, self.window).square().sum()

    def training_penalty(self) -> Tensor | None:
        """The regulariser of the last training forward pass (``memory_weight`` μ ‖A^L‖_F²),
        handed over once to the training loop (:func:`kalmanbc.training.fit` adds it to the
        loss); None when there is none."""
        penalty, self._penalty = self._penalty, None
        return penalty

    def _head(self, x: Tensor, P: Tensor | None, z: Tensor) -> Tensor:
        parts = []
        for name in self.head_inputs:
            if name == "mean":
                parts.append(x)
            elif name == "logvar":
                assert P is not None
                # A covariance shared by the batch broadcasts against the batched means.
                parts.append(torch.log(torch.diagonal(P, dim1=-2, dim2=-1)).expand(x.shape))
            elif name == "prediction":  # one-step prediction F x (+ dt g_θ(x, 0))
                parts.append(x @ self.F.mT if self.drift is None else _transition(self, x, None))
            else:  # the current observation z_L
                parts.append(z.to(x.dtype))
        return self.head(parts[0] if len(parts) == 1 else torch.cat(parts, -1))

    def forward(self, obs: Tensor, mask: Tensor, prev_action: Tensor | None = None) -> Tensor:
        """Logits (B, A) from obs (B, L, d), mask (B, L), prev_action (B, L) (with ``control``)."""
        obs, mask, prev_action = self.check_window(obs, mask, prev_action)
        run = self._run(obs, mask, prev_action)
        rows = torch.arange(obs.shape[0], device=obs.device)
        last = run.lengths - 1
        P_last = None
        if "logvar" in self.head_inputs:
            # A covariance shared by the batch (autonomous mode) is an expanded view: gather
            # from its (T, n, n) base, so that the backward pass does not fill (B, T, n, n).
            P_last = run.P[0][last] if run.P.stride(0) == 0 else run.P[rows, last]
        return self._head(run.x[rows, last], P_last, obs[:, -1])  # the last step is real

    def filter_window(
        self, obs: Tensor, mask: Tensor, prev_action: Tensor | None = None
    ) -> FilteredWindow:
        """The filtered means, covariances and log-likelihoods at every step of the windows."""
        obs, mask, prev_action = self.check_window(obs, mask, prev_action)
        run = self._run(obs, mask, prev_action)
        B, L = mask.shape
        T = run.x.shape[1]
        pad = (L - run.lengths).view(B, 1)
        j = torch.arange(L, device=obs.device).view(1, L) - pad  # real-step index of position i
        real = j >= 0
        jj = j.clamp(0, T - 1)
        x = run.x.gather(1, jj.unsqueeze(-1).expand(B, L, self.n))
        P = torch.broadcast_to(run.P, (B, T, self.n, self.n)).gather(
            1, jj[..., None, None].expand(B, L, self.n, self.n)
        )
        x = torch.where(real.unsqueeze(-1), x, self.x0)
        P = torch.where(real[..., None, None], P, self.P0())
        ll = torch.where(real, run.log_likelihoods.gather(1, jj), x.new_zeros(()))
        return FilteredWindow(x, P, ll, x[:, -1], P[:, -1])

    def forward_sequence(
        self,
        obs: Tensor,
        prev_action: Tensor | None = None,
        state: dict[str, Tensor] | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Filter T steps of B episodes at once: ``(logits (B, T, A), state after step T)``.

        The same predict/update per step as :meth:`step`, from ``state`` (default: the prior
        (x_0, P_0) of B fresh episodes), as one call of the torch filter. In the autonomous mode,
        with every episode at the same step k₀ (always so when training on whole episodes),
        Q(t_k), R(t_k) for k = k₀..k₀+T-1 and the covariance recursion are shared by the batch,
        so only the means are batched. The ODE trajectory is integrated from t = 0 each call, so
        the gradient reaches the ODE through every step even when the filter state is detached
        between chunks. Otherwise (innovation-driven mode, or desynchronised episodes) this is
        :meth:`step` in a loop.
        """
        logits, new_state, _ = self.forward_sequence_aux(obs, prev_action, state)
        return logits, new_state

    def forward_sequence_aux(
        self,
        obs: Tensor,
        prev_action: Tensor | None = None,
        state: dict[str, Tensor] | None = None,
    ) -> tuple[Tensor, dict[str, Tensor], Tensor | None]:
        """:meth:`forward_sequence` and the identification term of training (B, T):
        ``nll_weight · (−log N(z_k; H x⁻_k, S_k)) / m``, the filter's own negative
        log-likelihood of each observation per dimension (None when ``nll_weight`` is 0)."""
        B, T = self._check_sequence(obs, prev_action)
        if state is None:
            x, P, k0 = self.x0.expand(B, self.n), self.P0(), 0
        elif self.drift is not None:  # P per stream: the streams need only share a step count
            k = state["steps"]
            if not bool((k == k[0]).all()):
                return (*super().forward_sequence(obs, prev_action, state), None)
            x, P, k0 = state["x"], state["P"], int(k[0])
        else:
            k = state["steps"]
            P_state = self._state_covariance(state)
            if not (P_state.stride(0) == 0 and bool((k == k[0]).all())):
                return (*super().forward_sequence(obs, prev_action, state), None)
            x, P, k0 = state["x"], P_state[0], int(k[0])
        if not self.ode_mode.shared_covariances:
            return (*super().forward_sequence(obs, prev_action, state), None)
        z = obs.to(self._dtype())
        res = self._filter_from(z, prev_action, x, P, k0)
        P_all = res.P if "logvar" in self.head_inputs else None
        logits = self._head(res.x, P_all, z)
        P_seq = torch.broadcast_to(res.P, (B, T, self.n, self.n))
        new_state = {
            "x": res.x[:, -1],
            "P": P_seq[:, -1] if self.drift is not None else P_seq[0, -1].expand(B, self.n, self.n),
            "steps": torch.full((B,), k0 + T, dtype=torch.long, device=z.device),
        }
        aux = None
        if self.nll_weight > 0:
            aux = -self.nll_weight / self.m * res.log_likelihoods
        return logits, new_state, aux

    def filter_sequence(self, obs: Tensor, prev_action: Tensor | None = None) -> FilteredWindow:
        """The filtered means ``x (B, T, n)``, covariances ``P (B, T, n, n)`` (a broadcast view:
        shared by the batch in the autonomous mode) and log-likelihoods ``(B, T)`` of B whole
        episodes from their first step (the states :meth:`forward_sequence` acts on)."""
        B, T = self._check_sequence(obs, prev_action)
        if not self.ode_mode.shared_covariances:
            raise ValueError(
                f"filter_sequence: implemented for mode='autonomous', got {self.ode.mode!r}"
            )
        res = self._filter_from(obs.to(self._dtype()), prev_action, self.x0, self.P0(), 0)
        P = torch.broadcast_to(res.P, (B, T, self.n, self.n))
        return FilteredWindow(res.x, P, res.log_likelihoods, res.x[:, -1], P[:, -1])

    def _filter_from(
        self, z: Tensor, prev_action: Tensor | None, x: Tensor, P: Tensor, k0: int
    ) -> Any:
        """Autonomous mode: filter z (B, T, m) from (x, P) at in-episode step k0 (P shared by
        the batch with linear dynamics; per stream, (B, n, n), or shared with non-linear ones)."""
        T = z.shape[1]
        Q, R = self.covariance_grid(k0 + T)
        if self.drift is not None:
            u = self.controls(prev_action)
            return dkf_nonlinear.nonlinear_filter(self, z, u, Q[k0 : k0 + T], R[k0 : k0 + T], x, P)
        return torchkf.kalman_filter(
            z,
            self.F,
            self.H,
            Q[k0 : k0 + T],
            R[k0 : k0 + T],
            x,
            P,
            B=self.B,
            us=self.controls(prev_action),
            validate=False,
        )

    # ------------------------------------------------------------------ streaming
    def initial_state(self, batch_size: int) -> dict[str, Tensor]:
        with torch.no_grad():
            P0 = self.P0()
        # P starts as a broadcast view: while every episode is at the same step (no
        # reset_where), the covariance recursion is shared by the whole batch.
        state = {
            "x": self.x0.detach().expand(batch_size, self.n),
            "P": P0.expand(batch_size, self.n, self.n),
        }
        self.ode_mode.initial_state(self, state, batch_size)
        return state

    def reset(self, batch_size: int) -> None:
        super().reset(batch_size)
        self._grid_cache = None
        self._gain_cache = None

    def reset_where(self, done: Tensor) -> None:
        s = self._state
        if s is not None and self._on_grid(s):
            # Restarted streams are at step 0 of the grid and the others stay on it: keep the
            # step counts only, instead of writing a (B, n, n) P.
            s.pop("P", None)
        super().reset_where(done)

    def step(self, obs: Tensor, prev_action: Tensor | None = None) -> Tensor:
        """One filter step per episode from the kept (x, P, t[, θ, c]); O(1) per step."""
        obs = self.check_step(obs, prev_action)
        assert self._state is not None
        if self.drift is not None:
            return dkf_nonlinear.step(self, obs, self.controls(prev_action))
        return self.ode_mode.step(self, obs, self.controls(prev_action))

    @classmethod
    def hyperparameters(cls) -> dict[str, Any]:
        """The constructor's keyword arguments and their defaults, ODEConfig's fields by their
        flat names among them (``ode`` itself defaults to None: ODEConfig's defaults)."""
        return {
            **super().hyperparameters(),
            **{_ode_arg(f.name): f.default for f in fields(ODEConfig)},
        }


#: The former name of :class:`FilteredWindow`, kept as an alias for one release.
DKFWindow = FilteredWindow
