"""Progress off a terminal: plain lines with the stage, done of total, elapsed time and ETA."""

from __future__ import annotations

import io

import pytest

from kalmanbc.core import progress as pr


def test_plain_lines_say_stage_count_elapsed_and_eta(monkeypatch: pytest.MonkeyPatch) -> None:
    now = [100.0]
    monkeypatch.setattr(pr.time, "perf_counter", lambda: now[0])
    f = io.StringIO()
    bar = pr.PlainProgress(10, "train", unit="task", file=f)
    now[0] = 130.0
    bar.update(3)
    # 3 tasks in 30 s: the 7 left take 70 s
    assert bar.status() == "train: 3/10 tasks, elapsed 0:00:30, ETA 0:01:10"
    bar.set_postfix(loss="0.41")
    now[0] = 3825.0
    bar.update(7)
    bar.close()
    bar.close()  # twice is once
    assert f.getvalue().splitlines() == [
        "kalmanbc: train: 0/10 tasks, elapsed 0:00:00, ETA ?",
        "kalmanbc: train: 10/10 tasks, elapsed 1:02:05 (loss=0.41), done",
    ]


def test_resumed_work_extrapolates_from_this_session_only(monkeypatch: pytest.MonkeyPatch) -> None:
    now = [0.0]
    monkeypatch.setattr(pr.time, "perf_counter", lambda: now[0])
    bar = pr.PlainProgress(20, "epochs", unit="epoch", initial=15, leave=False, file=io.StringIO())
    now[0] = 10.0
    bar.update(1)  # 1 epoch in 10 s since the resume; 4 left
    assert bar.status() == "epochs: 16/20 epochs, elapsed 0:00:10, ETA 0:00:40"
    bar.close()
    assert bar.file.getvalue() == ""  # an inner bar (leave=False) writes no start or end line


def test_disabled_progress_writes_nothing_and_a_terminal_gets_tqdm(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    with pr.progress_bar(3, "x", enabled=False) as bar:
        bar.update(3)
    assert capsys.readouterr().err == ""
    monkeypatch.setattr(pr.sys.stderr, "isatty", lambda: True, raising=False)
    bar = pr.progress_bar(3, "x")
    from tqdm import tqdm

    assert isinstance(bar, tqdm)
    bar.close()
    assert pr.format_seconds(59.6) == "0:01:00"
