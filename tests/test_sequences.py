"""Whole-episode training: EpisodeDataset, forward_sequence, fit over episodes with truncated
backpropagation, deployment as trained, and the per-decision data of policy_decisions."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from kalmanbc.data import Dataset, EpisodeDataset, WindowDataset, save_dataset
from kalmanbc.policies import DeployedPolicy, load_policy, make_policy
from kalmanbc.training import TrainConfig, fit, load_checkpoint, train_bc

POLICIES = [
    ("ff", {"hidden": 8}),
    ("lstm", {"hidden": 5, "window": 4}),
    ("dkf", {"latent_dim": 3, "window": 4, "dt": 0.02, "control": True}),
    (
        "dkf",
        {
            "latent_dim": 3,
            "window": 4,
            "dt": 0.02,
            "head_inputs": ["mean", "logvar", "prediction", "obs"],
            "head_hidden": 6,
            "zero_init": False,
        },
    ),
    ("dkf", {"latent_dim": 2, "window": 4, "dt": 0.02, "mode": "innovation", "zero_init": False}),
]


def _dataset(n_episodes: int = 12, seed: int = 0) -> Dataset:
    """Episodes of 5-30 steps; the action depends on the sign of a hidden velocity, so a
    recurrent policy can learn it from positions (the first entry) alone."""
    rng = np.random.default_rng(seed)
    lengths = rng.integers(5, 31, n_episodes)
    obs, act, state, ep = [], [], [], []
    for e, T in enumerate(lengths):
        v = rng.normal()
        pos = np.cumsum(np.full(T, v * 0.1)) + rng.normal(0, 0.01, T)
        s = np.stack([pos, np.full(T, v)], 1)
        obs.append(np.stack([pos, np.zeros(T), rng.normal(0, 0.1, T)], 1))
        act.append((s[:, 1] > 0).astype(np.int64))
        state.append(np.concatenate([s, np.zeros((T, 1))], 1))
        ep.append(np.full(T, e))
    obs_a = np.concatenate(obs).astype(np.float32)
    N = len(obs_a)
    done = np.zeros(N, bool)
    done[np.cumsum(lengths) - 1] = True
    return Dataset(
        obs=obs_a,
        action=np.concatenate(act),
        reward=np.ones(N, np.float32),
        next_obs=obs_a,
        terminated=np.zeros(N, bool),
        truncated=done,
        episode=np.concatenate(ep),
        state=np.concatenate(state).astype(np.float32),
        metadata={"env_id": "Synthetic-v0", "dt": 0.02},
    )


def test_episode_dataset_is_right_padded_and_aligned_with_windows() -> None:
    ds = _dataset()
    eps = [1, 3, 4, 7]
    items = EpisodeDataset(ds, eps, prev_action=True)
    assert len(items) == 4 and items.n_steps == int(ds.episode_lengths[eps].sum())
    obs, mask, action, prev = items.get_batch([0, 1, 2, 3])
    T = int(ds.episode_lengths[eps].max())
    assert obs.shape == (4, T, 3) and mask.shape == action.shape == prev.shape == (4, T)
    assert (mask.sum(1).numpy() == ds.episode_lengths[eps]).all()
    assert bool(mask[:, 0].all()) and (prev[:, 0] == -1).all()
    assert float(obs[~mask].abs().sum()) == 0.0 and int(prev[~mask].max()) == -1
    # The same decisions as the windows over the same episodes, in the same order.
    w_obs, _, w_action, w_prev = WindowDataset(ds, 4, episodes=eps, prev_action=True).get_batch(
        np.arange(items.n_steps)
    )
    assert torch.equal(action[mask], w_action)
    assert torch.equal(obs[mask], w_obs[:, -1])
    assert torch.equal(prev[mask], w_prev[:, -1])
    one = items[2]
    assert one[0].shape == (int(ds.episode_lengths[4]), 3)
    with pytest.raises(ValueError, match="episodes"):
        EpisodeDataset(ds, [99])
    with pytest.raises(IndexError):
        items.get_batch([4])


@pytest.mark.parametrize(("name", "kwargs"), POLICIES)
def test_forward_sequence_equals_streaming_in_chunks(name, kwargs) -> None:
    policy = make_policy(name, 3, 2, **kwargs).double()
    g = torch.Generator().manual_seed(1)
    B, T = 3, 11
    obs = torch.randn(B, T, 3, generator=g, dtype=torch.float64)
    prev = torch.randint(0, 2, (B, T), generator=g)
    prev[:, 0] = -1
    pa = prev if policy.uses_prev_action else None
    with torch.no_grad():
        policy.reset(B)
        ref = torch.stack(
            [policy.step(obs[:, j], None if pa is None else pa[:, j]) for j in range(T)], 1
        )
    logits, state = policy.forward_sequence(obs, pa)
    torch.testing.assert_close(logits, ref, rtol=1e-10, atol=1e-12)
    assert int(state["steps"][0]) == T
    # In two chunks with the state carried: the same logits.
    first, s1 = policy.forward_sequence(obs[:, :4], None if pa is None else pa[:, :4])
    s1 = {k: v.detach() for k, v in s1.items()}
    second, _ = policy.forward_sequence(obs[:, 4:], None if pa is None else pa[:, 4:], s1)
    torch.testing.assert_close(torch.cat([first, second], 1), ref, rtol=1e-10, atol=1e-12)
    logits.square().sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.parameters())


def test_forward_sequence_checks_its_input() -> None:
    policy = make_policy("dkf", 3, 2, dt=0.02, latent_dim=2, control=True)
    with pytest.raises(ValueError, match=r"obs: expected a tensor shaped \(B, T, 3\)"):
        policy.forward_sequence(torch.zeros(4, 3))
    with pytest.raises(ValueError, match="prev_action"):
        policy.forward_sequence(torch.zeros(2, 5, 3))


class CrashAfterBatches:
    """An episode dataset that raises on its ``n``-th batch: a crash in the middle of an epoch."""

    class Crash(Exception):
        pass

    def __init__(self, inner: EpisodeDataset, n: int) -> None:
        self.inner, self.left = inner, n

    def __len__(self) -> int:
        return len(self.inner)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, ...]:
        return self.inner[i]

    def get_batch(self, idx: np.ndarray) -> tuple[torch.Tensor, ...]:
        self.left -= 1
        if self.left < 0:
            raise CrashAfterBatches.Crash
        return self.inner.get_batch(idx)


DKF_ARGS = {
    "latent_dim": 2,
    "window": 4,
    "dt": 0.02,
    "head_inputs": ["mean", "obs"],
    "control": False,
}


@pytest.mark.slow
def test_fit_on_episodes_learns_and_resumes_exactly(tmp_path: Path) -> None:
    ds = _dataset(24)
    tr, va = EpisodeDataset(ds, range(18)), EpisodeDataset(ds, range(18, 24))
    cfg = TrainConfig(
        lr=3e-2, batch_size=4, epochs=3, patience=None, checkpoint_every=2, unit="episode", tbptt=8
    )
    ref = make_policy("dkf", 3, 2, **DKF_ARGS)
    ref_res = fit(ref, tr, va, cfg, tmp_path / "ref", progress=False)
    assert ref_res.best["val_accuracy"] > 0.8  # the velocity's sign from positions alone
    # One epoch is 5 batches, 18 episodes of up to 30 steps: several TBPTT chunks per batch.
    with pytest.raises(CrashAfterBatches.Crash):
        fit(
            make_policy("dkf", 3, 2, **DKF_ARGS),
            CrashAfterBatches(tr, 1 + 5 + 3),  # the check, epoch 0, three batches of epoch 1
            va,
            cfg,
            tmp_path / "run",
            progress=False,
        )
    ck = load_checkpoint(tmp_path / "run")
    assert (ck["epoch"], ck["batch"]) == (1, 2)
    policy = make_policy("dkf", 3, 2, **DKF_ARGS)
    fit(policy, tr, va, cfg, tmp_path / "run", resume=True, progress=False)
    for k, v in ref.state_dict().items():
        assert torch.equal(policy.state_dict()[k], v), k


def test_tbptt_chunks_are_optimizer_steps(tmp_path: Path) -> None:
    """An episode batch is one optimizer step per TBPTT chunk of its padded length, one step
    without truncation: counted on the optimizer itself (a global step hook), so a TBPTT that
    stopped splitting, or split at another length, fails."""
    from torch.optim.optimizer import register_optimizer_step_post_hook

    ds = _dataset(8)
    tr, va = EpisodeDataset(ds, range(6)), EpisodeDataset(ds, range(6, 8))
    longest = int(ds.episode_lengths[:6].max())  # the batch's padded length
    assert longest > 8  # several chunks of 4
    steps: list[object] = []
    handle = register_optimizer_step_post_hook(lambda opt, *_: steps.append(opt))
    try:
        for tbptt in (None, 4):
            steps.clear()
            # one epoch of one batch: all 6 training episodes
            cfg = TrainConfig(
                lr=1e-2, batch_size=6, epochs=1, patience=None, unit="episode", tbptt=tbptt
            )
            policy = make_policy("lstm", 3, 2, hidden=4, window=4)
            res = fit(policy, tr, va, cfg, tmp_path / str(tbptt), progress=False)
            expected = 1 if tbptt is None else math.ceil(longest / tbptt)
            assert len(steps) == expected, (tbptt, len(steps), expected)
            assert len({id(o) for o in steps}) == 1  # fit's one optimizer
            assert res.epochs_run == 1
    finally:
        handle.remove()


def test_train_bc_on_episodes_deploys_streaming(tmp_path: Path) -> None:
    from kalmanbc.evaluation.decisions import policy_decisions

    ds = _dataset(20)
    path = tmp_path / "d.npz"
    save_dataset(ds, path)
    cfg = TrainConfig(lr=3e-2, batch_size=4, epochs=2, patience=None, unit="episode", tbptt=10)
    train_bc(path, "dkf", tmp_path / "run", cfg, policy_args=DKF_ARGS, progress=False)
    policy = load_policy(tmp_path / "run" / "best.pt")
    assert policy.metadata["deployment"] == "stream"
    runner = DeployedPolicy(policy)
    assert runner.describe()["mode"] == "stream"
    # Offline decisions in stream mode are what the runner computes step by step online.
    d = policy_decisions(policy, ds, [0, 5])
    assert d.mode == "stream" and len(d) == int(ds.episode_lengths[[0, 5]].sum())
    for e in (0, 5):
        rows = np.flatnonzero(d.episode == e)
        assert (d.t[rows] == np.arange(len(rows))).all()
        runner.reset(1)
        steps = np.flatnonzero(ds.episode == e)
        online = torch.cat([runner.logits(torch.from_numpy(ds.obs[s : s + 1])) for s in steps])
        np.testing.assert_allclose(d.logits[rows], online.numpy(), rtol=1e-5, atol=1e-6)
    assert set(d.uncertainty) == {"logdet_P", "trace_P"}
    assert d.latent is not None and d.latent.shape == (len(d), 2)
    assert d.state is not None and d.state.shape == (len(d), 3)
    # A window-trained view of the same policy: the same decisions, other logits.
    w = policy_decisions(policy, ds, [0, 5], mode="window")
    assert (w.labels == d.labels).all() and (w.t == d.t).all()
    early = d.t < 4  # within the window both modes see the whole history
    np.testing.assert_allclose(w.logits[early], d.logits[early], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="mode"):
        policy_decisions(policy, ds, mode="batch")


def test_policy_decisions_lstm_latent_is_its_hidden_state() -> None:
    from kalmanbc.evaluation.decisions import policy_decisions

    ds = _dataset(6)
    policy = make_policy("lstm", 3, 2, hidden=5, window=4)
    for mode in ("window", "stream"):
        d = policy_decisions(policy, ds, mode=mode)
        assert d.latent is not None and d.latent.shape == (ds.n_transitions, 5)
        head = policy.head(torch.from_numpy(d.latent)).detach().numpy()
        np.testing.assert_allclose(head, d.logits, rtol=1e-5, atol=1e-6)
        assert d.uncertainty == {}


def test_dkf_identification_term_is_its_negative_log_likelihood() -> None:
    kwargs = {"latent_dim": 3, "window": 4, "dt": 0.02, "control": True, "nll_weight": 0.5}
    policy = make_policy("dkf", 3, 2, **kwargs).double()
    g = torch.Generator().manual_seed(2)
    obs = torch.randn(2, 7, 3, generator=g, dtype=torch.float64)
    prev = torch.randint(-1, 2, (2, 7), generator=g)
    logits, _, aux = policy.forward_sequence_aux(obs, prev)
    w = policy.filter_sequence(obs, prev)
    assert aux is not None
    torch.testing.assert_close(aux, -0.5 / 3 * w.log_likelihoods)
    torch.testing.assert_close(logits, policy.forward_sequence(obs, prev)[0])
    # Without the weight there is no term, and the other policies have none.
    assert make_policy("dkf", 3, 2, dt=0.02).forward_sequence_aux(obs.float())[2] is None
    assert make_policy("lstm", 3, 2).forward_sequence_aux(obs.float())[2] is None
    with pytest.raises(ValueError, match="nll_weight"):
        make_policy("dkf", 3, 2, dt=0.02, nll_weight=-1.0)
    with pytest.raises(ValueError, match="nll_weight: needs mode='autonomous'"):
        make_policy("dkf", 3, 2, dt=0.02, nll_weight=1.0, mode="innovation")


def test_identification_term_changes_training_and_improves_the_likelihood(tmp_path: Path) -> None:
    ds = _dataset(16)
    tr, va = EpisodeDataset(ds, range(12)), EpisodeDataset(ds, range(12, 16))
    cfg = TrainConfig(lr=3e-2, batch_size=4, epochs=2, patience=None, unit="episode")
    lls = {}
    for weight in (0.0, 1.0):
        policy = make_policy("dkf", 3, 2, **DKF_ARGS, nll_weight=weight)
        fit(policy, tr, va, cfg, tmp_path / str(weight), progress=False)
        obs = va.get_batch(np.arange(len(va)))[0]
        mask = va.get_batch(np.arange(len(va)))[1]
        with torch.no_grad():
            lls[weight] = float(policy.filter_sequence(obs).log_likelihoods[mask].mean())
    assert lls[1.0] > lls[0.0]


def test_dkf_defaults_are_derived_from_the_dataset(tmp_path: Path) -> None:
    from kalmanbc.training.run import build_policy, dataset_defaults

    ds = _dataset(12)  # obs_dim 3, episodes of 5-30 steps, dt 0.02
    rule = dataset_defaults("dkf", ds)
    median = int(np.median(ds.episode_lengths))
    assert rule["dt"] == 0.02 and rule["latent_dim"] == 12 and rule["control"] is True
    assert rule["window"] == min(16, max(2, median // 4))
    assert dataset_defaults("lstm", ds) == {} and dataset_defaults("ff", ds) == {}
    policy = build_policy("dkf", ds, {})
    assert (policy.n, policy.window, policy.uses_prev_action) == (12, rule["window"], True)
    assert policy.config["head_inputs"] == ["mean", "prediction", "obs"]
    assert policy.config["head_hidden"] == 64 and policy.config["head_residual"] is True
    # What the user gives wins; a head given without the residual flag is that head alone.
    given = build_policy("dkf", ds, {"latent_dim": 5, "control": False})
    assert given.n == 5 and not given.uses_prev_action
    linear = build_policy("dkf", ds, {"head_hidden": 0})
    assert linear.config["head_hidden"] == 0 and linear.config["head_residual"] is False
    assert isinstance(linear.head, torch.nn.Linear)
    no_dt = _dataset(12)
    no_dt.metadata = {"env_id": "Synthetic-v0"}
    with pytest.raises(ValueError, match="no time step dt"):
        dataset_defaults("dkf", no_dt)
