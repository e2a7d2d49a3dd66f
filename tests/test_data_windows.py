"""Windows: left padding, no episode crossing, streaming equals offline, split by episode."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from kalmanbc.core.windows import window_mask
from kalmanbc.data.dataset import synthetic_dataset
from kalmanbc.data.windows import WindowDataset, split_episodes


def test_window_mask_is_the_left_padding_rule() -> None:
    m = window_mask(np.array([0, 1, 3, 7]), 4)
    np.testing.assert_array_equal(
        m.astype(int), [[0, 0, 0, 1], [0, 0, 1, 1], [1, 1, 1, 1], [1, 1, 1, 1]]
    )
    with pytest.raises(ValueError, match="length: expected a positive int, got 0"):
        window_mask(np.array([0]), 0)


def test_windows_end_at_every_step_and_never_cross_episodes() -> None:
    lengths = [3, 6, 1, 4]
    ds = synthetic_dataset(lengths)
    L = 4
    w = WindowDataset(ds, L)
    assert len(w) == sum(lengths)
    obs, mask, action = w.get_batch(np.arange(len(w)))
    assert (obs.shape, mask.shape, action.shape) == ((14, L, 3), (14, L), (14,))
    assert obs.dtype == torch.float32 and mask.dtype == torch.bool and action.dtype == torch.int64
    assert bool(mask[:, -1].all())  # the last position is always real
    code = obs[..., 0].numpy()  # 1000 e + t + 1 at real positions
    ep, t = ds.episode, ds.step_in_episode()
    for i in range(len(w)):
        real = mask[i].numpy()
        expect = 1000 * ep[i] + np.arange(t[i] - L + 1, t[i] + 1) + 1
        np.testing.assert_array_equal(code[i][real], expect[real])
        assert real.sum() == min(t[i] + 1, L)
        np.testing.assert_array_equal(obs[i][~mask[i]].numpy(), 0.0)  # zero padding
        assert code[i][real].min() > 1000 * ep[i]  # nothing from the episode before
    np.testing.assert_array_equal(action.numpy(), ds.action)
    o, m, a = w[5]
    torch.testing.assert_close(o, obs[5])
    assert bool(torch.equal(m, mask[5])) and int(a) == int(action[5])


def test_split_is_by_episode_and_windows_respect_it() -> None:
    ds = synthetic_dataset([5] * 20 + [2, 9])
    train, val = split_episodes(ds, val_fraction=0.25, seed=3)
    assert len(val) == round(0.25 * 22) and len(train) + len(val) == 22
    assert not set(train) & set(val)
    assert sorted(set(train) | set(val)) == list(range(22))
    _, v2 = split_episodes(ds, 0.25, seed=3)
    np.testing.assert_array_equal(val, v2)
    assert not np.array_equal(val, split_episodes(ds, 0.25, seed=4)[1])
    # No window of the training set holds a step of a validation episode.
    wt = WindowDataset(ds, 4, episodes=train)
    obs, mask, _ = wt.get_batch(np.arange(len(wt)))
    episodes_seen = set((obs[..., 0][mask].numpy() - 1) // 1000)
    assert episodes_seen == set(train.tolist())
    assert len(wt) == int(ds.episode_lengths[train].sum())
    with pytest.raises(ValueError, match="val_fraction"):
        split_episodes(ds, 1.0)
    with pytest.raises(ValueError, match="episodes"):
        WindowDataset(ds, 4, episodes=[99])


def test_dataloader_batches_follow_the_contract() -> None:
    ds = synthetic_dataset([6, 6, 6])
    loader = DataLoader(
        WindowDataset(ds, 5), batch_size=4, shuffle=True, generator=torch.Generator().manual_seed(0)
    )
    obs, mask, action = next(iter(loader))
    assert obs.shape == (4, 5, 3) and mask.shape == (4, 5) and action.shape == (4,)
    assert mask.dtype == torch.bool and action.dtype == torch.int64
    assert bool(mask[:, -1].all())


def test_prev_action_windows_hold_the_action_before_each_step() -> None:
    ds = synthetic_dataset([4, 3], seed=2)
    L = 3
    *_, prev = WindowDataset(ds, L, prev_action=True).get_batch(np.arange(7))
    assert prev.shape == (7, L) and prev.dtype == torch.int64
    a = ds.action
    # Episode 0 (steps 0..3), episode 1 (global 4..6); -1 at padding and each first step.
    expect = np.array(
        [
            [-1, -1, -1],
            [-1, -1, a[0]],
            [-1, a[0], a[1]],
            [a[0], a[1], a[2]],
            [-1, -1, -1],
            [-1, -1, a[4]],
            [-1, a[4], a[5]],
        ]
    )
    np.testing.assert_array_equal(prev.numpy(), expect)
    item = WindowDataset(ds, L, prev_action=True)[3]
    assert len(item) == 4 and item[3].tolist() == expect[3].tolist()


def test_policy_runner_windows_equal_the_training_windows() -> None:
    """The deployment runner of the policies layer pads exactly like WindowDataset."""
    policies = pytest.importorskip("kalmanbc.policies")
    ds = synthetic_dataset([5, 2], obs_dim=3)
    L = 3
    offline = WindowDataset(ds, L).get_batch(np.arange(ds.n_transitions))
    policy = policies.make_policy("ff", obs_dim=3, n_actions=2)
    seen: list[tuple[torch.Tensor, torch.Tensor]] = []

    def capture(obs: torch.Tensor, mask: torch.Tensor, *rest: object) -> torch.Tensor:
        seen.append((obs.clone(), mask.clone()))
        return torch.zeros(obs.shape[0], 2)

    policy.forward = capture  # type: ignore[method-assign]
    runner = policies.DeployedPolicy(policy, mode="window", window=L)
    runner.reset(1)
    for i in range(ds.n_transitions):
        if i in ds.episode_starts.tolist() and i > 0:
            runner.reset_where(torch.tensor([True]))
        runner.logits(torch.from_numpy(ds.obs[i : i + 1]))
    for i, (o, m) in enumerate(seen):
        torch.testing.assert_close(o[0], offline[0][i])
        assert torch.equal(m[0], offline[1][i])
