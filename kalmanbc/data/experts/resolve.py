"""Any policy as the expert (:class:`PolicyExpert`), and :func:`resolve_expert`, which turns
what ``--expert`` names (nothing, a Q-network file or folder, ``"module:attr"``, an object) into
the expert that ``collect`` and ``expert eval`` roll out."""

from __future__ import annotations

import numbers
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from kalmanbc.data.experts.gaussian import GaussianExpert, load_gaussian_expert
from kalmanbc.data.experts.qnetwork import Expert, _EpsilonGreedy, load_expert

__all__ = ["PolicyExpert", "import_object", "resolve_expert"]


class PolicyExpert(_EpsilonGreedy):
    """Any policy as the expert: a callable ``f(x (n, d)) -> actions (n,)`` or an object with
    the :class:`kalmanbc.data.rollout.VecPolicy` protocol (``act(x, env_indices)``, optionally
    ``reset_env(i, seed)`` and ``uses_state``), made epsilon-greedy like :class:`Expert`.

    ``x`` is the true state (a callable, or an object without ``uses_state``) or the wrapped
    observation (``uses_state = False``). The actions are checked: shape ``(n,)``, whole numbers
    in ``[0, n_actions)``; anything else is a ``ValueError`` naming the expert.
    ``name`` (e.g. ``"mymod:heuristic"``) is recorded in the dataset's metadata.
    """

    def __init__(
        self,
        policy: Any,
        env_id: str,
        n_actions: int,
        epsilon: float = 0.0,
        name: str | None = None,
    ) -> None:
        if callable(getattr(policy, "act", None)):
            self._act = policy.act
            self._takes_indices = True
            self.uses_state = bool(getattr(policy, "uses_state", True))
        elif callable(policy):
            self._act = policy
            self._takes_indices = False
            self.uses_state = True
        else:
            raise ValueError(
                "expert: expected a callable obs (n, d) -> actions (n,) or an object with "
                f"act(x, env_indices), got {type(policy).__name__}"
            )
        if n_actions is None:  # a Box action space: continuous actions, no exploration
            if epsilon:
                raise ValueError(
                    f"epsilon: epsilon-greedy exploration needs discrete actions; {env_id} has a "
                    f"Box action space (got epsilon {epsilon})"
                )
        elif not isinstance(n_actions, numbers.Integral) or n_actions < 1:
            raise ValueError(f"n_actions must be an int >= 1, got {n_actions!r}")
        self.policy = policy
        self.env_id = env_id
        self.n_actions = None if n_actions is None else int(n_actions)  # type: ignore[assignment]
        self.epsilon = float(epsilon)
        self.name = name or _qualname(policy)
        self._check_epsilon()

    def reset_env(self, env_index: int, episode_seed: int) -> None:
        super().reset_env(env_index, episode_seed)
        reset = getattr(self.policy, "reset_env", None)
        if callable(reset):
            reset(env_index, episode_seed)

    def act(self, x: np.ndarray, env_indices: Sequence[int] | None = None) -> np.ndarray:
        """Actions ``(n,)`` int64 of the wrapped policy for ``x (n, d)``, then exploration."""
        n = len(x)
        if self._takes_indices:
            idx = np.arange(n) if env_indices is None else env_indices
            raw = self._act(x, idx)
        else:
            raw = self._act(x)
        if self.n_actions is None:
            # Continuous: the rollout checks the shape (n, k), the dataset the bounds.
            return np.asarray(raw, dtype=np.float32)
        a = np.asarray(raw)
        if a.shape != (n,) or not (
            np.issubdtype(a.dtype, np.integer)
            or a.dtype == np.bool_
            or (np.issubdtype(a.dtype, np.floating) and np.all(a == np.round(a)))
        ):
            raise ValueError(
                f"expert {self.name}: expected actions of shape ({n},) holding whole numbers for "
                f"states of shape {tuple(np.shape(x))}, got shape {a.shape}, dtype {a.dtype}"
            )
        action = a.astype(np.int64)
        bad = (action < 0) | (action >= self.n_actions)
        if bad.any():
            raise ValueError(
                f"expert {self.name}: actions must lie in [0, {self.n_actions}) for "
                f"{self.env_id}, got {sorted(set(action[bad].tolist()))}"
            )
        return self._explore(action, env_indices)

    def describe(self) -> dict[str, Any]:
        """What the dataset's metadata records about this expert."""
        return {
            "kind": "policy",
            "name": self.name,
            "type": _qualname(type(self.policy)),
            "env_id": self.env_id,
            "epsilon": self.epsilon,
            "uses_state": self.uses_state,
        }


def _qualname(obj: Any) -> str:
    module = getattr(obj, "__module__", None) or type(obj).__module__
    name = getattr(obj, "__qualname__", None) or type(obj).__qualname__
    return f"{module}:{name}"


_SPEC = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")


def _is_spec(expert: str) -> bool:
    """``"module:attr"`` rather than a file or folder."""
    return not Path(expert).exists() and bool(_SPEC.match(expert))


def import_object(spec: str, what: str = "expert") -> Any:
    """The object ``attr`` of ``"module:attr"`` (``attr`` may be dotted), importing ``module``
    as :func:`kalmanbc.data.envs.import_modules` does; a ``ValueError`` naming ``what`` if the
    module does not import or lacks the attribute."""
    from kalmanbc.data.envs import import_modules

    if not isinstance(spec, str) or not _SPEC.match(spec):
        raise ValueError(f"{what}: expected MODULE:ATTR, got {spec!r}")
    module, _, attr = spec.partition(":")
    import_modules([module], what=what)
    obj: Any = sys.modules[module]
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"{what}: module {module!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj


def resolve_expert(
    expert: Any,
    env_id: str,
    obs_dim: int,
    n_actions: int | None,
    epsilon: float = 0.0,
) -> Expert | PolicyExpert | GaussianExpert:
    """The expert that ``collect`` and ``expert eval`` roll out for ``env_id``.

    ``expert``: ``None`` (the shipped expert), an :class:`Expert`, a path to a Q-network ``.pt``
    or a folder, ``"module:attr"`` naming a callable, a :class:`VecPolicy` object or a class of
    one (instantiated without arguments), or such a callable or object itself. A Q-network must
    map ``obs_dim -> n_actions``. ``n_actions=None`` is a Box action space: files are SAC
    actors (:func:`~kalmanbc.data.experts.gaussian.load_gaussian_expert`), acting on ``obs_dim``.
    """
    if n_actions is None and not (isinstance(expert, str) and _is_spec(expert)):
        if isinstance(expert, GaussianExpert):
            gauss = expert
        elif expert is None or isinstance(expert, (str, Path)):
            gauss = load_gaussian_expert(env_id, path=expert)
        else:
            return PolicyExpert(expert, env_id, None, epsilon=epsilon)  # type: ignore[arg-type]
        if epsilon:
            raise ValueError(
                f"epsilon: epsilon-greedy exploration needs discrete actions; {env_id} has a "
                f"Box action space (got epsilon {epsilon})"
            )
        if gauss.actor.config["obs_dim"] != obs_dim:
            raise ValueError(
                f"expert: the SAC actor reads obs_dim {gauss.actor.config['obs_dim']}, but "
                f"{env_id} has obs_dim {obs_dim}"
            )
        return GaussianExpert(gauss.actor, env_id=env_id, manifest=gauss.manifest)
    if isinstance(expert, Expert):
        policy: Expert | PolicyExpert = Expert(
            expert.qnet, env_id=env_id, epsilon=epsilon, manifest=expert.manifest
        )
    elif expert is None or isinstance(expert, Path):
        policy = load_expert(env_id, epsilon=epsilon, path=expert)
    elif isinstance(expert, str):
        if Path(expert).exists() or not _SPEC.match(expert):
            policy = load_expert(env_id, epsilon=epsilon, path=expert)
        else:
            obj = import_object(expert)
            if isinstance(obj, type):
                try:
                    obj = obj()
                except TypeError as exc:
                    raise ValueError(
                        f"expert {expert}: a class is instantiated without arguments ({exc})"
                    ) from None
            return PolicyExpert(
                obj,
                env_id,
                n_actions,  # type: ignore[arg-type]
                epsilon=epsilon,
                name=expert,
            )
    else:
        return PolicyExpert(expert, env_id, n_actions, epsilon=epsilon)  # type: ignore[arg-type]
    q = policy.qnet.config
    if (q["obs_dim"], q["n_actions"]) != (obs_dim, n_actions):
        raise ValueError(
            f"expert: Q-network maps {q['obs_dim']} -> {q['n_actions']}, but {env_id} has "
            f"obs_dim {obs_dim} and {n_actions} actions"
        )
    return policy
