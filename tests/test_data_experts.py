"""Experts: torch-only Q-networks, epsilon-greedy, the shipped files, the seed search."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from kalmanbc.data import experts as ex
from kalmanbc.data.experts import (
    EXPERTS_DIR,
    Expert,
    QNetwork,
    load_expert,
    load_qnetwork,
    save_qnetwork,
    train_dqn,
    train_until_solved,
)
from kalmanbc.data.experts import train as expert_train


def test_qnetwork_round_trip_and_greedy_action(tmp_path: Path) -> None:
    torch.manual_seed(0)
    q = QNetwork(4, 3, hidden=(8,))
    save_qnetwork(q, tmp_path / "q.pt")
    q2 = load_qnetwork(tmp_path / "q.pt")
    x = np.random.default_rng(0).normal(size=(5, 4)).astype(np.float32)
    e = Expert(q2, "CartPole-v1")
    np.testing.assert_array_equal(e.q_values(x), q(torch.from_numpy(x)).detach().numpy())
    np.testing.assert_array_equal(e.act(x), e.q_values(x).argmax(1))


def test_corrupt_or_missing_qnetwork_file_raises(tmp_path: Path) -> None:
    bad = tmp_path / "q.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match=r"q\.pt"):
        load_qnetwork(bad)
    with pytest.raises(FileNotFoundError, match="expert train"):
        load_expert("CartPole-v1", path=tmp_path)


def test_epsilon_greedy_explores_at_the_given_rate() -> None:
    q = QNetwork(4, 2, hidden=(8,))
    x = np.zeros((1, 4), dtype=np.float32)
    greedy = int(Expert(q, "CartPole-v1").act(x)[0])
    e = Expert(q, "CartPole-v1", epsilon=0.4)
    e.reset_env(0, episode_seed=123)
    acts = np.array([e.act(x, [0])[0] for _ in range(4000)])
    # A random action is the non-greedy one half of the time: rate epsilon / 2.
    assert np.mean(acts != greedy) == pytest.approx(0.2, abs=0.03)
    e.reset_env(0, episode_seed=123)
    again = np.array([e.act(x, [0])[0] for _ in range(4000)])
    np.testing.assert_array_equal(acts, again)
    with pytest.raises(ValueError, match="epsilon"):
        Expert(q, "CartPole-v1", epsilon=-0.1)


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1"])
def test_shipped_expert_files_are_small_state_dicts_with_manifests(env_id: str) -> None:
    pt, manifest_path = EXPERTS_DIR / f"dqn_{env_id}.pt", EXPERTS_DIR / f"dqn_{env_id}.json"
    assert pt.stat().st_size < 1_000_000
    payload = torch.load(pt, weights_only=True)  # plain tensors: no SB3, no pickled classes
    assert set(payload) == {"config", "state_dict", "payload_sha256"}
    manifest = json.loads(manifest_path.read_text())
    assert manifest["env_id"] == env_id and manifest["meets_threshold"] is True
    assert manifest["eval"]["episodes"] == 100
    assert manifest["eval"]["mean_return"] >= manifest["reward_threshold"]
    assert manifest["command"].startswith(f"kalmanbc expert train --env {env_id}")
    assert {"torch", "gymnasium", "stable_baselines3"} <= set(manifest["versions"])
    assert load_expert("CartPole-v0").manifest["env_id"] == "CartPole-v1"  # v1 serves v0


@pytest.mark.slow
def test_loading_and_collecting_need_no_stable_baselines3() -> None:
    code = (
        "import sys; sys.modules['stable_baselines3'] = None\n"
        "from kalmanbc.data import collect, load_expert\n"
        "ds = collect('CartPole-v0', 2, seed=0)\n"
        "assert ds.episode_returns().tolist() == [200.0, 200.0]\n"
        "assert 'stable_baselines3' not in ds.metadata['versions']\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_train_dqn_is_deterministic_for_a_seed(tmp_path, monkeypatch) -> None:
    # ... and leaves no log directory in the temporary folder (stable-baselines3's default
    # logger makes an empty SB3-<date> there at every learn()).
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    a, _ = train_dqn("CartPole-v1", seed=3, total_timesteps=300)
    assert list(tmp_path.glob("SB3-*")) == []
    b, _ = train_dqn("CartPole-v1", seed=3, total_timesteps=300)
    c, _ = train_dqn("CartPole-v1", seed=4, total_timesteps=300)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def _fake_training(monkeypatch: pytest.MonkeyPatch, scores: dict[int, float]) -> list[int]:
    """Replace SB3 training by a tiny net that remembers its seed; score it by ``scores``."""
    trained: list[int] = []

    def fake_train(
        env_id: str, seed: int, total_timesteps: int | None = None, hyperparams: dict | None = None
    ) -> tuple[QNetwork, float]:
        trained.append(seed)
        torch.manual_seed(seed)
        q = QNetwork(4, 2, hidden=(4,))
        q.seed_marker = seed  # type: ignore[attr-defined]
        return q, 0.01

    monkeypatch.setattr(expert_train, "train_dqn", fake_train)
    return trained


def _score(scores: dict[int, float]) -> Callable[[QNetwork], dict[str, float]]:
    def evaluate(q: QNetwork) -> dict[str, float]:
        m = scores[q.seed_marker]  # type: ignore[attr-defined]
        return {"mean_return": m, "std_return": 0.0, "min_return": m, "max_return": m}

    return evaluate


def test_seed_search_stops_at_the_first_seed_that_meets_the_threshold(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    scores = {0: 20.0, 1: 480.0, 2: 500.0}
    trained = _fake_training(monkeypatch, scores)
    res = train_until_solved(
        "CartPole-v1",
        seeds=(0, 1, 2),
        out_dir=tmp_path,
        evaluate=_score(scores),
        log=lambda s: None,
    )
    assert res.solved and res.best_seed == 1 and trained == [0, 1]
    manifest = json.loads((tmp_path / "dqn_CartPole-v1.json").read_text())
    assert manifest["seed"] == 1 and manifest["meets_threshold"] is True
    assert [a["seed"] for a in manifest["attempts"]] == [0, 1]


def test_a_score_exactly_at_the_threshold_meets_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    scores = {0: 475.0, 1: 500.0}  # CartPole-v1's reward threshold is 475
    trained = _fake_training(monkeypatch, scores)
    res = train_until_solved(
        "CartPole-v1", seeds=(0, 1), out_dir=tmp_path, evaluate=_score(scores), log=lambda s: None
    )
    assert res.solved and res.best_seed == 0 and trained == [0]
    manifest = json.loads((tmp_path / "dqn_CartPole-v1.json").read_text())
    assert manifest["reward_threshold"] == 475.0 and manifest["meets_threshold"] is True


def test_seed_search_says_when_no_seed_meets_the_threshold(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    scores = {0: 20.0, 1: 300.0, 2: 100.0}
    _fake_training(monkeypatch, scores)
    lines: list[str] = []
    res = train_until_solved(
        "CartPole-v0", seeds=(0, 1, 2), out_dir=tmp_path, evaluate=_score(scores), log=lines.append
    )
    assert not res.solved and res.best_seed == 1
    assert any("NO seed met the threshold" in s for s in lines)
    manifest = json.loads((tmp_path / "dqn_CartPole-v1.json").read_text())
    assert manifest["meets_threshold"] is False and manifest["seed"] == 1
    assert len(manifest["attempts"]) == 3


def test_seed_search_respects_the_budget(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    scores = {0: 20.0, 1: 500.0}
    trained = _fake_training(monkeypatch, scores)
    clock = iter([0.0, 0.0, 10.0, 10.0])  # start, before seed 0, before seed 1 (over budget)
    monkeypatch.setattr(expert_train.time, "perf_counter", lambda: next(clock))
    lines: list[str] = []
    res = train_until_solved(
        "CartPole-v1",
        seeds=(0, 1),
        budget_s=5.0,
        out_dir=tmp_path,
        evaluate=_score(scores),
        log=lines.append,
    )
    assert trained == [0] and not res.solved
    assert any("budget" in s for s in lines)


def test_unknown_env_needs_hyperparams() -> None:
    with pytest.raises(ValueError, match="hyperparameters"):
        ex.zoo_hyperparams("MountainCar-v0")


def test_expert_training_writes_to_a_user_folder_not_the_package(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from kalmanbc.cli import build_parser

    shipped = {p.name: p.stat().st_mtime_ns for p in EXPERTS_DIR.iterdir()}
    monkeypatch.chdir(tmp_path)
    scores = {0: 500.0}
    _fake_training(monkeypatch, scores)
    res = train_until_solved("CartPole-v1", seeds=(0,), evaluate=_score(scores), log=lambda s: None)
    assert Path(res.weights_path).resolve() == tmp_path / "experts" / "dqn_CartPole-v1.pt"
    assert {p.name: p.stat().st_mtime_ns for p in EXPERTS_DIR.iterdir()} == shipped
    args = build_parser().parse_args(["expert", "train", "--env", "CartPole-v1"])
    assert args.out == "experts"


@pytest.mark.slow
def test_expert_training_without_stable_baselines3_names_the_extra() -> None:
    code = (
        "import sys; sys.modules['stable_baselines3'] = None\n"
        "from kalmanbc.data.experts import train_until_solved\n"
        "try:\n"
        "    train_until_solved('CartPole-v1', seeds=(0,), out_dir='unused', log=print)\n"
        "except ValueError as exc:\n"
        "    print('ValueError:', exc)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "ValueError: training an expert needs stable-baselines3" in out.stdout, out.stderr
    assert "pip install 'kalmanbc[experts]'" in out.stdout
    assert not Path("unused").exists()
