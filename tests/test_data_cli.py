"""The data subcommands: collect, dataset info, expert eval/train, error handling."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from kalmanbc.cli import main
from kalmanbc.core.rollout import ONLINE_SEED
from kalmanbc.data.dataset import load_dataset


def test_collect_with_test_split_and_info(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    train, test = tmp_path / "train.npz", tmp_path / "test.npz"
    rc = main(
        [
            "collect",
            "--env",
            "CartPole-v0",
            "--episodes",
            "4",
            "--seed",
            "0",
            "--out",
            str(train),
            "--test-out",
            str(test),
            "--test-episodes",
            "2",
            "--mask",
            "1,3",
            "--noise",
            "0.005",
            "--n-envs",
            "2",
            "--json",
        ]
    )
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert [r["episodes"] for r in report] == [4, 2]
    a, b = load_dataset(train), load_dataset(test)
    assert a.metadata["seed"] == 0 and b.metadata["seed"] == 1
    assert not set(a.episode_seed) & set(b.episode_seed)  # no episode in both
    assert a.metadata["wrappers"] == [
        {"kind": "noise", "std": 0.005},
        {"kind": "mask", "indices": [1, 3]},
    ]
    np.testing.assert_array_equal(a.obs[:, [1, 3]], 0.0)
    assert "kalmanbc collect --env CartPole-v0" in a.metadata["command"]

    assert main(["dataset", "info", str(train), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["episodes"] == 4 and info["transitions"] == 800
    assert info["returns"]["mean_return"] == 200.0 and info["metadata"]["dt"] == 0.02
    assert main(["dataset", "info", str(train)]) == 0
    text = capsys.readouterr().out
    assert "episodes     4" in text and "mean 200.00" in text


def test_errors_are_reported_without_a_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 truncated")
    assert main(["dataset", "info", str(bad)]) == 2
    assert "bad.npz" in capsys.readouterr().err
    assert (
        main(
            [
                "collect",
                "--env",
                "CartPole-v1",
                "--episodes",
                "2",
                "--out",
                str(tmp_path / "x.npz"),
                "--mask",
                "7",
            ]
        )
        == 2
    )
    assert "[0, 4)" in capsys.readouterr().err
    assert (
        main(
            [
                "collect",
                "--env",
                "CartPole-v1",
                "--episodes",
                "2",
                "--out",
                str(tmp_path / "x.npz"),
                "--mask",
                "1",
                "--wrappers",
                "[]",
            ]
        )
        == 2
    )
    assert "--wrappers cannot be combined" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()


def test_expert_eval_and_a_tiny_unsolved_training(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["expert", "eval", "--env", "CartPole-v1", "--episodes", "3", "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["mean_return"] == 500.0 and ev["episodes"] == 3
    # the online episodes' one default seed: the expert meets the episodes evaluate plays
    assert ev["seed"] == ONLINE_SEED
    rc = main(
        [
            "expert",
            "train",
            "--env",
            "CartPole-v1",
            "--seeds",
            "0",
            "--timesteps",
            "200",
            "--eval-episodes",
            "2",
            "--out",
            str(tmp_path),
            "--json",
        ]
    )
    assert rc == 1  # 200 steps cannot balance the pole: says so with its exit status
    out = json.loads(capsys.readouterr().out)
    assert out["solved"] is False and len(out["attempts"]) == 1
    manifest = json.loads((tmp_path / "dqn_CartPole-v1.json").read_text())
    assert manifest["meets_threshold"] is False and "--timesteps 200" in manifest["command"]
