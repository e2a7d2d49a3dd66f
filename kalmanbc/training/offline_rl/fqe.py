"""Fitted Q evaluation: the expected return of a trained policy, estimated from logged episodes.

The thesis asks for "a bound for the improvement we can expect when the DKF is deployed online".
FQE (Le et al. 2019; d3rlpy's ``FQE``) fits the action value of the *evaluated* policy π, not of
the optimal one, on held-out episodes that neither π nor its learner saw::

    a'_t   = argmax π(h_{t+1})                          π as deployed (windows or streamed)
    y      = r_t + γ (1 − terminated_t) Q'(h_{t+1}, a'_t)
    loss   = Huber(Q(h_t, a_t), y);  Adam step;  Q' ← (1 − τ) Q' + τ Q

and the estimate of π's discounted return is the mean over the held-out episodes of
``Q(h_0, π(h_0))`` at their first steps (whose initial states are draws of the environment's own
reset distribution). The targets are clipped to the range every discounted return lies in,
``[min(0, r_min), max(0, r_max)] / (1 − γ)``, so that a bootstrap on an action the data rarely took
cannot diverge. Q is a feed-forward network on the last ``frame_stack`` observations, so it
sees velocities through differences when the observation hides them. Its interval is a bootstrap
over episodes: ``n_fits`` fits on episode resamples (the fitting's variance) and, within each,
``bootstrap`` resamples of the first-step values; the ``level`` interval is the percentile
interval of the pooled draws.

The estimate is of the DISCOUNTED return ``Σ_t γ^t r_t``. :func:`discounted_returns` gives the
same quantity for the online episodes, so the two compare like for like.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from kalmanbc.core.checks import check_number, check_positive_int
from kalmanbc.data import Dataset
from kalmanbc.data.transitions import EpisodeTransitions, TransitionWindows, iter_batches
from kalmanbc.data.windows import episode_ids
from kalmanbc.policies import FFPolicy, Policy
from kalmanbc.policies.deployment import MODES, default_mode
from kalmanbc.training.averaging import polyak_update
from kalmanbc.training.offline_rl import _passes
from kalmanbc.training.offline_rl.targets import td_target, value_bounds

__all__ = ["FQEConfig", "discounted_returns", "fqe", "policy_actions"]


@dataclass(frozen=True)
class FQEConfig:
    """Hyperparameters of :func:`fqe` (see the module docstring)."""

    steps: int = field(default=4_000, metadata={"help": "gradient steps of each fit"})
    batch_size: int = field(default=256, metadata={"help": "transitions a step"})
    lr: float = field(default=1e-3, metadata={"help": "Adam learning rate"})
    gamma: float = field(default=0.99, metadata={"help": "discount"})
    tau: float = field(default=0.05, metadata={"help": "Polyak rate of the target network"})
    hidden: int = field(default=256, metadata={"help": "width of the Q-network's layers"})
    frame_stack: int = field(default=4, metadata={"help": "observations the Q-network sees"})
    n_fits: int = field(default=3, metadata={"help": "fits on bootstrap resamples of episodes"})
    bootstrap: int = field(default=1_000, metadata={"help": "resamples of the first steps"})
    level: float = field(default=0.9, metadata={"help": "coverage of the interval"})
    seed: int = field(default=0, metadata={"help": "seed of the fits and the resamples"})

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "hidden", "frame_stack", "n_fits", "bootstrap"):
            check_positive_int(name, getattr(self, name))
        check_number("lr", self.lr)
        check_number("gamma", self.gamma, strict=False, below=1.0)
        check_number("tau", self.tau, below=1.0 + 1e-12)
        check_number("level", self.level, below=1.0)


def discounted_returns(rewards: Sequence[np.ndarray], gamma: float) -> np.ndarray:
    """``Σ_t γ^t r_t`` of each episode's rewards ``(T_e,)``: ``(E,)`` float64."""
    out = np.empty(len(rewards))
    for i, r in enumerate(rewards):
        r = np.asarray(r, dtype=np.float64)
        out[i] = float(np.dot(gamma ** np.arange(r.size), r))
    return out


@torch.no_grad()
def policy_actions(
    policy: Policy, ds: Dataset, episodes: np.ndarray, mode: str | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """π's greedy actions at every transition's history and at its successor's:
    ``(a_t (N,), a'_{t+1} (N,))`` over the steps of ``episodes`` in dataset order, π deployed
    as trained (or in ``mode``): from windows of its context length, or streamed from each
    episode's first step (its final ``next_obs`` included)."""
    mode = default_mode(policy) if mode is None else mode
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    was_training = policy.training
    policy.eval()
    control = bool(getattr(policy, "uses_prev_action", False))
    now, after = [], []
    try:
        if mode == "window":
            items: Any = TransitionWindows(ds, policy.context_length, episodes, control)
        else:
            items = EpisodeTransitions(ds, episodes, control)
        for batch in iter_batches(items):
            z_now, z_after, _ = _passes.outputs(policy, batch)
            now.append(z_now.argmax(-1))
            after.append(z_after.argmax(-1))
    finally:
        policy.train(was_training)
    return torch.cat(now).numpy(), torch.cat(after).numpy()


def fqe(
    policy: Policy,
    ds: Dataset,
    episodes: Sequence[int] | np.ndarray | None = None,
    config: FQEConfig | None = None,
    mode: str | None = None,
) -> dict[str, Any]:
    """Estimate ``policy``'s discounted return from ``episodes`` (default all) of ``ds``.

    Returns ``{"estimate", "interval": [lo, hi], "level", "per_fit", "gamma",
    "episodes", "transitions", "config"}``.
    """
    cfg = config or FQEConfig()
    if (ds.obs_dim, ds.n_actions) != (policy.obs_dim, policy.n_actions):
        raise ValueError(
            f"policy maps obs_dim {policy.obs_dim} -> {policy.n_actions} actions, the data has "
            f"obs_dim {ds.obs_dim} and {ds.n_actions} actions"
        )
    eps = episode_ids(ds, episodes)
    a_now, a_next = policy_actions(policy, ds, eps, mode)
    items = TransitionWindows(ds, cfg.frame_stack, eps)
    first = np.concatenate([[0], np.cumsum(ds.episode_lengths[eps])[:-1]])  # item of each h_0
    rng = np.random.default_rng(cfg.seed)
    draws, per_fit = [], []
    for k in range(cfg.n_fits):
        # Fit k on a bootstrap resample of the episodes (fit 0 on all of them).
        chosen = np.arange(eps.size) if k == 0 else rng.integers(eps.size, size=eps.size)
        lengths = ds.episode_lengths[eps]
        q = _fit(items, policy.n_actions, a_next, chosen, lengths, cfg, seed=cfg.seed + k)
        v0 = _values(q, items, first, a_now[first])
        per_fit.append(float(v0.mean()))
        boot = rng.integers(v0.size, size=(cfg.bootstrap, v0.size))
        draws.append(v0[boot].mean(axis=1))
    pooled = np.concatenate(draws)
    alpha = (1.0 - cfg.level) / 2
    return {
        "estimate": per_fit[0],
        "interval": [float(np.quantile(pooled, alpha)), float(np.quantile(pooled, 1 - alpha))],
        "level": cfg.level,
        "per_fit": per_fit,
        "gamma": cfg.gamma,
        "episodes": int(eps.size),
        "transitions": int(items.n_transitions),
        "config": asdict(cfg),
    }


def _fit(
    items: TransitionWindows,
    n_actions: int,
    a_next: np.ndarray,
    chosen: np.ndarray,
    lengths: np.ndarray,
    cfg: FQEConfig,
    seed: int,
) -> FFPolicy:
    """One FQE fit on the transitions of the episodes ``chosen`` (positions in ``eps``)."""
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    pool = np.concatenate([np.arange(starts[i], starts[i] + lengths[i]) for i in chosen])
    q = FFPolicy(
        items.obs_dim, n_actions, hidden=cfg.hidden, frame_stack=cfg.frame_stack, seed=seed
    )
    target = copy.deepcopy(q).requires_grad_(False)
    opt = torch.optim.Adam(q.parameters(), lr=cfg.lr)
    # Targets clipped to the range of every discounted return (a bootstrap on an action the
    # data rarely took cannot run away).
    bounds = value_bounds(items.get_batch(pool).reward, cfg.gamma)
    a_next_t = torch.from_numpy(a_next)
    g = torch.Generator().manual_seed(seed * 1_000_003 + 17)
    for _ in range(cfg.steps):
        idx = torch.from_numpy(pool)[torch.randint(pool.size, (cfg.batch_size,), generator=g)]
        batch = items.get_batch(idx.numpy())
        out, _, _ = _passes.outputs(q, batch, after=False)
        with torch.no_grad():
            _, nxt, _ = _passes.outputs(target, batch, now=False)
            v_next = nxt.gather(-1, a_next_t[idx][:, None])[:, 0]
            y = td_target(batch.reward, batch.terminated, v_next, cfg.gamma, bounds)
        loss = F.smooth_l1_loss(out.gather(-1, batch.action[:, None])[:, 0], y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(q.parameters(), 10.0)
        opt.step()
        polyak_update(target, q, cfg.tau)
    if not math.isfinite(loss.item()):
        raise ValueError(f"FQE diverged (loss {loss.item()}); try a lower learning rate")
    return q


@torch.no_grad()
def _values(
    q: FFPolicy, items: TransitionWindows, idx: np.ndarray, actions: np.ndarray
) -> np.ndarray:
    """``Q(h, a)`` at the transitions ``idx`` with the actions ``actions``: ``(len(idx),)``."""
    q.eval()
    batch = items.get_batch(idx)
    out, _, _ = _passes.outputs(q, batch, after=False)
    return out.gather(-1, torch.from_numpy(actions)[:, None])[:, 0].double().numpy()
