"""Offline RL: the targets by hand, a tabular case only a value learner solves, the two transition
layouts, determinism and exact resume, FQE against a known value, and the refusal of bad data."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch import nn

from kalmanbc.data import Dataset, WindowDataset, load_dataset, save_dataset, synthetic_dataset
from kalmanbc.data.transitions import EpisodeTransitions, TransitionWindows, iter_batches
from kalmanbc.policies import FFPolicy, make_policy
from kalmanbc.training.offline_rl import (
    CQLConfig,
    IQLConfig,
    OfflineRLConfig,
    _passes,
    train_offline,
)
from kalmanbc.training.offline_rl.fqe import FQEConfig, discounted_returns, fqe
from kalmanbc.training.offline_rl.targets import (
    awr_weights,
    cql_penalty,
    expectile_loss,
    td_target,
)

GAMMA = 0.9


# --------------------------------------------------------------------------- the chain
def chain_dataset(n_episodes: int = 300, p_go: float = 0.3, seed: int = 0) -> Dataset:
    """A three-state chain, observed one-hot. At state s, action 0 ("stop") ends the episode
    with reward 1 (terminated); action 1 ("go") moves to s + 1 with reward 0, and at the last
    state ends it with reward 10 (terminated). The behaviour policy stops with probability
    1 - p_go, so the data's majority action is the worse one: always going is worth
    10 γ² = 8.1 from the start, stopping 1."""
    rng = np.random.default_rng(seed)
    eye = np.eye(3, dtype=np.float32)
    obs, act, rew, nxt, term, trunc, ep = [], [], [], [], [], [], []
    for e in range(n_episodes):
        s = 0
        while True:
            a = int(rng.random() < p_go)
            obs.append(eye[s])
            act.append(a)
            ep.append(e)
            trunc.append(False)
            if a == 0:
                rew.append(1.0), nxt.append(eye[s]), term.append(True)
                break
            if s == 2:
                rew.append(10.0), nxt.append(eye[s]), term.append(True)
                break
            rew.append(0.0), nxt.append(eye[s + 1]), term.append(False)
            s += 1
    return Dataset(
        obs=np.array(obs),
        action=np.array(act),
        reward=np.array(rew),
        next_obs=np.array(nxt),
        terminated=np.array(term),
        truncated=np.array(trunc),
        episode=np.array(ep),
        metadata={"env_id": "Synthetic", "obs_dim": 3, "n_actions": 2},
    )


def test_td_target_stops_at_terminal_steps_and_bootstraps_truncated_ones() -> None:
    # Three transitions of the chain: s0 -go-> s1 (0), s1 -go-> s2 truncated (0), s2 -go-> end.
    reward = torch.tensor([0.0, 0.0, 10.0])
    terminated = torch.tensor([False, False, True])  # the truncated one is not terminal
    v_next = torch.tensor([5.0, 7.0, 123.0], requires_grad=True)
    y = td_target(reward, terminated, v_next, GAMMA)
    torch.testing.assert_close(y, torch.tensor([4.5, 6.3, 10.0]))
    assert not y.requires_grad  # a target is a constant


def test_expectile_loss_by_hand() -> None:
    diff = torch.tensor([2.0, -1.0, 0.5])
    # weights 0.7, 0.3, 0.7 on the squares 4, 1, 0.25
    expected = (0.7 * 4 + 0.3 * 1 + 0.7 * 0.25) / 3
    assert expectile_loss(diff, 0.7).item() == pytest.approx(expected)
    # τ = 0.5 is half the mean square; the minimiser over a constant V is the mean
    assert expectile_loss(diff, 0.5).item() == pytest.approx(0.5 * float(diff.square().mean()))
    q = torch.tensor([0.0, 1.0, 2.0, 10.0])
    v = torch.zeros((), requires_grad=True)
    opt = torch.optim.SGD([v], lr=0.5)
    for _ in range(500):
        opt.zero_grad()
        expectile_loss(q - v, 0.9).backward()
        opt.step()
    assert q.mean() < v.item() < q.max()  # an upper expectile: above the mean, below the max


def test_cql_penalty_value_and_gradient_by_hand() -> None:
    q = torch.tensor([[1.0, 2.0, 0.0], [0.0, 0.0, 0.0]], requires_grad=True)
    a = torch.tensor([1, 0])
    value = cql_penalty(q, a)
    lse0 = float(np.log(np.exp(1) + np.exp(2) + 1))
    lse1 = float(np.log(3))
    assert value.item() == pytest.approx(((lse0 - 2.0) + (lse1 - 0.0)) / 2)
    value.backward()
    onehot = torch.nn.functional.one_hot(a, 3).float()
    torch.testing.assert_close(q.grad, (torch.softmax(q.detach(), -1) - onehot) / 2)


def test_awr_weights_are_clipped_exponentials() -> None:
    adv = torch.tensor([-1.0, 0.0, 2.0, 10.0])
    w = awr_weights(adv, beta=1.0, max_weight=5.0)
    torch.testing.assert_close(w, torch.tensor([np.exp(-1.0), 1.0, 5.0, 5.0]).float())


def _greedy_on_chain(policy: nn.Module) -> list[int]:
    obs = torch.eye(3)[:, None, :]
    with torch.no_grad():
        return policy(obs, torch.ones(3, 1, dtype=torch.bool)).argmax(-1).tolist()


@pytest.mark.slow
@pytest.mark.parametrize(
    "algo, cfg",
    [
        ("cql", CQLConfig(alpha=0.1, gamma=GAMMA, steps=1500, batch_size=64, lr=3e-3, tau=0.05)),
        (
            "iql",
            IQLConfig(expectile=0.9, gamma=GAMMA, steps=1500, batch_size=64, lr=3e-3, tau=0.05),
        ),
    ],
)
def test_value_learners_recover_the_optimal_policy_from_worse_data(tmp_path, algo, cfg) -> None:
    from kalmanbc.training import TrainConfig, train_bc

    path = tmp_path / "chain.npz"
    save_dataset(chain_dataset(), path)
    ds = load_dataset(path)
    assert ds.action.mean() < 0.4  # the data mostly stops
    train_offline(path, algo, "ff", tmp_path / algo, cfg, hidden=32, progress=False)
    from kalmanbc.policies import load_policy

    learned = load_policy(tmp_path / algo / "best.pt")
    assert _greedy_on_chain(learned) == [1, 1, 1]  # always go: 8.1 against 1
    bc = train_bc(
        path,
        "ff",
        tmp_path / "bc",
        TrainConfig(epochs=3, patience=None),
        hidden=32,
        progress=False,
    )
    assert bc.best_epoch >= 0
    clone = load_policy(tmp_path / "bc" / "best.pt")
    assert _greedy_on_chain(clone) == [0, 0, 0]  # the clone copies the data: stop


@pytest.mark.slow
def test_cql_values_on_the_chain_match_the_optimal_q() -> None:
    # With a tiny penalty CQL's Q approaches Q*: Q*(s2, go) = 10, Q*(s1, go) = 9, Q*(s0, go) = 8.1,
    # Q*(s, stop) = 1.
    from kalmanbc.training.offline_rl import make_learner

    ds = chain_dataset(400)
    cfg = CQLConfig(alpha=0.0, gamma=GAMMA, steps=1000, batch_size=64, lr=3e-3, tau=0.1)
    learner = make_learner("cql", "ff", ds, {"hidden": 32}, cfg)
    items = TransitionWindows(ds, 1)
    for s in range(cfg.steps):
        g = torch.Generator().manual_seed(s)
        learner.update(items.get_batch(torch.randint(len(items), (64,), generator=g).numpy()))
    with torch.no_grad():
        q = learner.q(torch.eye(3)[:, None, :], torch.ones(3, 1, dtype=torch.bool))
    np.testing.assert_allclose(q[:, 1].numpy(), [8.1, 9.0, 10.0], atol=0.3)
    np.testing.assert_allclose(q[:, 0].numpy(), [1.0, 1.0, 1.0], atol=0.3)


# --------------------------------------------------------------------------- transitions
def test_transition_windows_are_the_policy_windows_at_t_and_t_plus_one() -> None:
    ds = synthetic_dataset([5, 3, 7], obs_dim=2, n_actions=3, seed=1)
    L = 3
    tw = TransitionWindows(ds, L, prev_action=True)
    wd = WindowDataset(ds, L, prev_action=True)
    idx = np.arange(len(tw))
    b = tw.get_batch(idx)
    obs_t, mask_t, act_t, prev_t = wd.get_batch(idx)
    torch.testing.assert_close(b.obs[:, :L], obs_t)
    assert torch.equal(b.mask[:, :L], mask_t) and torch.equal(b.action, act_t)
    assert torch.equal(b.prev_action[:, :L], prev_t)
    # the successor window: within an episode the next step's window; at its end next_obs
    last = np.r_[ds.episode[1:] != ds.episode[:-1], True]
    inner = np.flatnonzero(~last)
    obs_n, mask_n, _, prev_n = wd.get_batch(inner + 1)
    torch.testing.assert_close(b.obs[inner, 1:], obs_n)
    assert torch.equal(b.mask[inner, 1:], mask_n) and torch.equal(b.prev_action[inner, 1:], prev_n)
    ends = np.flatnonzero(last)
    torch.testing.assert_close(b.obs[ends, -1], torch.from_numpy(ds.next_obs[ends]))
    assert torch.equal(b.prev_action[ends, -1], torch.from_numpy(ds.action[ends]))
    assert torch.equal(b.terminated, torch.from_numpy(ds.terminated))


def test_iter_batches_gives_every_item_once_in_order_sized_by_transitions() -> None:
    ds = synthetic_dataset([5, 3, 7, 2, 4], obs_dim=2, n_actions=3, seed=4)
    tw = TransitionWindows(ds, 3)
    windows = list(iter_batches(tw, 6))
    assert [b.action.shape[0] for b in windows] == [6, 6, 6, 3]
    assert torch.equal(torch.cat([b.action for b in windows]), torch.from_numpy(ds.action))
    et = EpisodeTransitions(ds)
    # 300 transitions' worth of windows is two whole episodes a batch
    episodes = list(iter_batches(et, 300))
    assert [b.obs.shape[0] for b in episodes] == [2, 2, 1]
    assert [b.obs.shape[0] for b in iter_batches(et, 1)] == [1] * 5
    flat = torch.cat([b.action[b.valid] for b in episodes])
    assert torch.equal(flat, torch.from_numpy(ds.action))
    with pytest.raises(ValueError, match="size: expected a positive"):
        next(iter_batches(tw, 0))


def test_episode_transitions_flatten_to_the_window_transitions_and_stream_like_step() -> None:
    ds = synthetic_dataset([5, 3, 7], obs_dim=2, n_actions=3, seed=2)
    et = EpisodeTransitions(ds, prev_action=True)
    b = et.get_batch(np.arange(3))
    action, reward, terminated = _passes.flat(b)
    assert torch.equal(action, torch.from_numpy(ds.action))
    torch.testing.assert_close(reward, torch.from_numpy(ds.reward))
    assert torch.equal(terminated, torch.from_numpy(ds.terminated))
    # An LSTM's values at h_t and h_{t+1} from one pass equal stepping each episode through
    # its observations and final next_obs.
    net = make_policy("lstm", 2, 3, hidden=8, window=4)
    now, after, _ = _passes.outputs(net, b)
    rows_now, rows_after = [], []
    for e in range(3):
        sl = slice(ds.episode_starts[e], ds.episode_starts[e] + ds.episode_lengths[e])
        seq = np.concatenate([ds.obs[sl], ds.next_obs[sl][-1:]])
        with torch.no_grad():
            z, _ = net.forward_sequence(torch.from_numpy(seq)[None])
        rows_now.append(z[0, :-1])
        rows_after.append(z[0, 1:])
    torch.testing.assert_close(now.detach(), torch.cat(rows_now))
    torch.testing.assert_close(after.detach(), torch.cat(rows_after))


# --------------------------------------------------------------------------- runs
def _chain_file(tmp_path) -> object:
    path = tmp_path / "chain.npz"
    save_dataset(chain_dataset(120), path)
    return path


def _weights(path) -> dict[str, torch.Tensor]:
    return torch.load(path, weights_only=False)["state_dict"]


@pytest.mark.parametrize("algo", ["cql", "iql"])
def test_runs_are_deterministic_and_resume_exactly(tmp_path, algo, monkeypatch) -> None:
    path = _chain_file(tmp_path)
    cfg = OfflineRLConfig.from_dict(
        {"algo": algo, "steps": 60, "batch_size": 16, "eval_every": 20, "checkpoint_every": 20}
    )
    a = train_offline(path, algo, "ff", tmp_path / "a", cfg, hidden=16, progress=False)
    train_offline(path, algo, "ff", tmp_path / "b", cfg, hidden=16, progress=False)
    for k, v in _weights(tmp_path / "a" / "best.pt").items():
        assert torch.equal(v, _weights(tmp_path / "b" / "best.pt")[k]), k
    assert len(a.history) == 3 and a.history[-1]["step"] == 60

    # Interrupted at step 45 (the last checkpoint at 40), then resumed: the same weights.
    from kalmanbc.training.offline_rl import cql, iql

    module = cql.CQL if algo == "cql" else iql.IQL
    original = module.update
    calls = {"n": 0}

    def dying(self, batch):
        calls["n"] += 1
        if calls["n"] == 46:
            raise KeyboardInterrupt
        return original(self, batch)

    monkeypatch.setattr(module, "update", dying)
    with pytest.raises(KeyboardInterrupt):
        train_offline(path, algo, "ff", tmp_path / "c", cfg, hidden=16, progress=False)
    monkeypatch.setattr(module, "update", original)
    from kalmanbc.training.offline_rl import resume_offline

    resumed = resume_offline(tmp_path / "c", progress=False)
    for k, v in _weights(tmp_path / "a" / "best.pt").items():
        assert torch.equal(v, _weights(tmp_path / "c" / "best.pt")[k]), k
    assert [r["step"] for r in resumed.history] == [20, 40, 60]
    config = json.loads((tmp_path / "c" / "config.json").read_text())
    assert config["train"]["algo"] == algo and config["data"]["algo"] == algo
    assert (tmp_path / "c" / "critic.pt").is_file()


def test_recurrent_encoders_train_in_both_units(tmp_path) -> None:
    ds = synthetic_dataset([12] * 10, obs_dim=2, n_actions=2, seed=3)
    ds.obs[:, 0] = ds.obs[:, 0] / 1000.0  # the synthetic step counter, brought to scale
    ds.metadata["dt"] = 0.05
    path = tmp_path / "syn.npz"
    save_dataset(ds, path)
    for policy, args in (("lstm", {"hidden": 8}), ("dkf", {"latent_dim": 4, "window": 4})):
        for unit in ("window", "episode"):
            cfg = IQLConfig(steps=4, batch_size=4, eval_every=2, checkpoint_every=2, unit=unit)
            run = tmp_path / f"{policy}-{unit}"
            r = train_offline(path, "iql", policy, run, cfg, policy_args=args, progress=False)
            assert np.isfinite(r.final["val_q_loss"])
            from kalmanbc.policies import load_policy

            deployed = load_policy(run / "best.pt")
            assert deployed.metadata["deployment"] == ("stream" if unit == "episode" else "window")
            assert deployed.n_actions == 2
            assert load_policy(run / "critic.pt").n_actions == 3  # Q for each action, then V


# --------------------------------------------------------------------------- FQE
@pytest.mark.slow
def test_fqe_estimates_a_known_policy_value_on_the_chain() -> None:
    ds = chain_dataset(400, p_go=0.5)
    go = FFPolicy(3, 2, hidden=4, seed=0)
    with torch.no_grad():
        for p in go.parameters():
            p.zero_()
        go.net[-1].bias.copy_(torch.tensor([0.0, 1.0]))  # always "go": worth 10 γ² = 8.1
    out = fqe(
        go,
        ds,
        config=FQEConfig(
            gamma=GAMMA, steps=500, batch_size=64, hidden=32, frame_stack=1, n_fits=2, tau=0.1
        ),
    )
    assert out["estimate"] == pytest.approx(8.1, abs=0.4)
    lo, hi = out["interval"]
    assert lo <= out["estimate"] <= hi
    stop = FFPolicy(3, 2, hidden=4, seed=0)
    with torch.no_grad():
        for p in stop.parameters():
            p.zero_()
        stop.net[-1].bias.copy_(torch.tensor([1.0, 0.0]))
    assert fqe(
        stop, ds, config=FQEConfig(gamma=GAMMA, steps=500, frame_stack=1, n_fits=1, tau=0.1)
    )["estimate"] == pytest.approx(1.0, abs=0.2)


def test_discounted_returns_by_hand() -> None:
    out = discounted_returns([np.array([1.0, 1.0, 1.0]), np.array([0.0, 10.0])], 0.5)
    np.testing.assert_allclose(out, [1.75, 5.0])


# --------------------------------------------------------------------------- bad data
def _cli(argv: list[str], capsys) -> tuple[int, str]:
    from kalmanbc.cli import main

    code = main(argv)
    return code, capsys.readouterr().err


def test_bad_datasets_are_one_line_errors_naming_the_file_and_step(tmp_path, capsys) -> None:
    ds = chain_dataset(20)
    both = chain_dataset(20)
    both.truncated[3] = both.terminated[3] = True  # step 3 ends its episode
    assert both.episode[3] != both.episode[4]
    save_dataset(both, tmp_path / "both.npz")
    code, err = _cli(
        [
            "train",
            str(tmp_path / "both.npz"),
            "--algo",
            "cql",
            "--policy",
            "ff",
            "--out",
            str(tmp_path / "r1"),
            "--quiet",
        ],
        capsys,
    )
    assert code != 0 and "both.npz" in err and "step 3" in err and "terminated and truncated" in err
    assert len(err.strip().splitlines()) == 1

    nan = tmp_path / "nan.npz"
    save_dataset(ds, nan)
    with np.load(nan) as z:
        members = {k: z[k] for k in z.files}
    members["reward"] = members["reward"].copy()
    members["reward"][5] = np.nan
    np.savez(nan, **members)
    code, err = _cli(
        [
            "train",
            str(nan),
            "--algo",
            "iql",
            "--policy",
            "ff",
            "--out",
            str(tmp_path / "r2"),
            "--quiet",
        ],
        capsys,
    )
    assert code != 0 and "nan.npz" in err and "reward" in err and "step 5" in err
    assert len(err.strip().splitlines()) == 1

    del members["reward"]
    np.savez(tmp_path / "norew.npz", **members)
    code, err = _cli(
        [
            "train",
            str(tmp_path / "norew.npz"),
            "--algo",
            "cql",
            "--policy",
            "ff",
            "--out",
            str(tmp_path / "r3"),
            "--quiet",
        ],
        capsys,
    )
    assert code != 0 and "norew.npz" in err and "reward" in err
    assert len(err.strip().splitlines()) == 1


def test_cli_refuses_options_of_the_other_algorithm(tmp_path, capsys) -> None:
    path = _chain_file(tmp_path)
    code, err = _cli(
        [
            "train",
            str(path),
            "--algo",
            "cql",
            "--policy",
            "ff",
            "--epochs",
            "3",
            "--out",
            str(tmp_path / "r"),
        ],
        capsys,
    )
    assert code != 0 and "--epochs" in err
    code, err = _cli(
        ["train", str(path), "--policy", "ff", "--steps", "3", "--out", str(tmp_path / "r")], capsys
    )
    assert code != 0 and "--steps" in err
    code, err = _cli(
        [
            "train",
            str(path),
            "--algo",
            "cql",
            "--policy",
            "ff",
            "--expectile",
            "0.8",
            "--out",
            str(tmp_path / "r"),
        ],
        capsys,
    )
    assert code != 0 and "--expectile" in err


def test_cli_trains_and_resumes_an_offline_run(tmp_path, capsys) -> None:
    path = _chain_file(tmp_path)
    run = tmp_path / "run"
    code, _ = _cli(
        [
            "train",
            str(path),
            "--algo",
            "iql",
            "--policy",
            "ff",
            "--steps",
            "30",
            "--eval-every",
            "10",
            "--batch-size",
            "16",
            "--out",
            str(run),
            "--quiet",
        ],
        capsys,
    )
    assert code == 0
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["train"]["steps"] == 30 and cfg["train"]["batch_size"] == 16
    code, _ = _cli(["train", "--resume", str(run), "--quiet"], capsys)
    assert code == 0
    assert json.loads((run / "result.json").read_text())["steps"] == 30


# --------------------------------------------------------------------------- datasets
@pytest.mark.slow
def test_recipes_record_their_parts_and_the_behaviour_return() -> None:
    from kalmanbc.data.recipes import RECIPES, collect_recipe

    ds = collect_recipe("CartPole-v1", "medium-replay", 8, seed=3)
    assert ds.n_episodes == 8
    sources = ds.metadata["sources"]
    assert [s["label"] for s in sources] == [p[0] for p in RECIPES["medium-replay"]]
    assert [s["episodes"] for s in sources] == [2, 2, 2, 2]
    assert [s["expert"]["epsilon"] for s in sources] == [0.1, 0.3, 0.5, 1.0]
    assert ds.metadata["episode_source"] == [0, 0, 1, 1, 2, 2, 3, 3]
    assert ds.metadata["behaviour_return"] == pytest.approx(ds.episode_returns().mean())
    assert ds.metadata["recipe"] == "medium-replay"
    with pytest.raises(ValueError, match="no early checkpoint is shipped for MountainCar-v0"):
        collect_recipe("MountainCar-v0", "medium", 2)


def test_merge_draws_the_stated_proportions_and_records_each_episode_source() -> None:
    from kalmanbc.data.recipes import merge

    a = synthetic_dataset([3] * 10, obs_dim=2, n_actions=2, seed=0)
    b = synthetic_dataset([5] * 6, obs_dim=2, n_actions=2, seed=1)
    m = merge([(a, 0.5, "a.npz"), (b, 0.5, "b.npz")], seed=4)
    assert m.n_episodes == 12  # b supplies at most 6 = half of 12
    assert m.metadata["episode_source"] == [0] * 6 + [1] * 6
    assert [s["label"] for s in m.metadata["sources"]] == ["a.npz", "b.npz"]
    picked = m.metadata["sources"][0]["source_episode_ids"]
    assert len(picked) == 6 and len(set(picked)) == 6
    # the merged episodes are the picked ones, in order
    first = a.subset(picked[:1])
    np.testing.assert_array_equal(m.obs[:3], first.obs)
    m3 = merge([(a, 0.75, "a"), (b, 0.25, "b")], n_episodes=8)
    assert m3.metadata["episode_source"].count(0) == 6
    with pytest.raises(ValueError, match="sum to 1"):
        merge([(a, 0.5, "a"), (b, 0.6, "b")])
    with pytest.raises(ValueError, match="b: 7 episodes needed"):
        merge([(a, 0.5, "a"), (b, 0.5, "b")], n_episodes=14)
    c = synthetic_dataset([3] * 4, obs_dim=3, n_actions=2, seed=1)
    with pytest.raises(ValueError, match="differ in obs_dim"):
        merge([(a, 0.5, "a"), (c, 0.5, "c")])


def test_dataset_merge_cli_writes_the_merge_and_refuses_to_overwrite_a_source(
    tmp_path, capsys
) -> None:
    a = synthetic_dataset([3] * 10, obs_dim=2, n_actions=2, seed=0)
    b = synthetic_dataset([5] * 6, obs_dim=2, n_actions=2, seed=1)
    save_dataset(a, tmp_path / "a.npz")
    save_dataset(b, tmp_path / "b.npz")
    out = tmp_path / "m.npz"
    code, _ = _cli(["dataset", "merge", f"{tmp_path / 'a.npz'}:0.5", f"{tmp_path / 'b.npz'}:0.5",
                    "--out", str(out)], capsys)  # fmt: skip
    assert code == 0
    m = load_dataset(out)
    assert m.n_episodes == 12 and m.metadata["sources"][1]["sha256"]
    assert "kalmanbc dataset merge a.npz:0.5 b.npz:0.5" in m.metadata["command"]
    code, err = _cli(["dataset", "merge", f"{tmp_path / 'a.npz'}:0.5", f"{tmp_path / 'b.npz'}:0.5",
                      "--out", str(tmp_path / "a.npz")], capsys)  # fmt: skip
    assert code != 0 and "one of the merged files" in err
    assert load_dataset(tmp_path / "a.npz").n_episodes == 10
    code, err = _cli(["dataset", "merge", "a.npz", "--out", str(tmp_path / "x.npz")], capsys)
    assert code != 0 and "FILE:PROPORTION" in err


def test_resume_refuses_another_runs_checkpoint_naming_the_file(tmp_path) -> None:
    import shutil

    from kalmanbc.training.offline_rl import resume_offline

    path = _chain_file(tmp_path)
    for algo, hidden in (("cql", 16), ("iql", 16)):
        cfg = OfflineRLConfig.from_dict({"algo": algo, "steps": 4, "batch_size": 8,
                                         "eval_every": 2, "checkpoint_every": 2})  # fmt: skip
        train_offline(path, algo, "ff", tmp_path / algo, cfg, hidden=hidden, progress=False)
    shutil.copy(tmp_path / "cql" / "checkpoint.pt", tmp_path / "iql" / "checkpoint.pt")
    with pytest.raises(ValueError, match=r"iql/checkpoint\.pt"):
        resume_offline(tmp_path / "iql", progress=False)


def test_value_bounds_and_clipped_targets() -> None:
    from kalmanbc.training.offline_rl.targets import value_bounds

    assert value_bounds(torch.tensor([1.0, 1.0]), 0.99) == pytest.approx((0.0, 100.0))
    assert value_bounds(torch.tensor([-1.0, 0.0]), 0.9) == pytest.approx((-10.0, 0.0))
    y = td_target(torch.ones(2), torch.zeros(2, dtype=torch.bool), torch.tensor([500.0, 3.0]),
                  0.99, (0.0, 100.0))  # fmt: skip
    torch.testing.assert_close(y, torch.tensor([100.0, 1.0 + 0.99 * 3.0]))


# --------------------------------------------------------------------------- the belief
def _synthetic_file(tmp_path, name: str = "syn.npz") -> object:
    ds = synthetic_dataset([12] * 10, obs_dim=2, n_actions=2, seed=3)
    ds.obs[:, 0] = ds.obs[:, 0] / 1000.0  # the synthetic step counter, brought to scale
    ds.metadata["dt"] = 0.05
    path = tmp_path / name
    save_dataset(ds, path)
    return path


@pytest.mark.parametrize(
    ("policy", "args", "unit"),
    [
        ("ff", {"hidden": 8}, "window"),
        ("lstm", {"hidden": 8, "window": 4}, "episode"),
        ("dkf", {"latent_dim": 4, "window": 4, "head_inputs": ["mean", "obs"]}, "window"),
        ("dkf", {"latent_dim": 4, "window": 4, "control": True}, "episode"),
    ],
)
def test_a_fixed_encoders_features_give_the_full_networks_outputs(policy, args, unit) -> None:
    """The heads on the features computed once equal the whole network at h_t and h_{t+1}, in
    either layout: frozen training optimises exactly what is deployed."""
    from kalmanbc.training.offline_rl.belief import BeliefTransitions

    ds = synthetic_dataset([6, 3, 9, 5], obs_dim=2, n_actions=3, seed=4)
    ds.metadata["dt"] = 0.05
    extra = {"dt": 0.05} if policy == "dkf" else {}
    net = make_policy(policy, 2, 3, seed=1, **extra, **args).double()
    control = bool(net.uses_prev_action)
    items = (
        EpisodeTransitions(ds, prev_action=control)
        if unit == "episode"
        else TransitionWindows(ds, net.context_length, prev_action=control)
    )
    belief = BeliefTransitions(net, items, chunk=128)
    assert belief.n_transitions == ds.n_transitions
    got_now, got_after, _ = _passes.outputs(net, belief.get_batch(np.arange(len(belief))))
    with torch.no_grad():
        rows = [
            _passes.outputs(net, items.get_batch(np.arange(i, i + 1))) for i in range(len(items))
        ]
    torch.testing.assert_close(got_now, torch.cat([r[0] for r in rows]), rtol=0, atol=1e-12)
    torch.testing.assert_close(got_after, torch.cat([r[1] for r in rows]), rtol=0, atol=1e-12)


def test_training_from_an_initial_policy_keeps_a_frozen_encoder_and_resumes(tmp_path) -> None:
    from kalmanbc.policies import load_policy
    from kalmanbc.training import TrainConfig, train_bc
    from kalmanbc.training.offline_rl import resume_offline

    path = _synthetic_file(tmp_path)
    args = {"latent_dim": 4, "window": 4}
    train_bc(path, "dkf", tmp_path / "bc", TrainConfig(epochs=1, batch_size=32), policy_args=args,
             progress=False)  # fmt: skip
    source = load_policy(tmp_path / "bc" / "best.pt")
    head = {n for n, _ in source.head_module().named_parameters()}

    cfg = CQLConfig(steps=6, batch_size=8, eval_every=3, checkpoint_every=3, freeze_encoder=True)
    r = train_offline(path, "cql", None, tmp_path / "q", cfg, init=tmp_path / "bc", progress=False)
    assert np.isfinite(r.final["val_td_loss"])
    trained = load_policy(tmp_path / "q" / "best.pt")
    assert trained.kind == "dkf" and trained.config["latent_dim"] == 4
    changed = {
        k for k, v in source.state_dict().items() if not torch.equal(v, trained.state_dict()[k])
    }
    assert changed and all(k.startswith("head.") for k in changed)  # only the head learned
    assert {k.removeprefix("head.") for k in changed} <= {f"{n}" for n in head} | {
        n for n, _ in trained.head_module().named_buffers()
    }
    config = json.loads((tmp_path / "q" / "config.json").read_text())
    assert config["data"]["init"]["policy"] == "../bc/best.pt"

    # The head's own arguments may differ (a wider head, the covariance as a feature); the
    # encoder's weights stay the initial policy's.
    head_args = {"head_hidden": 8, "head_inputs": ["mean", "logvar"]}
    train_offline(path, "cql", None, tmp_path / "w", cfg, policy_args=head_args,
                  init=tmp_path / "bc", progress=False)  # fmt: skip
    wide = load_policy(tmp_path / "w" / "best.pt")
    assert wide.config["head_hidden"] == 8 and list(wide.config["head_inputs"]) == [
        "mean",
        "logvar",
    ]
    for k, v in source.state_dict().items():
        if not k.startswith("head."):
            assert torch.equal(v, wide.state_dict()[k]), k
    with pytest.raises(ValueError, match="init: the dkf policy's encoder does not fit"):
        train_offline(path, "cql", None, tmp_path / "v", cfg, policy_args={"latent_dim": 6},
                      init=tmp_path / "bc", progress=False)  # fmt: skip

    # Unfrozen (fine-tuning), the encoder moves too; resumed from its checkpoint, exactly.
    cfg = IQLConfig(steps=4, batch_size=4, eval_every=2, checkpoint_every=2)
    train_offline(path, "iql", "dkf", tmp_path / "f", cfg, init=tmp_path / "bc", progress=False)
    tuned = load_policy(tmp_path / "f" / "best.pt")
    assert any(
        not torch.equal(v, tuned.state_dict()[k])
        for k, v in source.state_dict().items()
        if not k.startswith("head.")
    )
    (tmp_path / "f" / "result.json").unlink()
    again = resume_offline(tmp_path / "f", progress=False)
    assert again.steps == 4
    for k, v in tuned.state_dict().items():
        assert torch.equal(v, load_policy(tmp_path / "f" / "best.pt").state_dict()[k]), k


def test_initial_policies_that_do_not_fit_are_refused_before_any_work(tmp_path) -> None:
    path = _synthetic_file(tmp_path)
    other = FFPolicy(3, 2, hidden=4)
    other.save(tmp_path / "other.pt")
    ff = FFPolicy(2, 2, hidden=4)
    ff.save(tmp_path / "ff.pt")
    cfg = CQLConfig(steps=2, batch_size=4, freeze_encoder=True)
    with pytest.raises(ValueError, match=r"init: .*other.pt is a policy for 3 observations"):
        train_offline(path, "cql", None, tmp_path / "a", cfg, init=tmp_path / "other.pt")
    with pytest.raises(ValueError, match=r"policy: .*ff.pt is a 'ff' policy, not 'dkf'"):
        train_offline(path, "cql", "dkf", tmp_path / "b", cfg, init=tmp_path / "ff.pt")
    with pytest.raises(ValueError, match=r"drop \['hidden'\]"):
        train_offline(path, "cql", None, tmp_path / "c", cfg, hidden=8, init=tmp_path / "ff.pt")
    with pytest.raises(ValueError, match=r"init: expected a run directory with best\.pt"):
        train_offline(path, "cql", None, tmp_path / "d", cfg, init=tmp_path / "nowhere")
    with pytest.raises(ValueError, match="freeze_encoder: needs an initial policy"):
        train_offline(path, "cql", "ff", tmp_path / "e", cfg)
    assert not any((tmp_path / n).exists() for n in "abcde")


def test_cli_trains_on_a_frozen_belief_and_refuses_init_for_cloning(tmp_path, capsys) -> None:
    path = _chain_file(tmp_path)
    bc = tmp_path / "bc"
    code, _ = _cli(["train", str(path), "--policy", "ff", "--hidden", "8", "--epochs", "1",
                    "--out", str(bc), "--quiet"], capsys)  # fmt: skip
    assert code == 0
    run = tmp_path / "q"
    code, _ = _cli(["train", str(path), "--algo", "cql", "--init", str(bc), "--freeze-encoder",
                    "--steps", "10", "--eval-every", "5", "--out", str(run), "--quiet"],
                   capsys)  # fmt: skip
    assert code == 0
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["train"]["freeze_encoder"] is True and cfg["data"]["policy"] == "ff"
    assert cfg["data"]["init"]["policy"] == "../bc/best.pt"
    code, err = _cli(["train", str(path), "--policy", "ff", "--init", str(bc), "--out",
                      str(tmp_path / "x"), "--quiet"], capsys)  # fmt: skip
    assert code != 0 and "--init" in err and len(err.strip().splitlines()) == 1
