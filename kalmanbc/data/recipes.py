"""The datasets offline RL is measured on (the D4RL recipe), and merges of datasets.

A recipe names the behaviour policy that collects the data:

=================  ==========================================================================
``expert``         the shipped DQN expert, greedy
``medium``         the early DQN checkpoint (``dqn_<env>-early.pt``, about the thesis's expert:
                   -162 on Acrobot-v1, 199 on CartPole-v1), epsilon-greedy with epsilon 0.1 so
                   that the other actions appear in the data
``random``         uniformly random actions
``medium-replay``  what a learner's replay buffer holds on its way to ``medium``: the early
                   checkpoint at epsilon 0.1, 0.3 and 0.5 and random actions, a quarter each
=================  ==========================================================================

Every part acts on the TRUE state (a masked dataset hides the velocities from the learner, not
from the behaviour policy), each part from its own episode seeds. :func:`merge` concatenates
datasets of one environment in stated proportions (``mixed``: half random, half expert); the
metadata of a recipe's or a merge's dataset records its ``sources`` (what collected each part,
how many episodes, their mean return) and ``episode_source`` (the source of every episode), and
``behaviour_return``, the data's mean episode return: what an offline learner must beat.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from kalmanbc._io import file_sha256
from kalmanbc.core.checks import check_positive_int
from kalmanbc.data.collect import collect
from kalmanbc.data.dataset import Dataset
from kalmanbc.data.experts import EXPERTS_DIR

__all__ = ["RECIPES", "collect_recipe", "concatenate", "describe_file", "merge", "recipe_parts"]

#: recipe -> parts (label, share of the episodes, behaviour policy, epsilon); the policy is
#: "expert" (the shipped one) or "early" (the shipped early checkpoint)
RECIPES: dict[str, tuple[tuple[str, float, str, float], ...]] = {
    "expert": (("expert", 1.0, "expert", 0.0),),
    "medium": (("early checkpoint, epsilon 0.1", 1.0, "early", 0.1),),
    "random": (("random", 1.0, "expert", 1.0),),
    "medium-replay": (
        ("early checkpoint, epsilon 0.1", 0.25, "early", 0.1),
        ("early checkpoint, epsilon 0.3", 0.25, "early", 0.3),
        ("early checkpoint, epsilon 0.5", 0.25, "early", 0.5),
        ("random", 0.25, "expert", 1.0),
    ),
}

#: the seed of part k of a recipe is ``seed + k * _PART_SEED_STRIDE``: parts share no episode
_PART_SEED_STRIDE = 1_000_003


def _shares(n: int, weights: Sequence[float]) -> list[int]:
    """``n`` split in proportion to ``weights`` by largest remainder (the counts sum to n)."""
    w = np.asarray(weights, dtype=np.float64)
    exact = n * w / w.sum()
    counts = np.floor(exact).astype(int)
    for i in np.argsort(-(exact - counts), kind="stable")[: n - counts.sum()]:
        counts[i] += 1
    return counts.tolist()


def recipe_parts(env_id: str, recipe: str) -> list[dict[str, Any]]:
    """The parts of ``recipe`` for ``env_id``: label, share, expert path (None: the shipped
    expert), epsilon. ValueError naming the recipe, or the missing early checkpoint."""
    if recipe not in RECIPES:
        raise ValueError(f"recipe: expected one of {tuple(RECIPES)}, got {recipe!r}")
    parts = []
    for label, share, which, epsilon in RECIPES[recipe]:
        expert = None
        if which == "early":
            expert = EXPERTS_DIR / f"dqn_{env_id}-early.pt"
            if not expert.is_file():
                shipped = sorted(
                    p.stem[len("dqn_") : -len("-early")] for p in EXPERTS_DIR.glob("dqn_*-early.pt")
                )
                raise ValueError(
                    f"recipe {recipe!r}: no early checkpoint is shipped for {env_id} (shipped: "
                    f"{', '.join(shipped)}); train one with `kalmanbc expert train --env "
                    f"{env_id} --target-return X` and collect with --expert and --epsilon"
                )
        parts.append({"label": label, "share": share, "expert": expert, "epsilon": epsilon})
    return parts


def collect_recipe(
    env_id: str,
    recipe: str,
    n_episodes: int,
    seed: int = 0,
    wrappers: Sequence[dict[str, Any]] | None = None,
    n_envs: int = 16,
    command: str | None = None,
    progress: bool = False,
) -> Dataset:
    """Collect ``n_episodes`` episodes of ``env_id`` (with ``wrappers``) by ``recipe``."""
    n_episodes = check_positive_int("n_episodes", n_episodes)
    parts = recipe_parts(env_id, recipe)
    counts = _shares(n_episodes, [p["share"] for p in parts])
    collected = []
    for k, (part, n) in enumerate(zip(parts, counts, strict=True)):
        if n == 0:
            continue
        ds = collect(
            env_id,
            n,
            seed=seed + k * _PART_SEED_STRIDE,
            wrappers=wrappers,
            epsilon=part["epsilon"],
            expert=part["expert"],
            n_envs=n_envs,
            command=command,
            progress=progress,
        )
        collected.append((ds, part["label"]))
    out = concatenate(collected)
    out.metadata.update(recipe=recipe, seed=int(seed), n_episodes=n_episodes, command=command)
    return out


def merge(
    sources: Sequence[tuple[Dataset, float, str]],
    n_episodes: int | None = None,
    seed: int = 0,
) -> Dataset:
    """A dataset of ``round(p_i N)`` episodes drawn without replacement from each source
    ``(dataset, p_i, label)``; the proportions must be positive and sum to 1. ``N`` defaults to
    the largest that every source can supply. The sources must share the environment, the
    wrappers and the spaces."""
    if not sources:
        raise ValueError("sources: expected at least one (dataset, proportion, label)")
    props = np.array([p for _, p, _ in sources], dtype=np.float64)
    if np.any(~np.isfinite(props)) or np.any(props <= 0) or abs(props.sum() - 1.0) > 1e-6:
        raise ValueError(
            f"proportions: expected positive numbers that sum to 1, got {props.tolist()}"
        )
    available = np.array([ds.n_episodes for ds, _, _ in sources])
    if n_episodes is None:
        n_episodes = int(np.floor((available / props).min()))
    n_episodes = check_positive_int("n_episodes", n_episodes)
    counts = _shares(n_episodes, props.tolist())
    for (_, p, label), c, a in zip(sources, counts, available, strict=True):
        if c > a:
            raise ValueError(
                f"{label}: {c} episodes needed for a share of {p:g} of {n_episodes}, it has {a}"
            )
    rng = np.random.default_rng(seed)
    picked = []
    for (ds, _, label), c in zip(sources, counts, strict=True):
        eps = np.sort(rng.choice(ds.n_episodes, size=c, replace=False))
        sub = ds.subset(eps)
        sub.metadata["source_episode_ids"] = eps.tolist()
        picked.append((sub, label))
    out = concatenate(picked)
    out.metadata.update(recipe="merge", seed=int(seed), n_episodes=n_episodes)
    return out


# action_space: a continuous dataset's Box (absent, so equal, for discrete ones).
_SAME_KEYS = ("env_id", "obs_dim", "n_actions", "action_space", "wrappers", "dt")


def _value(ds: Dataset, key: str) -> Any:
    if key == "n_actions" and ds.continuous:
        return None
    return getattr(ds, key) if key in ("obs_dim", "n_actions") else ds.metadata.get(key)


def concatenate(parts: Sequence[tuple[Dataset, str]]) -> Dataset:
    """One dataset of the parts' episodes in order, with ``sources`` and ``episode_source``."""
    first = parts[0][0].metadata
    ref = parts[0][0]
    for ds, label in parts[1:]:
        diffs = [k for k in _SAME_KEYS if ds.metadata.get(k) != first.get(k)]
        for name in ("obs_dim", "n_actions"):  # the arrays' own, whatever the metadata says
            if _value(ds, name) != _value(ref, name) and name not in diffs:
                diffs.append(name)
        if diffs:
            raise ValueError(
                f"{label}: cannot merge datasets that differ in {', '.join(diffs)} "
                f"({', '.join(f'{k} {_value(ds, k)!r} vs {_value(ref, k)!r}' for k in diffs)})"
            )

    def cat(name: str) -> np.ndarray | None:
        values = [getattr(ds, name) for ds, _ in parts]
        return None if any(v is None for v in values) else np.concatenate(values)

    offsets = np.cumsum([0] + [ds.n_episodes for ds, _ in parts])
    sources = []
    for ds, label in parts:
        returns = ds.episode_returns()
        sources.append(
            {
                "label": label,
                "expert": ds.metadata.get("expert"),
                "episodes": ds.n_episodes,
                "mean_return": float(returns.mean()),
                **{
                    k: ds.metadata[k]
                    for k in ("recipe", "file", "sha256", "source_episode_ids")
                    if k in ds.metadata
                },
            }
        )
    metadata = {
        **{k: v for k, v in first.items() if k not in ("expert", "source_episode_ids", "file")},
        "expert": "mixture" if len(parts) > 1 else first.get("expert"),
        "sources": sources,
        "episode_source": np.repeat(
            np.arange(len(parts)), [ds.n_episodes for ds, _ in parts]
        ).tolist(),
    }
    out = Dataset(
        obs=cat("obs"),
        action=cat("action"),
        reward=cat("reward"),
        next_obs=cat("next_obs"),
        terminated=cat("terminated"),
        truncated=cat("truncated"),
        episode=np.concatenate([ds.episode + offsets[i] for i, (ds, _) in enumerate(parts)]),
        metadata=metadata,
        episode_seed=cat("episode_seed"),
        state=cat("state"),
        next_state=cat("next_state"),
    )
    out.metadata["behaviour_return"] = float(out.episode_returns().mean())
    return out


def describe_file(path: str | Path, ds: Dataset) -> Dataset:
    """``ds`` with its file's name and sha256 in the metadata (what a merge records)."""
    ds.metadata["file"] = Path(path).name
    ds.metadata["sha256"] = file_sha256(path)
    return ds
