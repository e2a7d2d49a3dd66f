"""Continuous actions end to end through the command line: collect masked Pendulum-v1 with the
shipped SAC expert, train an FF clone for one epoch, evaluate it online; and the one-line
refusals of the discrete-only commands."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from kalmanbc import cli
from kalmanbc.data.dataset import load_dataset


def test_collect_train_evaluate_pendulum(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = str(tmp_path / "p.npz")
    run = str(tmp_path / "ff")
    args = ["collect", "--env", "Pendulum-v1", "--episodes", "4", "--mask", "2", "--out", data]
    assert cli.main(args) == 0
    ds = load_dataset(data)
    assert ds.continuous and ds.action.shape == (800, 1) and ds.metadata["expert"]["kind"] == "sac"
    # The expert swings the pendulum up: far above a random policy's -1200 or so.
    assert ds.metadata["behaviour_return"] > -400
    capsys.readouterr()
    assert cli.main(["dataset", "info", data]) == 0
    assert "actions      continuous [1] in [[-2.0], [2.0]]" in capsys.readouterr().out
    assert (
        cli.main(["train", data, "--policy", "ff", "--out", run, "--epochs", "1", "--quiet"]) == 0
    )
    assert "validation NLL" in capsys.readouterr().out
    args = ["evaluate", run, "--online-only", "--episodes", "2", "--json", "--quiet"]
    assert cli.main(args) == 0
    online = json.loads(capsys.readouterr().out)["online"]
    assert online["n_episodes"] == 2 and len(online["returns"]) == 2
    assert online["runner"]["action"] == "mean"
    assert cli.main([*args, "--sample-actions", "3"]) == 0
    sampled = json.loads(capsys.readouterr().out)["online"]
    assert sampled["runner"]["action"] == "sample (seed 3)"
    assert sampled["returns"] != online["returns"]
    # Discrete-only commands refuse the continuous file in one line, naming it.
    for argv in (
        ["train", data, "--policy", "ff", "--algo", "iql", "--out", str(tmp_path / "iql")],
        ["evaluate", run, "--test", data, "--offline-only"],
    ):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert "needs discrete actions" in err and data in err and "\n" not in err
