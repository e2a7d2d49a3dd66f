"""Environments by gymnasium id, with composable wrappers recorded as a serialisable spec.

A wrapper spec is a list of dicts, applied in order, that :func:`make_env` and
:func:`make_vec_env` rebuild environments from (it is stored in every dataset's metadata):

* ``{"kind": "mask", "indices": [1, 3]}``: the observed entries ``o_t[i]`` for ``i`` in
  ``indices`` are set to 0 (the dimension ``d`` is kept). ``[1, 3]`` on CartPole hides the cart
  and pole velocities: the standard partially observed CartPole.
* ``{"kind": "noise", "std": 0.005}``: ``o_t <- o_t + eps_t``, ``eps_t ~ N(0, diag(std^2))``;
  ``std`` is a scalar or one value per entry. The generator is re-seeded from the episode's seed
  at every seeded ``reset`` (so the same seed gives the same noise).
* ``{"kind": "physics", "params": {"length": 1.0, "masspole": 0.2}}``: changes the simulator's
  constants (distribution shift). CartPole: ``gravity, masscart, masspole, length`` (HALF the
  pole's length, 0.5 by default), ``force_mag``; Acrobot: ``LINK_MASS_1, LINK_MASS_2,
  LINK_LENGTH_1, LINK_LENGTH_2, LINK_COM_POS_1, LINK_COM_POS_2, LINK_MOI``. Any other numeric
  attribute of the unwrapped environment can be set too.
* ``{"kind": "freeze", "indices": [2]}``: a stuck sensor, ``o_t[i] = o_0[i]`` for ``i`` in
  ``indices`` (the value at the episode's reset is held for the whole episode).

The expert always acts on the true state: every environment built here carries the (physics-
changed) state ``s_t`` in ``info["state"]``, taken BEFORE the observation wrappers; the
observation ``o_t`` it returns is what the agent would see.

Environments of your own. An id ``"module:Id"`` (gymnasium's form) imports ``module`` first, which
registers ``Id``; :func:`import_modules` imports modules whose import registers plain ids (the
CLI's ``--import MODULE``). Both look in the current directory too, as ``python -m`` does, and a
module that fails to import is one :class:`ValueError` line. :func:`env_info` records such an id
as ``"module:Id"`` (:func:`qualified_env_id`), so a dataset names what rebuilds its environment in
another process.
"""

from __future__ import annotations

import copy
import importlib
import numbers
import os
import sys
import traceback
import warnings
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from kalmanbc.core.checks import check_positive_int

__all__ = [
    "POSITIVE_PHYSICS",
    "FreezeObservation",
    "GaussianObservationNoise",
    "MaskObservation",
    "TrueStateInfo",
    "WrapperSpec",
    "action_space_info",
    "add_noise",
    "apply_physics",
    "env_dt",
    "env_info",
    "gym_make",
    "import_modules",
    "make_env",
    "make_vec_env",
    "mask_entries",
    "parse_wrapper_args",
    "qualified_env_id",
    "shift_wrappers",
    "unregister_env",
    "validate_wrappers",
]

WrapperSpec = list[dict[str, Any]]

_KINDS = ("mask", "noise", "physics", "freeze")
# env id -> the module whose import (through import_modules) registered it.
_REGISTERED_BY: dict[str, str] = {}
#: Simulator constants of CartPole and Acrobot that are physical quantities > 0: a zero or
#: negative value is refused before any work (it would divide by zero or run backwards).
POSITIVE_PHYSICS = frozenset(
    {"gravity", "masscart", "masspole", "length", "force_mag", "tau", "dt", "LINK_LENGTH_1",
     "LINK_LENGTH_2", "LINK_MASS_1", "LINK_MASS_2", "LINK_COM_POS_1", "LINK_COM_POS_2",
     "LINK_MOI", "MAX_VEL_1", "MAX_VEL_2"}
)  # fmt: skip
# CartPole caches quantities derived from its constants in __init__; recompute them.
_CARTPOLE_DERIVED = {
    "total_mass": lambda e: e.masspole + e.masscart,
    "polemass_length": lambda e: e.masspole * e.length,
}


def validate_wrappers(
    wrappers: Sequence[dict[str, Any]] | None, obs_dim: int | None = None
) -> WrapperSpec:
    """Check a wrapper spec and return a normalised deep copy (plain lists, floats, ints).

    Raises ``ValueError`` naming the offending entry. With ``obs_dim``, indices and per-entry
    standard deviations are checked against the observation dimension.
    """
    if wrappers is None:
        return []
    if not isinstance(wrappers, (list, tuple)):
        raise ValueError(f"wrappers must be a list of dicts, got {type(wrappers).__name__}")
    out: WrapperSpec = []
    for i, w in enumerate(wrappers):
        if not isinstance(w, dict) or w.get("kind") not in _KINDS:
            raise ValueError(f"wrappers[{i}] must be a dict with 'kind' in {_KINDS}, got {w!r}")
        kind = w["kind"]
        if kind in ("mask", "freeze"):
            extra = set(w) - {"kind", "indices"}
            idx = w.get("indices")
            if (
                extra
                or not isinstance(idx, (list, tuple))
                or not idx
                or not all(isinstance(j, numbers.Integral) and not isinstance(j, bool) for j in idx)
            ):
                raise ValueError(
                    f"wrappers[{i}] ({kind}) needs 'indices': a non-empty list of ints, got {w!r}"
                )
            idx = sorted({int(j) for j in idx})
            if obs_dim is not None and (idx[0] < 0 or idx[-1] >= obs_dim):
                raise ValueError(
                    f"wrappers[{i}] ({kind}) indices must lie in [0, {obs_dim}), got {idx}"
                )
            out.append({"kind": kind, "indices": idx})
        elif kind == "noise":
            extra = set(w) - {"kind", "std"}
            std = w.get("std")
            std_arr = np.asarray(std, dtype=np.float64) if std is not None else None
            if (
                extra
                or std_arr is None
                or std_arr.ndim > 1
                or not np.all(np.isfinite(std_arr))
                or np.any(std_arr < 0)
            ):
                raise ValueError(
                    f"wrappers[{i}] (noise) needs 'std': a finite number >= 0 or a list of them, "
                    f"got {w!r}"
                )
            if obs_dim is not None and std_arr.ndim == 1 and std_arr.shape != (obs_dim,):
                raise ValueError(
                    f"wrappers[{i}] (noise) std must be a scalar or have shape ({obs_dim},), "
                    f"got shape {std_arr.shape}"
                )
            out.append({"kind": "noise", "std": std_arr.tolist()})
        else:
            extra = set(w) - {"kind", "params"}
            params = w.get("params")
            if (
                extra
                or not isinstance(params, dict)
                or not params
                or not all(
                    isinstance(k, str)
                    and isinstance(v, numbers.Real)
                    and not isinstance(v, bool)
                    and np.isfinite(v)
                    for k, v in params.items()
                )
            ):
                raise ValueError(
                    f"wrappers[{i}] (physics) needs 'params': a non-empty dict of name -> finite "
                    f"number, got {w!r}"
                )
            bad = {k: v for k, v in params.items() if k in POSITIVE_PHYSICS and v <= 0}
            if bad:
                raise ValueError(
                    f"wrappers[{i}] (physics): {', '.join(sorted(bad))} must be > 0 (a mass, "
                    f"length, force, gravity or time step), got {bad}"
                )
            out.append({"kind": "physics", "params": {k: float(v) for k, v in params.items()}})
    return out


def parse_wrapper_args(
    mask: str | None = None,
    noise: str | None = None,
    physics: Sequence[str] | None = None,
    freeze: str | None = None,
) -> WrapperSpec:
    """Build a spec from CLI strings: ``mask="1,3"``, ``noise="0.005"``, ``physics=["length=1"]``,
    ``freeze="2"``.

    The order is physics, noise, freeze, mask: masked entries stay exactly 0 (no noise on them).
    """
    spec: WrapperSpec = []
    if physics:
        params: dict[str, float] = {}
        for item in physics:
            name, sep, value = item.partition("=")
            try:
                params[name.strip()] = float(value)
            except ValueError:
                sep = ""
            if not sep or not name.strip():
                raise ValueError(f"--physics expects NAME=VALUE, got {item!r}") from None
        spec.append({"kind": "physics", "params": params})
    if noise is not None:
        try:
            std: Any = [float(s) for s in noise.split(",")]
        except ValueError:
            raise ValueError(
                f"--noise expects a number or comma-separated numbers, got {noise!r}"
            ) from None
        spec.append({"kind": "noise", "std": std[0] if len(std) == 1 else std})
    for kind, text in (("freeze", freeze), ("mask", mask)):
        if text is None:
            continue
        try:
            idx = [int(s) for s in text.split(",") if s.strip()]
        except ValueError:
            raise ValueError(f"--{kind} expects comma-separated ints, got {text!r}") from None
        spec.append({"kind": kind, "indices": idx})
    return validate_wrappers(spec)


def shift_wrappers(
    wrappers: Sequence[dict[str, Any]] | None,
    physics: dict[str, float] | None = None,
    noise: float | Sequence[float] | None = None,
    mask: Sequence[int] | None = None,
) -> WrapperSpec:
    """``wrappers`` with a distribution shift applied: the kinds given are replaced, the others
    kept in their order.

    ``physics`` updates the parameters of the physics entry (one is added first if there is
    none); ``noise`` sets the std of the noise entry (added before any mask, so masked entries
    stay 0; ``0`` removes it); ``mask`` sets the masked indices (``[]`` removes the mask). For
    example the masked CartPole ``[mask [1, 3]]`` with ``physics={"length": 1.0}`` becomes
    ``[physics {length: 1.0}, mask [1, 3]]``.
    """
    spec = validate_wrappers(wrappers)
    if physics:
        params = validate_wrappers([{"kind": "physics", "params": dict(physics)}])[0]["params"]
        for w in spec:
            if w["kind"] == "physics":
                w["params"].update(params)
                break
        else:
            spec.insert(0, {"kind": "physics", "params": params})
    if noise is not None:
        std = validate_wrappers([{"kind": "noise", "std": noise}])[0]["std"]
        spec = [w for w in spec if w["kind"] != "noise"]
        if np.any(np.asarray(std) > 0):
            at = next((i for i, w in enumerate(spec) if w["kind"] == "mask"), len(spec))
            spec.insert(at, {"kind": "noise", "std": std})
    if mask is not None:
        spec = [w for w in spec if w["kind"] != "mask"]
        if len(mask):
            spec += validate_wrappers([{"kind": "mask", "indices": list(mask)}])
    return spec


class TrueStateInfo(gym.Wrapper):
    """Puts a copy of the true state ``s_t`` (d,) float32 in ``info["state"]`` at reset and step."""

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        info["state"] = np.array(obs, dtype=np.float32)
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["state"] = np.array(obs, dtype=np.float32)
        return obs, reward, terminated, truncated, info


class MaskObservation(gym.ObservationWrapper):
    """``o_t[i] = 0`` for ``i`` in ``indices``; shape ``(d,)`` unchanged."""

    def __init__(self, env: gym.Env, indices: Sequence[int]) -> None:
        super().__init__(env)
        self.indices = np.asarray(sorted(indices), dtype=np.int64)
        space = env.observation_space
        low, high = space.low.copy(), space.high.copy()
        low[self.indices] = 0.0
        high[self.indices] = 0.0
        self.observation_space = gym.spaces.Box(low, high, dtype=space.dtype)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return mask_entries(observation, self.indices)


def mask_entries(obs: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """A copy of ``obs (..., d)`` with the entries ``indices`` of its last axis set to 0: the
    mask wrapper's rule, for one observation (d,) or a batch (N, d)."""
    out = np.array(obs, copy=True)
    out[..., indices] = 0.0
    return out


class GaussianObservationNoise(gym.ObservationWrapper):
    """``o_t = x_t + eps_t``, ``eps_t ~ N(0, diag(std^2))`` from a generator re-seeded at each
    seeded reset (``default_rng([seed, tag])``, a stream apart from the environment's)."""

    _TAG = 0x6E6F6973  # "nois"

    def __init__(self, env: gym.Env, std: float | Sequence[float]) -> None:
        super().__init__(env)
        space = env.observation_space
        self.std = np.broadcast_to(np.asarray(std, dtype=np.float64), space.shape).copy()
        self.rng = self.generator(0)
        # Noise can push an entry past the true state's bounds.
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, space.shape, dtype=space.dtype)

    @classmethod
    def generator(cls, seed: int) -> np.random.Generator:
        """The noise generator of an episode reset with ``seed``."""
        return np.random.default_rng([int(seed), cls._TAG])

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self.rng = self.generator(seed)
        return super().reset(seed=seed, options=options)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return add_noise(observation, self.draw(self.rng, self.std))

    @staticmethod
    def draw(rng: np.random.Generator, std: np.ndarray) -> np.ndarray:
        """One draw ``eps (d,) float64`` of the noise with standard deviations ``std (d,)``."""
        return rng.normal(0.0, 1.0, std.shape) * std


def add_noise(obs: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """``obs + noise`` in the observation's dtype (the noise wrapper's rule; (d,) or (N, d))."""
    return (obs + noise).astype(obs.dtype)


class FreezeObservation(gym.Wrapper):
    """A stuck sensor: ``o_t[i] = o_0[i]`` for ``i`` in ``indices``, held from each reset."""

    def __init__(self, env: gym.Env, indices: Sequence[int]) -> None:
        super().__init__(env)
        self.indices = np.asarray(sorted(indices), dtype=np.int64)
        self._held: np.ndarray | None = None

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._held = np.array(obs, copy=True)[self.indices]
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        obs = np.array(obs, copy=True)
        obs[self.indices] = self._held
        return obs, reward, terminated, truncated, info


def apply_physics(env: gym.Env, params: dict[str, float]) -> None:
    """Set simulator constants on ``env.unwrapped`` (and recompute CartPole's derived ones)."""
    base = env.unwrapped
    for name, value in params.items():
        current = getattr(base, name, None)
        if not isinstance(current, numbers.Real) or isinstance(current, bool):
            raise ValueError(
                f"physics param {name!r} is not a numeric attribute of "
                f"{type(base).__name__} (got {current!r})"
            )
        setattr(base, name, type(current)(value) if isinstance(current, float) else value)
    for name, fn in _CARTPOLE_DERIVED.items():
        if hasattr(base, name) and all(
            hasattr(base, a) for a in ("masspole", "masscart", "length")
        ):
            setattr(base, name, fn(base))


def _check_spaces(env_id: str, env: gym.Env) -> None:
    space = env.action_space
    if isinstance(space, gym.spaces.Box):
        if (
            len(space.shape) != 1
            or not np.all(np.isfinite(space.low))
            or not np.all(np.isfinite(space.high))
        ):
            raise ValueError(
                f"env_id {env_id!r}: kalmanbc needs a 1-d Box action space with finite bounds "
                f"(the Gaussian head squashes onto them), got {space}"
            )
    elif not isinstance(space, gym.spaces.Discrete):
        raise ValueError(
            f"env_id {env_id!r}: kalmanbc needs a Discrete or a 1-d Box action space, got {space}"
        )
    if (
        not isinstance(env.observation_space, gym.spaces.Box)
        or len(env.observation_space.shape) != 1
    ):
        raise ValueError(
            f"env_id {env_id!r}: kalmanbc needs a 1-d Box observation space, got "
            f"{env.observation_space}"
        )


def import_modules(modules: Sequence[str], what: str = "--import") -> None:
    """Import ``modules`` (dotted names) for what their import does, e.g. registering
    environment ids with ``gymnasium.register``.

    The current directory is searched after ``sys.path`` (as ``python -m`` and gymnasium's
    ``"module:Id"`` do from a script in it), so a module beside the data needs no install. Any
    failure (not found, a syntax error, an exception while it runs) is one ``ValueError`` naming
    ``what``, the module and where it failed.
    """
    if isinstance(modules, str):
        modules = [modules]
    for name in modules:
        if not isinstance(name, str) or not all(p.isidentifier() for p in name.split(".")):
            raise ValueError(f"{what}: expected a dotted module name, got {name!r}")
        cwd = os.getcwd()
        if cwd not in sys.path and "" not in sys.path:
            sys.path.append(cwd)
        before = set(gym.registry)
        try:
            importlib.import_module(name)
        except Exception as exc:
            raise ValueError(f"{what}: cannot import module {name!r}: {_one_line(exc)}") from None
        for env_id in set(gym.registry) - before:
            _REGISTERED_BY.setdefault(env_id, name)


def _one_line(exc: BaseException) -> str:
    """``Type: message (file:line)`` of the innermost frame, for errors in a user's module."""
    where = ""
    frames = traceback.extract_tb(exc.__traceback__)
    if isinstance(exc, SyntaxError) and exc.filename:
        where = f" ({os.path.basename(exc.filename)}:{exc.lineno})"
    elif frames and not isinstance(exc, ModuleNotFoundError):
        last = frames[-1]
        where = f" ({os.path.basename(last.filename)}:{last.lineno})"
    msg = str(exc.msg if isinstance(exc, SyntaxError) else exc).splitlines()
    return f"{type(exc).__name__}: {msg[0] if msg else ''}{where}"


def gym_make(env_id: str, **make_kwargs: Any) -> gym.Env:
    """``gymnasium.make(env_id)`` with one-line errors: an unknown id or a ``"module:Id"`` whose
    module does not import is a ``ValueError`` naming ``env_id``."""
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"env_id: expected a gymnasium id, got {env_id!r}")
    module, sep, _ = env_id.rpartition(":")
    if sep:
        import_modules([module], what=f"env_id {env_id!r}")
    try:
        with warnings.catch_warnings():
            # CartPole-v0 is the thesis's environment on purpose; gymnasium calls it outdated.
            warnings.filterwarnings(
                "ignore", message=".*is out of date", category=DeprecationWarning
            )
            return gym.make(env_id, **make_kwargs)
    except gym.error.Error as exc:
        hint = (
            ""
            if sep
            else "; for an id a module registers, import it first (--import MODULE) "
            "or write MODULE:ID"
        )
        raise ValueError(f"env_id: gymnasium cannot make {env_id!r} ({exc}){hint}") from None


def qualified_env_id(env_id: str) -> str:
    """``env_id`` as ``"module:Id"`` when a module outside gymnasium registered it, so that
    ``gymnasium.make`` in a fresh process imports that module first; unchanged otherwise.

    The module is the one whose import through :func:`import_modules` registered the id, else the
    registered entry point's; none when that is ``__main__`` (a script's), which another process
    could not import.
    """
    if ":" in env_id:
        return env_id
    if env_id in _REGISTERED_BY:
        return f"{_REGISTERED_BY[env_id]}:{env_id}"
    spec = gym.registry.get(env_id)
    if spec is None:
        return env_id
    entry = spec.entry_point
    module = entry.partition(":")[0] if isinstance(entry, str) else getattr(entry, "__module__", "")
    if not module or module == "__main__" or module.split(".")[0] == "gymnasium":
        return env_id
    return f"{module}:{env_id}"


def unregister_env(env_id: str) -> None:
    """Removes ``env_id`` from gymnasium's registry and from the record of the module whose
    import registered it (:func:`qualified_env_id`), so that a later registration of the same id
    starts afresh (a test's, or a session's that reloads its module). An unknown id is ignored."""
    gym.registry.pop(env_id, None)
    _REGISTERED_BY.pop(env_id, None)


def make_env(
    env_id: str, wrappers: Sequence[dict[str, Any]] | None = None, **make_kwargs: Any
) -> gym.Env:
    """``gym.make(env_id)`` with the physics change, :class:`TrueStateInfo`, then the
    observation wrappers of ``wrappers`` in their order."""
    env = gym_make(env_id, **make_kwargs)
    _check_spaces(env_id, env)
    spec = validate_wrappers(wrappers, obs_dim=env.observation_space.shape[0])
    for w in spec:
        if w["kind"] == "physics":
            apply_physics(env, w["params"])
    env = TrueStateInfo(env)
    for w in spec:
        if w["kind"] == "mask":
            env = MaskObservation(env, w["indices"])
        elif w["kind"] == "noise":
            env = GaussianObservationNoise(env, w["std"])
        elif w["kind"] == "freeze":
            env = FreezeObservation(env, w["indices"])
    return env


def make_vec_env(
    env_id: str,
    wrappers: Sequence[dict[str, Any]] | None = None,
    n_envs: int = 8,
    autoreset_mode: gym.vector.AutoresetMode | str = gym.vector.AutoresetMode.DISABLED,
    **make_kwargs: Any,
) -> gym.vector.SyncVectorEnv:
    """``n_envs`` copies of :func:`make_env` in a ``SyncVectorEnv``.

    The default ``DISABLED`` autoreset lets the caller reset finished slots itself with explicit
    seeds (``reset(seed=[...], options={"reset_mask": done})``), as :func:`run_episodes` does,
    so an episode depends only on its own seed. Observations ``(n_envs, d)`` come through the
    wrappers; ``info["state"] (n_envs, d)`` holds the true states.
    """
    n_envs = check_positive_int("n_envs", n_envs)
    spec = validate_wrappers(wrappers)
    mode = gym.vector.AutoresetMode(autoreset_mode)
    return gym.vector.SyncVectorEnv(
        [lambda: make_env(env_id, copy.deepcopy(spec), **make_kwargs) for _ in range(n_envs)],
        autoreset_mode=mode,
    )


def env_dt(env: gym.Env) -> float | None:
    """The simulator's time step in seconds: ``dt`` (Acrobot 0.2) or ``tau`` (CartPole 0.02) of
    the unwrapped environment, else ``1 / FPS`` of its module (gymnasium's Box2D environments
    advance their world by ``1 / FPS`` a step: LunarLander 0.02); None when it has none."""
    base = env.unwrapped
    for name in ("dt", "tau"):
        value = getattr(base, name, None)
        if isinstance(value, numbers.Real) and not isinstance(value, bool):
            return float(value)
    fps = getattr(sys.modules.get(type(base).__module__), "FPS", None)
    if isinstance(fps, numbers.Real) and not isinstance(fps, bool) and fps > 0:
        return 1.0 / float(fps)
    return None


def action_space_info(space: gym.Space) -> dict[str, Any] | None:
    """What a dataset's metadata records of a Box action space: ``{"kind": "box", "shape": [k],
    "low": [...], "high": [...]}``; None for a Discrete one (``n_actions`` says all of it)."""
    if not isinstance(space, gym.spaces.Box):
        return None
    return {
        "kind": "box",
        "shape": [int(n) for n in space.shape],
        "low": np.asarray(space.low, dtype=np.float64).tolist(),
        "high": np.asarray(space.high, dtype=np.float64).tolist(),
    }


def env_info(env_id: str, wrappers: Sequence[dict[str, Any]] | None = None) -> dict[str, Any]:
    """``{env_id, obs_dim, n_actions, max_episode_steps, reward_threshold, dt}`` of ``env_id``;
    ``env_id`` as :func:`qualified_env_id` gives it. For a Box action space ``n_actions`` is
    None and ``action_space`` (:func:`action_space_info`) holds its shape and bounds."""
    env = make_env(env_id, wrappers)
    try:
        spec = env.spec
        box = action_space_info(env.action_space)
        extra = {} if box is None else {"action_space": box}
        return {
            "env_id": qualified_env_id(env_id),
            "obs_dim": int(env.observation_space.shape[0]),
            "n_actions": None if box is not None else int(env.action_space.n),
            **extra,
            "max_episode_steps": None if spec is None else spec.max_episode_steps,
            "reward_threshold": None if spec is None else spec.reward_threshold,
            "dt": env_dt(env),
        }
    finally:
        env.close()
