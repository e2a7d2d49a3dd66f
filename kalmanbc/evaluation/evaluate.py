"""Evaluate a trained policy offline (test dataset) and online (environment): ``kalmanbc evaluate``.

Offline. The policy predicts the expert's action at every step of the test episodes, from windows
of its training context length L cut and padded exactly as in training
(:class:`kalmanbc.data.WindowDataset`; with the previous actions for a policy with a control
input), through :func:`kalmanbc.training.predict`. The report (:func:`kalmanbc.calibration.metrics.
offline_report`) gives accuracy, ECE (15 equal-width bins ``(lo, hi]`` of the top-1 confidence),
NLL, Brier score and the AUROC of the top-1 confidence, raw and after temperature scaling: one
temperature ``T* = argmin_T NLL(z / T)`` fitted on the run's VALIDATION episodes (the training
dataset's episodes that training held out), never on the test set.

A continuous policy (a Box action space) gets the continuous report instead
(:mod:`kalmanbc.evaluation.continuous`: NLL, interval coverage, PIT calibration error, CRPS and
the squared error, raw and after the run's continuous calibrator), and acts online through that
calibrator.

Online. :func:`kalmanbc.evaluation.online.evaluate_online` in the environment and wrappers of the
training data (read from the dataset's metadata), or under a distribution shift: ``env_id``
replaces the environment, ``wrappers`` the whole wrapper spec, and ``physics``, ``noise`` and
``mask`` replace only their kind in it (:func:`kalmanbc.data.envs.shift_wrappers`), e.g. the
masked CartPole's policy on a pole twice as long with ``physics={"length": 1.0}``.

A target is a run directory (``kalmanbc train``'s output: ``best.pt`` is evaluated, the validation
episodes come from its ``config.json``) or a policy file (``best.pt``/``last.pt``; its run directory
is found through the file's metadata when it still exists, otherwise pass ``val_dataset``, whose
episodes all serve for the temperature).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kalmanbc._io import check_input_file
from kalmanbc.calibration.calibrators import Calibrator
from kalmanbc.calibration.continuous import ContinuousCalibrator, load_continuous_calibrator
from kalmanbc.calibration.metrics import negative_log_likelihood, offline_report
from kalmanbc.calibration.selection import CALIBRATOR_FILE, load_calibrator
from kalmanbc.core.rollout import ONLINE_SEED
from kalmanbc.data import Dataset, load_dataset
from kalmanbc.evaluation.confidence import (
    confidence_report,
    state_names,
    stored_calibrator_report,
    write_confidence_artifacts,
)
from kalmanbc.evaluation.continuous import evaluate_offline_continuous
from kalmanbc.evaluation.decisions import policy_decisions
from kalmanbc.evaluation.filter_diagnostics import (
    dataset_filter_traces,
    plot_filter_diagnostics,
    pooled_summary,
)
from kalmanbc.evaluation.online import (
    DEFAULT_EPISODES,
    environment_of,
    evaluate_online,
)
from kalmanbc.policies import DKFPolicy, Policy, load_policy, read_policy_file
from kalmanbc.policies.deployment import default_mode
from kalmanbc.training.offline_rl.fqe import FQEConfig, fqe
from kalmanbc.training.rundir import read_run_config

__all__ = [
    "Target",
    "critic_values",
    "evaluate",
    "evaluate_offline",
    "resolve_target",
    "window_logits",
]


@dataclass
class Target:
    """What :func:`resolve_target` found: the policy file, its run directory and the training
    dataset with the validation episode ids (``None`` where unknown)."""

    policy_path: Path
    run_dir: Path | None
    train_dataset: Path | None
    val_episodes: list[int] | None


def resolve_target(target: str | Path) -> Target:
    """A run directory (holding ``best.pt`` and ``config.json``) or a policy file."""
    path = Path(target)
    if path.is_dir():
        policy_path = path / "best.pt"
        if policy_path.is_symlink():  # a dangling link or a loop: say so, naming it
            check_input_file(policy_path, "policy")
        if not policy_path.is_file():
            raise FileNotFoundError(
                f"target {path} is a directory without best.pt: not a kalmanbc training run"
            )
        run_dir: Path | None = path
    elif path.is_file():
        policy_path = path
        meta = read_policy_file(path).get("metadata") or {}
        rd = meta.get("run_dir")  # relative to the policy file's folder (absolute in old files)
        rd_path = path.parent / rd if rd else None
        run_dir = rd_path if rd_path and (rd_path / "config.json").is_file() else None
        if run_dir is None and (path.parent / "config.json").is_file():
            run_dir = path.parent
    else:
        raise FileNotFoundError(f"target {path}: no such run directory or policy file")
    train_dataset, val_episodes = None, None
    if run_dir is not None:
        data = read_run_config(run_dir)["data"]
        if data.get("dataset"):
            train_dataset = run_dir / data["dataset"]  # relative to the run directory
            val_episodes = [int(e) for e in data.get("val_episode_ids") or []] or None
    return Target(policy_path, run_dir, train_dataset, val_episodes)


def window_logits(
    policy: Policy,
    ds: Dataset,
    episodes: Sequence[int] | np.ndarray | None = None,
    mode: str | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Logits ``(N, A)`` and expert actions ``(N,)`` at every step of ``episodes`` (default all)
    of ``ds``, the policy deployed as trained (or in ``mode``): from windows of its context
    length padded as in training, or streamed from each episode's first step."""
    d = policy_decisions(policy, ds, episodes, mode=mode)
    return d.logits.astype(np.float64), d.labels


def evaluate_offline(
    policy: Policy,
    test: Dataset,
    val: Dataset | None,
    val_episodes: Sequence[int] | np.ndarray | None = None,
    reliability_png: str | Path | None = None,
    title: str | None = None,
    mode: str | None = None,
    run_dir: str | Path | None = None,
    risk_coverage_png: str | Path | None = None,
    filter_png: str | Path | None = None,
    filter_episodes: int = 5,
    calibrator: Calibrator | None = None,
) -> dict[str, Any]:
    """Offline report of ``policy`` on every step of ``test``, calibrated on the
    ``val_episodes`` of ``val`` (default: all of them). The policy acts as deployed (``mode``,
    default: as trained; :func:`~kalmanbc.evaluation.decisions.policy_decisions`).

    ``raw``/``scaled``/``temperature``: the metrics raw and after the global temperature;
    ``confidence``: every calibrator fitted on the validation decisions, the chosen one, the
    risk-coverage curves and, for a latent policy on data with the true state, the linear probe
    (:func:`kalmanbc.evaluation.confidence.confidence_report`). Writes the chosen calibrator to
    ``run_dir/calibrator.json`` if ``run_dir`` is given, the reliability diagram (one panel per
    calibrator) to ``reliability_png``, the risk-coverage plot to ``risk_coverage_png`` and, for a
    DKF, the filter diagnostics of the first ``filter_episodes`` test episodes to ``filter_png``
    (:mod:`kalmanbc.evaluation.filter_diagnostics`). With ``val`` None, ``calibrator`` (read from
    a run directory's calibrator.json) is applied instead of fitting: ``temperature`` and
    ``scaled`` are then None and ``confidence`` holds ``raw`` and ``stored``."""
    if test.n_actions != policy.n_actions:
        raise ValueError(
            f"test dataset has {test.n_actions} actions, the policy {policy.n_actions}"
        )
    if filter_png is not None and not isinstance(policy, DKFPolicy):
        raise ValueError(
            f"filter_png: the filter diagnostics need a DKF policy, got a {policy.kind} policy"
        )
    if val is None and calibrator is None:
        raise ValueError("val: expected validation data or a stored calibrator, got neither")
    test_d = policy_decisions(policy, test, mode=mode)
    if val is None:
        assert calibrator is not None
        report = offline_report(test_d.logits.astype(np.float64), test_d.labels)
        report["mode"] = test_d.mode
        report["validation"] = None
        report["confidence"] = stored_calibrator_report(calibrator, test_d)
        written = write_confidence_artifacts(
            report["confidence"],
            None,
            reliability_png=reliability_png,
            risk_coverage_png=risk_coverage_png,
            title=title,
        )
        report.update({f"{k}_png": v for k, v in written.items()})
        return report
    val_d = policy_decisions(policy, val, val_episodes, mode=mode)
    env_id = test.metadata.get("env_id") if isinstance(test.metadata, dict) else None
    names = None if test_d.state is None else state_names(env_id, test_d.state.shape[1])
    conf, selection = confidence_report(
        val_d, test_d, n_positions=int(policy.context_length), state_names=names
    )
    # The global temperature is the temperature calibrator's (one fit_temperature, not two).
    temperature = selection.calibrators["temperature"].temperature  # type: ignore[attr-defined]
    val_z, val_y = val_d.logits.astype(np.float64), val_d.labels
    report = offline_report(test_d.logits.astype(np.float64), test_d.labels, temperature)
    report["mode"] = val_d.mode
    report["validation"] = {
        "n": len(val_y),
        "episodes": int(val.n_episodes if val_episodes is None else len(val_episodes)),
        "nll_raw": negative_log_likelihood(val_z, val_y),
        "nll_scaled": negative_log_likelihood(val_z / temperature, val_y),
    }
    report["confidence"] = conf
    written = write_confidence_artifacts(
        conf,
        selection,
        run_dir=run_dir,
        reliability_png=reliability_png,
        risk_coverage_png=risk_coverage_png,
        title=title,
    )
    if "calibrator" in written:
        # Relative to the run directory, like every path a run records (it moves with the run).
        report["calibrator_json"] = os.path.relpath(written.pop("calibrator"), run_dir)
    report.update({f"{k}_png": v for k, v in written.items()})
    if filter_png is not None:
        traces = dataset_filter_traces(policy, test, max_episodes=filter_episodes)
        report["filter"] = pooled_summary(traces)
        obs_names = [f"z{j}" for j in range(policy.obs_dim)]
        plot_filter_diagnostics(filter_png, traces, obs_names, title=title)
        report["filter_png"] = str(filter_png)
    return report


def evaluate(
    target: str | Path,
    test_dataset: str | Path | None = None,
    val_dataset: str | Path | None = None,
    offline: bool = True,
    online: bool = True,
    n_episodes: int = DEFAULT_EPISODES,
    seed: int = ONLINE_SEED,
    mode: str | None = None,
    n_envs: int = 100,
    reliability_png: str | Path | None = None,
    progress: bool = False,
    env_id: str | None = None,
    wrappers: Sequence[dict[str, Any]] | None = None,
    physics: dict[str, float] | None = None,
    noise: float | Sequence[float] | None = None,
    mask: Sequence[int] | None = None,
    risk_coverage_png: str | Path | None = None,
    filter_png: str | Path | None = None,
    ope: FQEConfig | None = None,
    record: str | Path | None = None,
    command: str | None = None,
    sample_seed: int | None = None,
) -> dict[str, Any]:
    """Evaluate the run directory or policy file ``target`` (module docstring).

    ``sample_seed``: a continuous policy acts online with draws from its Gaussian, seeded by
    each episode's seed and this one, instead of its mean action (None, the default).

    ``record``: the online episodes are also written there as a dataset file
    (:func:`~kalmanbc.evaluation.online.evaluate_online`), for ``kalmanbc monitor``.

    With ``ope`` (a :class:`~kalmanbc.training.offline_rl.fqe.FQEConfig`), also fitted Q
    evaluation of the policy (``out["ope"]``) on held-out episodes: the test dataset's, else the
    run's validation episodes; the online report then carries the discounted return at the same
    γ, its like-for-like comparison. An offline RL run's own critic's values are reported in
    ``out["critic"]``.

    Offline, the calibrators are fitted on the validation data and the chosen one is written to
    the run directory's ``calibrator.json`` (when the run directory is known); without
    validation data, a ``calibrator.json`` of the run (or beside the policy file) is applied.

    Offline needs ``test_dataset``; the validation data come from the run (or ``val_dataset``).
    Online runs in the training data's environment and wrappers (the test dataset's if the
    training dataset is unknown), shifted by ``env_id``, ``wrappers``, ``physics``, ``noise`` and
    ``mask`` (module docstring); the online report's ``trained_on`` gives the unshifted
    environment. Returns ``{"target", "policy", "offline", "online", "warnings"}``.
    """
    from kalmanbc.data.envs import env_info, shift_wrappers, validate_wrappers

    if wrappers is not None:
        wrappers = validate_wrappers(wrappers)  # bad input fails before any work
    if not (offline or online):
        raise ValueError("offline and online are both off: nothing to evaluate")
    if record is not None and not online:
        raise ValueError("record: the episodes recorded are the online ones (online is off)")
    if offline and test_dataset is None:
        raise ValueError("test_dataset: offline evaluation needs a test dataset (--test FILE)")
    tgt = resolve_target(target)
    policy = load_policy(tgt.policy_path)
    reachable = tgt.train_dataset is not None and tgt.train_dataset.is_file()
    train_ds = load_dataset(tgt.train_dataset) if reachable else None
    train_meta = train_ds.metadata if train_ds is not None else None
    if val_dataset is not None:
        val_ds, val_eps = load_dataset(val_dataset), None
    else:
        val_ds, val_eps = train_ds, tgt.val_episodes
    test_ds = load_dataset(test_dataset) if test_dataset is not None else None
    if (offline and not policy.continuous) or ope is not None:
        # Accuracy, ECE, the calibrators and the critics score discrete actions (a continuous
        # policy's offline report is the continuous one, evaluation.continuous).
        needs = "offline evaluation (accuracy, NLL, ECE, calibrators, off-policy evaluation)"
        if ope is not None:
            needs = "off-policy evaluation (fitted Q evaluation)"
        val_file = val_dataset if val_dataset is not None else tgt.train_dataset
        for what, d in (
            (f"test_dataset {test_dataset}", test_ds),
            (f"val_dataset {val_file}", val_ds),
        ):
            if d is not None:
                d.require_discrete(what, needs)
    if ope is not None and test_ds is None and (val_ds is None or val_eps is None):
        raise ValueError(
            f"off-policy evaluation needs held-out episodes: {target} has no reachable training "
            "dataset with validation episodes; pass a test dataset (--test FILE)"
        )
    out: dict[str, Any] = {
        "target": str(target),
        "policy": {
            "path": str(tgt.policy_path),
            "kind": policy.kind,
            "config": policy.config,
            "context_length": int(policy.context_length),
        },
        "offline": None,
        "online": None,
        "ope": None,
        "critic": None,
        "warnings": [],
    }
    if online:
        # The online environment first: a bad shift (an unknown constant, a wrong id) fails
        # here, before the offline metrics are computed.
        meta = train_meta
        if meta is None and test_ds is not None:
            meta = test_ds.metadata
        if meta is None and (env_id is None or wrappers is None):
            raise ValueError(
                f"online evaluation needs the environment: {target}'s training dataset is not "
                "reachable; pass a test dataset (--test FILE) from the same environment, or "
                "the environment itself (--env and --wrappers)"
            )
        trained_on = environment_of(meta) if meta is not None else None
        base_env, base_wrappers = trained_on if trained_on is not None else (None, None)
        online_env = env_id if env_id is not None else base_env
        online_wrappers = shift_wrappers(
            wrappers if wrappers is not None else base_wrappers, physics, noise, mask
        )
        env_info(online_env, online_wrappers)
    # A continuous run's calibrator (kalmanbc train writes it): for the offline report and the
    # online actions (the calibrated draws and median).
    cont_cal = _stored_continuous_calibrator(tgt) if policy.continuous else None
    if offline and policy.continuous:
        assert test_ds is not None
        if train_meta is not None:
            env_train, env_test = environment_of(train_meta), environment_of(test_ds.metadata)
            if env_train != env_test:
                out["warnings"].append(
                    f"the test data come from {env_test}, the training data from {env_train}"
                )
        if cont_cal is None and val_ds is None:
            raise ValueError(
                f"no validation data for the continuous calibrator: {target} has no reachable "
                f"run directory with its training dataset and no {CALIBRATOR_FILE}; pass "
                "val_dataset (--val FILE)"
            )
        refit = val_dataset is not None or cont_cal is None
        out["offline"] = evaluate_offline_continuous(
            policy,
            test_ds,
            val_ds if refit else None,
            val_eps,
            calibrator=None if refit else cont_cal,
            run_dir=tgt.run_dir,
            pit_png=reliability_png,
            title=f"{policy.kind} on {test_dataset}",
            mode=mode,
        )
        out["offline"]["test_dataset"] = str(test_dataset)
        if refit and tgt.run_dir is not None:
            cont_cal = _stored_continuous_calibrator(tgt)
    elif offline:
        assert test_ds is not None
        stored = None
        if val_ds is None:
            where = [d / CALIBRATOR_FILE for d in (tgt.run_dir, tgt.policy_path.parent) if d]
            found = next((p for p in where if p.is_file() or p.is_symlink()), None)
            if found is None:
                raise ValueError(
                    f"no validation data for the calibrators: {target} has no reachable run "
                    f"directory with its training dataset and no {CALIBRATOR_FILE}; pass "
                    "val_dataset (--val FILE)"
                )
            stored = load_calibrator(found)
        if train_meta is not None:
            env_train, env_test = environment_of(train_meta), environment_of(test_ds.metadata)
            if env_train != env_test:
                out["warnings"].append(
                    f"the test data come from {env_test}, the training data from {env_train}"
                )
        out["offline"] = evaluate_offline(
            policy,
            test_ds,
            val_ds,
            val_eps,
            reliability_png=reliability_png,
            title=f"{policy.kind} on {test_dataset}",
            mode=mode,
            run_dir=tgt.run_dir,
            risk_coverage_png=risk_coverage_png,
            filter_png=filter_png,
            calibrator=stored,
        )
        out["offline"]["test_dataset"] = str(test_dataset)
    if online:
        out["online"] = evaluate_online(
            policy,
            online_env,
            online_wrappers,
            n_episodes=n_episodes,
            seed=seed,
            mode=mode,
            n_envs=n_envs,
            progress=progress,
            discount=None if ope is None else ope.gamma,
            record=record,
            command=command,
            sample=sample_seed is not None,
            sample_seed=0 if sample_seed is None else sample_seed,
            calibrator=cont_cal,
        )
        out["online"]["trained_on"] = (
            None if trained_on is None else {"env_id": base_env, "wrappers": base_wrappers}
        )
        out["online"]["shifted"] = trained_on is None or (online_env, online_wrappers) != (
            base_env,
            base_wrappers,
        )
    if ope is not None:
        held_out, eps, which = (
            (test_ds, None, "test") if test_ds is not None else (val_ds, val_eps, "validation")
        )
        out["ope"] = {**fqe(policy, held_out, eps, ope, mode=mode), "data": which}
    critic_path = tgt.run_dir / "critic.pt" if tgt.run_dir is not None else None
    if critic_path is not None and critic_path.is_file():
        held_out = test_ds if test_ds is not None else val_ds
        if held_out is not None:
            eps = None if test_ds is not None else val_eps
            out["critic"] = critic_values(load_policy(critic_path), policy, held_out, eps, mode)
    return out


def _stored_continuous_calibrator(tgt: Target) -> ContinuousCalibrator | None:
    """The continuous calibrator of the run (its ``calibrator.json``, or one beside the policy
    file), None where there is none."""
    where = [d / CALIBRATOR_FILE for d in (tgt.run_dir, tgt.policy_path.parent) if d]
    found = next((p for p in where if p.is_file() or p.is_symlink()), None)
    return None if found is None else load_continuous_calibrator(found)


def critic_values(
    critic: Policy,
    policy: Policy,
    ds: Dataset,
    episodes: Sequence[int] | np.ndarray | None = None,
    mode: str | None = None,
) -> dict[str, float]:
    """An offline RL run's own value estimates on ``episodes`` of ``ds``: the mean value of the
    episodes' first histories (IQL's V; CQL's Q at the policy's action) and the mean Q of the
    data's actions. These are the learner's beliefs, to read beside FQE's independent estimate
    and the online return (an over-estimating learner shows here)."""
    from kalmanbc.data.windows import episode_ids

    eps = episode_ids(ds, episodes)
    d = policy_decisions(critic, ds, eps, mode=mode if mode is not None else default_mode(policy))
    A = policy.n_actions
    values = d.logits
    first = d.t == 0
    if critic.n_actions == A + 1:  # IQL: Q for each action, then V
        v0 = values[first, A]
    else:
        greedy = policy_decisions(policy, ds, eps, mode=mode).logits.argmax(-1)
        v0 = values[first][np.arange(int(first.sum())), greedy[first]]
    q_data = values[np.arange(len(d)), d.labels]
    return {"initial_value": float(v0.mean()), "data_action_q": float(q_data.mean())}
