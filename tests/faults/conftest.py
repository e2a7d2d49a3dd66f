"""The fault suite: what a careful user can do wrong or suffer (damaged files, kills, full or
read-only disks, concurrent runs, bad data), and what kalmanbc must do then.

A case *behaves* when the command either gives the correct result or ends with a non-zero exit
and ONE line on stderr naming the file and the cause (no traceback, no advice to load unsafely),
leaving every earlier file as it was. Every case is recorded by the ``fault`` fixture; the end of
the test session prints ``fault suite: N cases tried, M behaved`` and the count per category.
"""

from __future__ import annotations

import contextlib
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import pytest
from faults_helpers import Outcome

_CASES: list[tuple[str, str, bool]] = []


class FaultRecorder:
    """``with fault("integrity", "one flipped byte in best.pt"): <assertions>`` records a case."""

    @contextlib.contextmanager
    def __call__(self, category: str, name: str) -> Iterator[None]:
        try:
            yield
        except BaseException:
            _CASES.append((category, name, False))
            raise
        _CASES.append((category, name, True))


@pytest.fixture
def fault() -> FaultRecorder:
    return FaultRecorder()


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if not _CASES:
        return
    per: dict[str, list[int]] = defaultdict(lambda: [0, 0])
    for category, _, ok in _CASES:
        per[category][0] += 1
        per[category][1] += int(ok)
    tried, behaved = len(_CASES), sum(ok for *_, ok in _CASES)
    terminalreporter.write_line(f"fault suite: {tried} cases tried, {behaved} behaved")
    terminalreporter.write_line(
        "  " + ", ".join(f"{c}: {b}/{t}" for c, (t, b) in sorted(per.items()))
    )
    for category, name, ok in _CASES:
        if not ok:
            terminalreporter.write_line(f"  misbehaved: {category}: {name}")


@pytest.fixture
def run_cli(capsys: pytest.CaptureFixture[str]):
    """``kalmanbc ARGS`` in this process (fast): an uncaught exception fails the test."""
    from kalmanbc.cli import main

    def run(*args: object) -> Outcome:
        capsys.readouterr()
        rc = main([str(a) for a in args])
        cap = capsys.readouterr()
        return Outcome(rc, cap.out, cap.err)

    return run


# --------------------------------------------------------------------------- small data
@pytest.fixture(scope="session")
def cartpole(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """CartPole-v1 train/test datasets (6 and 3 expert episodes) and an FF trained on them for
    one epoch (``run``); copy before damaging."""
    import torch

    from kalmanbc.data import collect
    from kalmanbc.training import TrainConfig, train_bc

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("faults")
    train, test = root / "train.npz", root / "test.npz"
    collect("CartPole-v1", 6, seed=0).save(train)
    collect("CartPole-v1", 3, seed=1).save(test)
    run = root / "run"
    train_bc(train, "ff", run, TrainConfig(epochs=1, batch_size=256), progress=False)
    return {"train": train, "test": test, "run": run, "root": root}


@pytest.fixture(scope="session")
def lstm_run(cartpole: dict[str, Path]) -> Path:
    """An LSTM trained for one epoch on the same data: a valid run of another policy type."""
    from kalmanbc.training import TrainConfig, train_bc

    run = cartpole["root"] / "lstm_run"
    train_bc(cartpole["train"], "lstm", run, TrainConfig(epochs=1, batch_size=256), hidden=8,
             seq_len=4, progress=False)  # fmt: skip
    return run
