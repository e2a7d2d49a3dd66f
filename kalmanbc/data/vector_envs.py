"""CartPole and Acrobot stepped as numpy arrays: every environment of a batch in one operation.

:class:`NumpyVectorEnv` runs ``n_envs`` CartPole (v0, v1) or Acrobot-v1 environments with their
wrappers (mask, noise, physics, freeze: :mod:`kalmanbc.data.envs`) as ``(4, N)`` state arrays,
where gymnasium's ``SyncVectorEnv`` steps N Python environments through their wrapper stacks one
by one. It is BIT-IDENTICAL to that per-environment path, environment by environment: the same
per-slot generators (gymnasium's ``seeding.np_random(seed)`` at a seeded reset, the noise
wrapper's own generator), the same initial-state draws, the same floating-point operations in the
same order (numpy's elementwise ``cos``, ``sin``, ``+``, ``*`` give the same bits on an array as
on a scalar; the one exception, ``x ** 2`` of a numpy scalar, which is the C library's ``pow``
and not ``x * x``, is :func:`numpy.float_power` here), the same time limit (TimeLimit: truncated
once ``elapsed >= max_episode_steps``) and the same true state in ``info["state"]``. So the
committed episode seeds replay the same episodes and returns.

It keeps the protocol :func:`kalmanbc.core.rollout.rollout_loop` uses (autoreset DISABLED: a
finished slot must be reset with ``reset(seed=[...], options={"reset_mask": done})`` before it
steps again). :func:`make_rollout_env` chooses it where it applies (``vector_env="auto"``) and
gymnasium's ``SyncVectorEnv`` of :func:`kalmanbc.data.envs.make_vec_env` everywhere else: other
ids (LunarLander, a user's own environment), an id registered with other keyword arguments or
wrappers, make keyword arguments, or a physics parameter the array simulator does not have.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.acrobot import AcrobotEnv
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from gymnasium.utils import seeding

from kalmanbc.core.checks import check_choice, check_positive_int
from kalmanbc.data.envs import (
    GaussianObservationNoise,
    add_noise,
    apply_physics,
    make_env,
    make_vec_env,
    mask_entries,
    validate_wrappers,
)

#: ``vector_env`` of :func:`make_rollout_env` (and of ``run_episodes``, ``evaluate_online``):
#: the numpy arrays where they apply ("auto"), always ("numpy": an error where they do not) or
#: never ("gymnasium": the SyncVectorEnv of per-environment Python objects).
VECTOR_ENVS = ("auto", "numpy", "gymnasium")


def _square(x: np.ndarray) -> np.ndarray:
    """``x ** 2`` as gymnasium computes it on a numpy float64 SCALAR: the C library's
    ``pow(x, 2.0)``, which differs from ``x * x`` (what ``array ** 2`` computes) in the last bit
    for about one value in a thousand. ``float_power`` calls that ``pow`` elementwise."""
    return np.float_power(x, 2)


class CartPolePhysics:
    """``N`` CartPoles as a ``(4, N)`` float64 state: gymnasium's ``CartPoleEnv.step`` written on
    rows (the same expressions in the same order, so every slot gets the same bits).

    The constants are :class:`~gymnasium.envs.classic_control.cartpole.CartPoleEnv`'s defaults
    (physics wrappers change them through :func:`kalmanbc.data.envs.apply_physics`, which also
    recomputes ``total_mass`` and ``polemass_length``).
    """

    #: the numeric constants a physics wrapper may change here
    CONSTANTS = ("gravity", "masscart", "masspole", "length", "force_mag", "tau",
                 "theta_threshold_radians", "x_threshold")  # fmt: skip

    def __init__(self, n_envs: int) -> None:
        base = CartPoleEnv()
        for name in (*self.CONSTANTS, "total_mass", "polemass_length", "kinematics_integrator"):
            setattr(self, name, getattr(base, name))
        base.close()
        self.state = np.zeros((4, n_envs), dtype=np.float64)

    @property
    def unwrapped(self) -> CartPolePhysics:
        return self  # what apply_physics sets the constants on

    def reset_rows(self, rows: np.ndarray, rngs: Sequence[np.random.Generator]) -> None:
        """Draw the initial states of slots ``rows (k,)`` from their generators ``rngs (k,)``."""
        for i, rng in zip(rows, rngs, strict=True):
            self.state[:, i] = rng.uniform(low=-0.05, high=0.05, size=(4,))

    def step(
        self, actions: np.ndarray, rngs: Sequence[np.random.Generator]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Advance every slot by ``actions (N,)``: ``(reward (N,) float64, terminated (N,))``."""
        x, x_dot, theta, theta_dot = self.state
        force = np.where(actions == 1, self.force_mag, -self.force_mag)
        costheta = np.cos(theta)
        sintheta = np.sin(theta)
        temp = (force + self.polemass_length * np.square(theta_dot) * sintheta) / self.total_mass
        thetaacc = (self.gravity * sintheta - costheta * temp) / (
            self.length * (4.0 / 3.0 - self.masspole * np.square(costheta) / self.total_mass)
        )
        xacc = temp - self.polemass_length * thetaacc * costheta / self.total_mass
        if self.kinematics_integrator == "euler":
            x = x + self.tau * x_dot
            x_dot = x_dot + self.tau * xacc
            theta = theta + self.tau * theta_dot
            theta_dot = theta_dot + self.tau * thetaacc
        else:  # semi-implicit euler
            x_dot = x_dot + self.tau * xacc
            x = x + self.tau * x_dot
            theta_dot = theta_dot + self.tau * thetaacc
            theta = theta + self.tau * theta_dot
        self.state = np.stack((x, x_dot, theta, theta_dot))
        terminated = (
            (x < -self.x_threshold)
            | (x > self.x_threshold)
            | (theta < -self.theta_threshold_radians)
            | (theta > self.theta_threshold_radians)
        )
        # CartPole-v1 pays 1 for every step, the terminating one included.
        return np.ones(x.shape, dtype=np.float64), terminated

    def observe(self, rows: np.ndarray | None = None) -> np.ndarray:
        """The observations ``(N, 4)`` (or of ``rows``) float32: the state rounded."""
        s = self.state if rows is None else self.state[:, rows]
        return s.T.astype(np.float32)


class AcrobotPhysics:
    """``N`` Acrobots as a ``(4, N)`` float64 state: gymnasium's ``AcrobotEnv.step`` (one rk4
    step of ``dt`` on ``_dsdt``, the angles wrapped to [-π, π], the velocities bounded, the
    "book" dynamics or whatever ``book_or_nips`` says) written on rows.

    A freshly reset slot holds a float32 state, as gymnasium's does, so its first observation
    takes ``cos``/``sin`` in float32; after a step the state is float64.
    """

    #: the numeric constants a physics wrapper may change here
    CONSTANTS = ("dt", "LINK_LENGTH_1", "LINK_LENGTH_2", "LINK_MASS_1", "LINK_MASS_2",
                 "LINK_COM_POS_1", "LINK_COM_POS_2", "LINK_MOI", "MAX_VEL_1", "MAX_VEL_2",
                 "torque_noise_max")  # fmt: skip

    def __init__(self, n_envs: int) -> None:
        for name in (*self.CONSTANTS, "AVAIL_TORQUE", "book_or_nips"):
            setattr(self, name, getattr(AcrobotEnv, name))
        self.state = np.zeros((4, n_envs), dtype=np.float64)
        self._fresh = np.zeros(n_envs, dtype=bool)  # reset since the last step: float32 state

    @property
    def unwrapped(self) -> AcrobotPhysics:
        return self

    def reset_rows(self, rows: np.ndarray, rngs: Sequence[np.random.Generator]) -> None:
        """Draw the initial states of slots ``rows (k,)`` from their generators ``rngs (k,)``."""
        for i, rng in zip(rows, rngs, strict=True):
            self.state[:, i] = rng.uniform(low=-0.1, high=0.1, size=(4,)).astype(np.float32)
        self._fresh[rows] = True

    def _dsdt(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        """The time derivative ``(4, N)`` of states ``s (4, N)`` under torques ``a (N,)``:
        gymnasium's expressions, term for term (``**2`` of a state-dependent value is
        :func:`_square`, as on gymnasium's numpy scalars; of a constant, Python's, as there)."""
        m1 = self.LINK_MASS_1
        m2 = self.LINK_MASS_2
        l1 = self.LINK_LENGTH_1
        lc1 = self.LINK_COM_POS_1
        lc2 = self.LINK_COM_POS_2
        I1 = self.LINK_MOI
        I2 = self.LINK_MOI
        g = 9.8
        theta1, theta2, dtheta1, dtheta2 = s
        pi, cos, sin = np.pi, np.cos, np.sin
        d1 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * cos(theta2)) + I1 + I2
        d2 = m2 * (lc2**2 + l1 * lc2 * cos(theta2)) + I2
        phi2 = m2 * lc2 * g * cos(theta1 + theta2 - pi / 2.0)
        phi1 = (
            -m2 * l1 * lc2 * _square(dtheta2) * sin(theta2)
            - 2 * m2 * l1 * lc2 * dtheta2 * dtheta1 * sin(theta2)
            + (m1 * lc1 + m2 * l1) * g * cos(theta1 - pi / 2)
            + phi2
        )
        if self.book_or_nips == "nips":
            ddtheta2 = (a + d2 / d1 * phi1 - phi2) / (m2 * lc2**2 + I2 - _square(d2) / d1)
        else:
            ddtheta2 = (
                a + d2 / d1 * phi1 - m2 * l1 * lc2 * _square(dtheta1) * sin(theta2) - phi2
            ) / (m2 * lc2**2 + I2 - _square(d2) / d1)
        ddtheta1 = -(d2 * ddtheta2 + phi1) / d1
        return np.stack((dtheta1, dtheta2, ddtheta1, ddtheta2))

    def step(
        self, actions: np.ndarray, rngs: Sequence[np.random.Generator]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Advance every slot by ``actions (N,)``: ``(reward (N,) float64, terminated (N,))``;
        with ``torque_noise_max > 0`` each slot draws its torque noise from ``rngs[i]``."""
        torque = np.asarray(self.AVAIL_TORQUE, dtype=np.float64)[actions]
        if self.torque_noise_max > 0:
            m = self.torque_noise_max
            torque = torque + np.array([rng.uniform(-m, m) for rng in rngs])
        # gymnasium's rk4 over t = [0, dt]: its step is t[1] - t[0]. The torque, the fifth
        # component of gymnasium's augmented state, has derivative 0 and stays as it is.
        dt = self.dt - 0
        dt2 = dt / 2.0
        y0 = self.state
        k1 = self._dsdt(y0, torque)
        k2 = self._dsdt(y0 + dt2 * k1, torque)
        k3 = self._dsdt(y0 + dt2 * k2, torque)
        k4 = self._dsdt(y0 + dt * k3, torque)
        ns = y0 + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.state = np.stack(
            (
                _wrap(ns[0], -np.pi, np.pi),
                _wrap(ns[1], -np.pi, np.pi),
                np.minimum(np.maximum(ns[2], -self.MAX_VEL_1), self.MAX_VEL_1),
                np.minimum(np.maximum(ns[3], -self.MAX_VEL_2), self.MAX_VEL_2),
            )
        )
        self._fresh[:] = False
        s = self.state
        terminated = -np.cos(s[0]) - np.cos(s[1] + s[0]) > 1.0
        return np.where(terminated, 0.0, -1.0), terminated

    def observe(self, rows: np.ndarray | None = None) -> np.ndarray:
        """The observations ``(N, 6)`` (or of ``rows``) float32:
        ``[cos θ1, sin θ1, cos θ2, sin θ2, θ1', θ2']``."""
        rows = np.arange(self.state.shape[1]) if rows is None else np.asarray(rows)
        s = self.state[:, rows]
        obs = np.stack((np.cos(s[0]), np.sin(s[0]), np.cos(s[1]), np.sin(s[1]), s[2], s[3]), 1)
        out = obs.astype(np.float32)
        fresh = self._fresh[rows]
        if fresh.any():  # gymnasium's reset state is float32: its cos and sin are too
            s32 = s[:, fresh].astype(np.float32)
            out[fresh] = np.stack(
                (np.cos(s32[0]), np.sin(s32[0]), np.cos(s32[1]), np.sin(s32[1]), s32[2], s32[3]),
                1,
            )
        return out


def _wrap(x: np.ndarray, m: float, M: float) -> np.ndarray:
    """gymnasium's acrobot ``wrap`` elementwise: subtract ``M - m`` while above ``M``, then add
    it while below ``m`` (the same sequence of operations per entry as its scalar loops)."""
    diff = M - m
    while (over := x > M).any():
        x = np.where(over, x - diff, x)
    while (under := x < m).any():
        x = np.where(under, x + diff, x)
    return x


_PHYSICS: dict[str, type[CartPolePhysics] | type[AcrobotPhysics]] = {
    "gymnasium.envs.classic_control.cartpole:CartPoleEnv": CartPolePhysics,
    "gymnasium.envs.classic_control.acrobot:AcrobotEnv": AcrobotPhysics,
}


def numpy_unsupported(
    env_id: str, wrappers: Sequence[dict[str, Any]] | None = None, **make_kwargs: Any
) -> str | None:
    """Why :class:`NumpyVectorEnv` cannot run ``env_id`` + ``wrappers`` (one line), or None."""
    if make_kwargs:
        return f"make keyword arguments {sorted(make_kwargs)}"
    if not isinstance(env_id, str) or ":" in env_id:
        return f"env_id {env_id!r} is not a gymnasium id"
    spec = gym.registry.get(env_id)
    if spec is None or spec.entry_point not in _PHYSICS:
        return f"env_id {env_id!r} is neither CartPole nor Acrobot"
    if spec.kwargs or spec.additional_wrappers or spec.max_episode_steps is None:
        return f"env_id {env_id!r} is registered with arguments, wrappers or no time limit"
    physics = _PHYSICS[str(spec.entry_point)]
    for w in validate_wrappers(wrappers):
        other = set(w.get("params", {})) - set(physics.CONSTANTS)
        if other:
            return f"physics parameters {sorted(other)} are not simulated on arrays"
    return None


class NumpyVectorEnv:
    """``n_envs`` CartPole or Acrobot environments with ``wrappers``, stepped as arrays.

    The interface :func:`kalmanbc.core.rollout.rollout_loop` uses, as gymnasium's vector
    environments with autoreset DISABLED: ``num_envs``; ``reset(seed=..., options=None |
    {"reset_mask": (N,) bool}) -> (obs (N, d) float32, {"state": (N, d) float32})``;
    ``step(actions (N,)) -> (obs (N, d), reward (N,) float64, terminated (N,), truncated (N,),
    {"state": (N, d)})``; ``close()``. ``single_observation_space`` and
    ``single_action_space`` are those of :func:`kalmanbc.data.envs.make_env`'s environment.
    """

    def __init__(
        self, env_id: str, wrappers: Sequence[dict[str, Any]] | None = None, n_envs: int = 8
    ) -> None:
        n_envs = check_positive_int("n_envs", n_envs)
        why = numpy_unsupported(env_id, wrappers)
        if why is not None:
            raise ValueError(f"env_id: the numpy vector env cannot run this: {why}")
        # One per-environment env validates the spec as make_env does (obs_dim, physics names)
        # and gives the wrapped spaces and the time limit.
        probe = make_env(env_id, wrappers)
        try:
            self.single_observation_space = probe.observation_space
            self.single_action_space = probe.action_space
            assert probe.spec is not None and probe.spec.max_episode_steps is not None
            self.max_episode_steps = int(probe.spec.max_episode_steps)
        finally:
            probe.close()
        self.env_id = env_id
        self.num_envs = n_envs
        self.spec = validate_wrappers(wrappers)
        spec = gym.registry[env_id]
        self.physics = _PHYSICS[str(spec.entry_point)](n_envs)
        for w in self.spec:
            if w["kind"] == "physics":
                apply_physics(self.physics, w["params"])  # type: ignore[arg-type]
        d = self.single_observation_space.shape[0]
        self._stages = [_Stage(w, n_envs, d) for w in self.spec if w["kind"] != "physics"]
        self._rngs: list[np.random.Generator | None] = [None] * n_envs  # Env.np_random
        self._elapsed = np.zeros(n_envs, dtype=np.int64)  # TimeLimit's count
        self._done = np.ones(n_envs, dtype=bool)  # must be reset before stepping
        self._obs = np.zeros((n_envs, d), dtype=np.float32)
        self._state = np.zeros((n_envs, d), dtype=np.float32)

    def _rng(self, i: int) -> np.random.Generator:
        rng = self._rngs[i]
        if rng is None:  # an unseeded first reset: gymnasium seeds from fresh entropy
            rng = self._rngs[i] = seeding.np_random(None)[0]
        return rng

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every slot, or the slots of ``options["reset_mask"]``; ``seed`` as gymnasium's
        vector envs take it (None, an int ``s`` for ``s, s+1, ...``, or one per slot)."""
        N = self.num_envs
        if seed is None or isinstance(seed, (int, np.integer)):
            seeds = [None if seed is None else int(seed) + i for i in range(N)]
        else:
            seeds = list(seed)
            if len(seeds) != N:
                raise ValueError(f"seed: expected {N} seeds, one per environment, got {len(seeds)}")
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if options:
            raise ValueError(f"options: only 'reset_mask' is supported, got {sorted(options)}")
        if mask is None:
            mask = np.ones(N, dtype=bool)
        elif (
            not isinstance(mask, np.ndarray)
            or mask.shape != (N,)
            or mask.dtype != np.bool_
            or not mask.any()
        ):
            raise ValueError(
                f"options: 'reset_mask' must be a ({N},) bool array with a True, got {mask!r}"
            )
        rows = np.flatnonzero(mask)
        row_seeds = [seeds[i] for i in rows]
        for i, s in zip(rows, row_seeds, strict=True):
            if s is not None:
                self._rngs[i] = seeding.np_random(int(s))[0]
        self.physics.reset_rows(rows, [self._rng(i) for i in rows])
        self._elapsed[rows] = 0
        self._done[rows] = False
        obs = self.physics.observe(rows)
        self._state[rows] = obs
        for stage in self._stages:
            obs = stage.reset(obs, rows, row_seeds)
        self._obs[rows] = obs
        return self._obs.copy(), {"state": self._state.copy()}

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every slot; a slot that finished its episode must be reset first."""
        N, A = self.num_envs, int(self.single_action_space.n)
        a = np.asarray(actions)
        if (
            a.shape != (N,)
            or not np.issubdtype(a.dtype, np.integer)
            or (N and (a.min() < 0 or a.max() >= A))
        ):
            raise ValueError(f"actions: expected ({N},) ints in [0, {A}), got {actions!r}")
        if self._done.any():
            raise ValueError(
                f"actions: slots {np.flatnonzero(self._done).tolist()} finished their "
                "episodes; reset them (options={'reset_mask': ...}) before stepping"
            )
        rngs = [self._rng(i) for i in range(N)]
        reward, terminated = self.physics.step(a.astype(np.int64), rngs)
        self._elapsed += 1
        truncated = self._elapsed >= self.max_episode_steps
        obs = self.physics.observe()
        self._state = obs.copy()
        for stage in self._stages:
            obs = stage.step(obs)
        self._obs = obs
        self._done = terminated | truncated
        return obs.copy(), reward, terminated, truncated, {"state": self._state.copy()}

    def close(self) -> None:
        """Nothing to release (for the vector-env protocol)."""


class _Stage:
    """One observation wrapper of the spec (mask, noise or freeze) on a batch ``(N, d)``, with
    the per-slot memory its per-environment class keeps (the noise generator, the held
    values), applied in the spec's order as the wrapper stack applies them."""

    def __init__(self, w: dict[str, Any], n_envs: int, d: int) -> None:
        self.kind = w["kind"]
        if self.kind in ("mask", "freeze"):
            self.indices = np.asarray(w["indices"], dtype=np.int64)
            self.held = np.zeros((n_envs, len(self.indices)), dtype=np.float32)
        else:  # noise: GaussianObservationNoise's generators, one per slot
            self.std = np.broadcast_to(np.asarray(w["std"], dtype=np.float64), (d,)).copy()
            self.rngs = [GaussianObservationNoise.generator(0) for _ in range(n_envs)]

    def _noise(self, obs: np.ndarray, rows: Sequence[int]) -> np.ndarray:
        draws = [GaussianObservationNoise.draw(self.rngs[i], self.std) for i in rows]
        return add_noise(obs, np.stack(draws))

    def reset(self, obs: np.ndarray, rows: np.ndarray, seeds: Sequence[int | None]) -> np.ndarray:
        """The reset observations ``(k, d)`` of slots ``rows (k,)`` seeded with ``seeds``."""
        if self.kind == "mask":
            return mask_entries(obs, self.indices)
        if self.kind == "freeze":
            self.held[rows] = obs[:, self.indices]
            return obs
        for i, s in zip(rows, seeds, strict=True):
            if s is not None:
                self.rngs[i] = GaussianObservationNoise.generator(s)
        return self._noise(obs, rows)

    def step(self, obs: np.ndarray) -> np.ndarray:
        """The step observations ``(N, d)`` of every slot."""
        if self.kind == "mask":
            return mask_entries(obs, self.indices)
        if self.kind == "freeze":
            out = np.array(obs, copy=True)
            out[:, self.indices] = self.held
            return out
        return self._noise(obs, range(len(self.rngs)))


def make_rollout_env(
    env_id: str,
    wrappers: Sequence[dict[str, Any]] | None = None,
    n_envs: int = 8,
    vector_env: str = "auto",
) -> NumpyVectorEnv | gym.vector.SyncVectorEnv:
    """The vector environment a rollout runs in: :class:`NumpyVectorEnv` where it applies
    (``vector_env="auto"``, or ``"numpy"``, which refuses where it does not), else gymnasium's
    ``SyncVectorEnv`` of :func:`kalmanbc.data.envs.make_vec_env` (``"gymnasium"`` always).
    Both with autoreset disabled, the true state in ``info["state"]``, the same episodes."""
    check_choice("vector_env", vector_env, VECTOR_ENVS)
    n_envs = check_positive_int("n_envs", n_envs)
    spec = validate_wrappers(wrappers)
    why = numpy_unsupported(env_id, spec)
    if vector_env == "numpy" and why is not None:
        raise ValueError(f"vector_env: 'numpy' cannot run this: {why}")
    if vector_env == "gymnasium" or why is not None:
        return make_vec_env(env_id, spec, n_envs=n_envs)
    return NumpyVectorEnv(env_id, copy.deepcopy(spec), n_envs=n_envs)


__all__ = [
    "VECTOR_ENVS",
    "AcrobotPhysics",
    "CartPolePhysics",
    "NumpyVectorEnv",
    "make_rollout_env",
    "numpy_unsupported",
]
