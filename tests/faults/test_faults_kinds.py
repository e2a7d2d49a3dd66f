"""Every kind of file kalmanbc reads, each damaged in every way that applies: truncated, empty,
random bytes, another kind's valid file, JSON of the wrong type, a file of another policy type,
a symbolic-link loop. Each case is one line naming the file, and nothing is written."""

from __future__ import annotations

import shutil
from pathlib import Path

from faults_helpers import assert_one_line_error


def _copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_resume_with_another_policy_types_checkpoint(
    cartpole, lstm_run, tmp_path, run_cli, fault
) -> None:
    run = _copy_run(cartpole["run"], tmp_path / "run")
    shutil.copy(cartpole["train"], tmp_path / cartpole["train"].name)
    shutil.copy(lstm_run / "checkpoint.pt", run / "checkpoint.pt")
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    with fault("other-policy", "an LSTM run's checkpoint.pt in an FF run: train --resume"):
        line = assert_one_line_error(run_cli("train", "--resume", run, "--quiet"), "checkpoint.pt")
        assert "another policy" in line and "config.json" in line, line
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before


def test_a_symlink_loop_as_the_dataset(cartpole, tmp_path, run_cli, fault) -> None:
    loop = tmp_path / "loop.npz"
    loop.symlink_to(tmp_path / "loop2.npz")
    (tmp_path / "loop2.npz").symlink_to(loop)
    cases = {
        "train": ["train", loop, "--policy", "ff", "--out", tmp_path / "run", "--quiet"],
        "tune": ["tune", loop, "--policy", "ff", "--out", tmp_path / "tune", "--quiet"],
        "dataset info": ["dataset", "info", loop],
        "evaluate --test": ["evaluate", cartpole["run"], "--test", loop, "--offline-only"],
        "monitor fit": ["monitor", "fit", loop, "--out", tmp_path / "m.json"],
    }
    for name, args in cases.items():
        with fault("symlink-loop", f"the dataset a symbolic-link loop: {name}"):
            assert_one_line_error(run_cli(*args), loop)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["loop.npz", "loop2.npz"]
