"""Running a policy in an environment loop: a sliding window (default) or streaming.

Two modes, for a batch of B environments stepped together:

``window`` (default)
    Keep the last L observations (L = ``policy.context_length``, the training context) and call
    ``policy.forward`` on them every step, left-padded at the start of an episode. The policy sees
    exactly the kind of input it was trained on. Cost O(L) per step.
``stream``
    ``policy.reset`` then ``policy.step`` every step: the recurrent state (the filter's (x, P), the
    LSTM's (h, c)) carries the whole history since the episode began. Cost O(1) per step. For the
    first L steps both modes give the same logits; after that, streaming sees more than the
    training context did.

:meth:`DeployedPolicy.describe` says which mode (and window) was used, for evaluation reports.
With a calibrator (``DeployedPolicy(policy, calibrator=load_calibrator(run / "calibrator.json"))``,
:mod:`kalmanbc.calibration`), :meth:`DeployedPolicy.probabilities` and
:meth:`DeployedPolicy.act_with_confidence` give the calibrated action probabilities: the step in
the episode and, for a DKF, the uncertainty of the filtered covariance its head acted on are the
features the calibrator was fitted on offline. The greedy action is the same either way.
:class:`VecDeployedPolicy` puts a deployed policy behind the
:class:`kalmanbc.core.rollout.VecPolicy` protocol, so :func:`kalmanbc.data.run_episodes` rolls a
learned policy out exactly as it rolls an expert.
The window's mask is :func:`kalmanbc.core.windows.window_mask` of each environment's step count,
the rule the training windows use.

A continuous policy takes a continuous calibrator
(``DeployedPolicy(policy, calibrator=load_continuous_calibrator(run / "calibrator.json"))``, the
file ``kalmanbc train`` writes for a Box action space): its draws (``sample=True``) and its
intervals (:meth:`DeployedPolicy.act_with_interval`) come from the calibrated distribution. The
default action is the policy's own median ``c + h tanh(mu)`` (the squashed mean; the median,
since the squashing is increasing) with or without a calibrator. A variance calibrator scales σ
only and leaves the median where it is; the isotonic map moves it to ``g(mu + σ r⁻¹(0))`` (its
quantile at 1/2, one shift ``σ r⁻¹(0)`` of every decision's pre-squash mean, fitted on the pooled
validation residuals), which ``calibrated_median=True`` deploys instead. It is not the default:
on masked Pendulum it raised the test MSE of the LSTM's and the DKF's action
(validation/continuous/README.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from kalmanbc.calibration.calibrators import Calibrator
from kalmanbc.calibration.continuous import ContinuousCalibrator, GaussianIdentityCalibrator
from kalmanbc.calibration.features import FEATURES_OF_P, STEP_FEATURE, covariance_features
from kalmanbc.core.checks import check_choice, check_positive_int
from kalmanbc.core.windows import window_mask
from kalmanbc.policies.base import Policy
from kalmanbc.policies.dkf import DKFPolicy

MODES = ("window", "stream")

__all__ = [
    "MODES",
    "DeployedPolicy",
    "PolicyRunner",
    "RunnerPolicy",
    "VecDeployedPolicy",
    "default_mode",
]


def default_mode(policy: Policy) -> str:
    """The mode a policy was trained for: ``"stream"`` after training on whole episodes
    (``policy.metadata["deployment"]``), else ``"window"``."""
    mode = policy.metadata.get("deployment", "window")
    return mode if mode in MODES else "window"


class DeployedPolicy:
    """Feed observations one environment step at a time; get logits or greedy actions.

    Usage::

        runner = DeployedPolicy(policy, mode="window")
        runner.reset(n_envs)
        while ...:
            actions = runner.act(obs)            # (B,) int64, greedy
            ...
            runner.reset_where(done)             # restart finished environments

    The previous action (the DKF's control input) is tracked by :meth:`act`; callers of
    :meth:`logits` pass it themselves. Everything runs under ``torch.inference_mode``.
    """

    def __init__(
        self,
        policy: Policy,
        mode: str | None = None,
        window: int | None = None,
        calibrator: Calibrator | ContinuousCalibrator | None = None,
        sample: bool = False,
        seed: int = 0,
        calibrated_median: bool = False,
    ) -> None:
        if not isinstance(policy, Policy):
            raise ValueError(f"policy: expected a kalmanbc Policy, got {type(policy).__name__}")
        if isinstance(calibrator, ContinuousCalibrator):
            if not policy.continuous:
                raise ValueError(
                    "calibrator: a continuous calibrator needs a continuous policy, got a "
                    f"discrete {policy.kind} policy"
                )
            if calibrator.n_dims != policy.n_actions:
                raise ValueError(
                    f"calibrator: expected {policy.n_actions} action dimensions (the policy's), "
                    f"got a calibrator of {calibrator.n_dims}"
                )
        elif calibrator is not None:
            if not isinstance(calibrator, Calibrator):
                got = type(calibrator).__name__
                raise ValueError(f"calibrator: expected a kalmanbc Calibrator or None, got {got}")
            # A DKF provides the covariance features; every policy provides the step t.
            have = {STEP_FEATURE} | (set(FEATURES_OF_P) if isinstance(policy, DKFPolicy) else set())
            missing = set(calibrator.required_features) - have
            if missing:
                raise ValueError(
                    f"calibrator: needs the features {sorted(missing)}, which a {policy.kind} "
                    f"policy does not provide (it provides {sorted(have)})"
                )
        if sample and not policy.continuous:
            raise ValueError(
                "sample: drawing actions is for continuous policies; a discrete one acts greedily"
            )
        if calibrator is not None and policy.continuous and isinstance(calibrator, Calibrator):
            raise ValueError("calibrator: the discrete calibrators need a discrete policy")
        if mode is None:  # deploy as trained (training records it in the policy's metadata)
            mode = default_mode(policy)
        check_choice("mode", mode, MODES)
        self.policy = policy
        self.mode = mode
        self.window = check_positive_int(
            "window", policy.context_length if window is None else window
        )
        self._obs: Tensor | None = None
        self._t: Tensor | None = None  # (B,) steps seen since each episode began
        self._prev: Tensor | None = None  # previous-action history (window) or last action
        self._last_action: Tensor | None = None
        self.calibrator = calibrator
        self._steps: Tensor | None = None  # (B,) decisions since each episode began, unclamped
        self._decision_t: Tensor | None = None  # t of the last decision
        self._last_window: tuple[Tensor, Tensor, Tensor | None] | None = None
        #: continuous policies: draw the action (True) or take the squashed mean (False)
        self.sample = bool(sample)
        #: continuous policies with a calibrator: act with its median instead of the policy's
        self.calibrated_median = bool(calibrated_median)
        self.seed = int(seed)
        self._generator = torch.Generator().manual_seed(self.seed)
        self._row_generators: dict[int, torch.Generator] = {}

    def seed_row(self, row: int, episode_seed: int) -> None:
        """Draw row ``row``'s sampled actions from a generator seeded with ``(episode_seed,
        seed)`` from now on, so an episode's draws depend on its own seed only."""
        seq = np.random.SeedSequence([int(episode_seed), self.seed])
        self._row_generators[int(row)] = torch.Generator().manual_seed(
            int(seq.generate_state(1, np.uint64)[0] >> np.uint64(1))
        )

    def _continuous_calibrator(self) -> ContinuousCalibrator | None:
        cal = self.calibrator
        return cal if isinstance(cal, ContinuousCalibrator) else None

    def _mu_sigma_bounds(self, out: Tensor) -> tuple[np.ndarray, ...]:
        """``mu``, ``σ`` ``(B, k)`` and the bounds ``(k,)`` of the head's outputs, float64."""
        gaussian = self.policy.gaussian
        assert gaussian is not None
        mu, log_std = gaussian.split(out.double())
        return (
            mu.cpu().numpy(),
            log_std.exp().cpu().numpy(),
            gaussian.low.numpy(),
            gaussian.high.numpy(),
        )

    def _continuous_actions(self, out: Tensor) -> Tensor:
        """The policy's median (or the calibrator's with ``calibrated_median``; module
        docstring), or with ``sample`` a draw (per row from its generator
        where :meth:`seed_row` set one, else from the runner's own), through the calibrator."""
        cal = self._continuous_calibrator()
        scale = None if cal is None else cal.gaussian_scale()
        if not self.sample:
            # σ's scale leaves the median unchanged; the isotonic median only on request.
            if cal is None or scale is not None or not self.calibrated_median:
                return self.policy.actions(out)
            mu, sigma, low, high = self._mu_sigma_bounds(out)
            return torch.from_numpy(cal.quantile(mu, sigma, 0.5, low, high)).to(out)
        k = self.policy.n_actions
        eps = torch.stack(
            [
                torch.randn(k, generator=self._row_generators.get(i, self._generator))
                for i in range(out.shape[0])
            ]
        ).to(out.dtype)
        gaussian = self.policy.gaussian
        assert gaussian is not None
        if cal is None:
            return gaussian.sample(out, eps=eps)
        if scale is not None:  # u = mu + (s σ) ε: the same draws ε, a scaled spread
            eps = eps * torch.as_tensor(scale, dtype=out.dtype)
            return gaussian.sample(out, eps=eps)
        # The calibrated quantile at Φ(ε): u = mu + σ r⁻¹(ε), r(z) ~ N(0, 1) by construction.
        mu, sigma, low, high = self._mu_sigma_bounds(out)
        p = torch.special.ndtr(eps.double()).numpy()
        return torch.from_numpy(cal.quantile(mu, sigma, p, low, high)).to(out)

    def act_with_interval(self, obs: Tensor, level: float = 0.9) -> tuple[Tensor, Tensor, Tensor]:
        """A continuous policy's actions (as :meth:`act`) and the central interval of ``level``
        of each action dimension, ``(lower, upper)`` each ``(B, k)``, of the calibrated
        distribution (the raw one without a calibrator)."""
        if not self.policy.continuous:
            raise ValueError(
                "act_with_interval: intervals are for continuous policies; a discrete one has "
                "act_with_confidence"
            )
        with torch.inference_mode():
            out = self.logits(obs, None)
            action = self._continuous_actions(out)
        cal = self._continuous_calibrator() or GaussianIdentityCalibrator(self.policy.n_actions)
        mu, sigma, low, high = self._mu_sigma_bounds(out)
        lower, upper = cal.interval(mu, sigma, level, low, high)
        return action, torch.from_numpy(lower).to(out), torch.from_numpy(upper).to(out)

    def describe(self) -> dict[str, Any]:
        """{"policy": kind, "mode": "window"|"stream", "window": L or None}."""
        out: dict[str, Any] = {
            "policy": self.policy.kind,
            "mode": self.mode,
            "window": self.window if self.mode == "window" else None,
        }
        if self.policy.continuous:
            out["action"] = f"sample (seed {self.seed})" if self.sample else "mean"
            cal = self._continuous_calibrator()
            if cal is not None:
                out["calibrator"] = cal.describe()
                if not self.sample and cal.gaussian_scale() is None and self.calibrated_median:
                    out["action"] = "median of the calibrated distribution"
        return out

    @property
    def batch_size(self) -> int:
        if self._last_action is None:
            raise ValueError("call reset(batch_size) first")
        return self._last_action.shape[0]

    def reset(self, batch_size: int) -> None:
        """Start ``batch_size`` new episodes."""
        check_positive_int("batch_size", batch_size)
        p = self.policy
        dtype = next(p.parameters()).dtype
        device = next(p.parameters()).device
        self._last_action = torch.full((batch_size,), -1, dtype=torch.long, device=device)
        self._steps = torch.zeros(batch_size, dtype=torch.long, device=device)
        if self.mode == "stream":
            p.reset(batch_size)
            return
        L = self.window
        self._obs = torch.zeros(batch_size, L, p.obs_dim, dtype=dtype, device=device)
        self._t = torch.zeros(batch_size, dtype=torch.long, device=device)
        self._prev = torch.full((batch_size, L), -1, dtype=torch.long, device=device)

    def reset_where(self, done: Tensor) -> None:
        """Restart the episodes where ``done`` (B,) bool is True."""
        B = self.batch_size
        if not isinstance(done, Tensor) or done.shape != (B,) or done.dtype != torch.bool:
            got = (
                f"{tuple(done.shape)} {done.dtype}"
                if isinstance(done, Tensor)
                else type(done).__name__
            )
            raise ValueError(f"done: expected a bool tensor shaped ({B},), got {got}")
        assert self._last_action is not None
        self._last_action = torch.where(done, -1, self._last_action)
        assert self._steps is not None
        self._steps = torch.where(done, 0, self._steps)
        if self.mode == "stream":
            self.policy.reset_where(done)
            return
        assert self._t is not None
        # The window rule then masks (and the next step zeroes) everything before the restart.
        self._t = torch.where(done, 0, self._t)

    @torch.inference_mode()
    def logits(self, obs: Tensor, prev_action: Tensor | None = None) -> Tensor:
        """Logits (B, A) after observing obs (B, d); ``prev_action`` (B,) int64, -1 for none."""
        B = self.batch_size
        assert self._steps is not None
        self._decision_t = self._steps
        self._steps = self._steps + 1
        if self.mode == "stream":
            return self.policy.step(obs, prev_action if self.policy.uses_prev_action else None)
        assert self._obs is not None and self._t is not None and self._prev is not None
        if not isinstance(obs, Tensor) or obs.shape != (B, self.policy.obs_dim):
            got = tuple(obs.shape) if isinstance(obs, Tensor) else type(obs).__name__
            raise ValueError(
                f"obs: expected a tensor shaped ({B}, {self.policy.obs_dim}), got {got}"
            )
        mask = window_mask(self._t, self.window)  # the window ending at this step
        obs_w = torch.cat([self._obs[:, 1:], obs[:, None].to(self._obs.dtype)], 1)
        self._obs = torch.where(mask[..., None], obs_w, 0.0)
        prev = self._prev.new_full((B,), -1) if prev_action is None else prev_action
        self._prev = torch.where(mask, torch.cat([self._prev[:, 1:], prev[:, None]], 1), -1)
        # Steps past L - 1 all give the same (full) mask; clamping keeps the counter bounded.
        self._t = torch.clamp(self._t + 1, max=self.window)
        prev_w = self._prev if self.policy.uses_prev_action else None
        self._last_window = (self._obs, mask, prev_w)
        return self.policy(self._obs, mask, prev_w)

    def features(self) -> dict[str, Tensor]:
        """The calibrator's features of the last decision: ``"t"`` (B,) (its step in the
        episode) and, for a DKF, ``logdet_P`` and ``trace_P`` (B,) of the filtered covariance
        its head acted on (:func:`kalmanbc.calibration.covariance_features`)."""
        if self._decision_t is None:
            raise ValueError("features: no decision yet; call logits, probabilities or act first")
        out = {STEP_FEATURE: self._decision_t}
        p = self.policy
        if isinstance(p, DKFPolicy):
            with torch.inference_mode():
                if self.mode == "stream":
                    assert p._state is not None
                    P = p._state_covariance(p._state)
                else:
                    assert self._last_window is not None
                    P = p.filter_window(*self._last_window).P_last
            B = self._decision_t.shape[0]
            P = P.expand(B, p.n, p.n)
            out.update(covariance_features(P, p.min_eigenvalue))
        return out

    def probabilities(self, obs: Tensor, prev_action: Tensor | None = None) -> Tensor:
        """Action probabilities (B, A) after observing obs (B, d): ``softmax`` of the logits
        divided by the calibrator's temperatures (the raw softmax without a calibrator)."""
        if self.policy.continuous:
            raise ValueError(
                "probabilities: a continuous policy has a density, not action probabilities; "
                "use act (its mean action or a draw)"
            )
        z = self.logits(obs, prev_action)
        if self.calibrator is not None:
            z = self.calibrator(z, self.features())
        return torch.softmax(z, dim=-1)

    def act_with_confidence(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """Greedy actions (B,) int64 and their calibrated probabilities (B,), the confidence a
        selective policy thresholds to abstain (the calibrator never changes the argmax)."""
        probs = self.probabilities(obs, self._last_action)
        conf, action = probs.max(-1)
        self._last_action = action
        return action, conf

    def act(self, obs: Tensor) -> Tensor:
        """Greedy actions (B,) int64 for obs (B, d); remembers them as the next previous action.
        A continuous policy's are ``(B, k)``: the squashed mean, or a draw with ``sample``."""
        if self.policy.continuous:
            with torch.inference_mode():
                return self._continuous_actions(self.logits(obs, None))
        action = self.logits(obs, self._last_action).argmax(-1)
        self._last_action = action
        return action


class VecDeployedPolicy:
    """A :class:`DeployedPolicy` behind the :class:`kalmanbc.core.rollout.VecPolicy` protocol of
    :func:`kalmanbc.data.run_episodes`.

    The runner keeps one window (or recurrent state) per slot of the vector environment, for all
    ``n_envs`` slots at once, so every step is ONE batched call ``(n_envs, L, d) -> (n_envs, A)``.
    ``reset_env(i, seed)`` marks slot ``i`` as starting an episode; the runner restarts the
    marked slots (``reset_where``) just before the next action. ``act(x (n, d), env_indices
    (n,))`` writes the active slots' observations, steps every slot and returns the active
    slots' greedy actions ``(n,) int64``; slots that have finished for good keep stepping on
    their last observation, and their actions are discarded by the rollout loop.
    """

    uses_state = False

    def __init__(
        self,
        policy: Policy,
        n_envs: int,
        mode: str | None = None,
        window: int | None = None,
        sample: bool = False,
        seed: int = 0,
        calibrator: ContinuousCalibrator | None = None,
    ) -> None:
        if mode is not None:
            check_choice("mode", mode, MODES)
        self.n_envs = check_positive_int("n_envs", n_envs)
        policy.eval()
        self.runner = DeployedPolicy(
            policy, mode=mode, window=window, sample=sample, seed=seed, calibrator=calibrator
        )
        self.runner.reset(self.n_envs)
        dtype = next(policy.parameters()).dtype
        self._obs = torch.zeros(self.n_envs, policy.obs_dim, dtype=dtype)
        self._restart = np.zeros(self.n_envs, dtype=bool)

    def reset_env(self, env_index: int, episode_seed: int) -> None:
        self._restart[env_index] = True
        if self.runner.sample:
            self.runner.seed_row(env_index, episode_seed)

    def act(self, x: np.ndarray, env_indices: Sequence[int]) -> np.ndarray:
        if self._restart.any():
            self.runner.reset_where(torch.from_numpy(self._restart.copy()))
            self._restart[:] = False
        idx = torch.as_tensor(np.asarray(env_indices, dtype=np.int64))
        self._obs[idx] = torch.as_tensor(np.asarray(x), dtype=self._obs.dtype)
        actions = self.runner.act(self._obs)
        return actions[idx].numpy()


#: Former names, kept as aliases for one release.
PolicyRunner = DeployedPolicy
RunnerPolicy = VecDeployedPolicy
