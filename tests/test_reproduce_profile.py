"""benchmarks/reproduce_profile.py on a hand-made reproduction directory: every task's seconds
land in its stage, setting and model, and the shares sum to one."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "reproduce_profile.py"


def _load():
    spec = importlib.util.spec_from_file_location("reproduce_profile", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _write(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def test_the_profile_sums_each_task_into_its_stage_and_model(tmp_path) -> None:
    out = tmp_path / "quick"
    stages = {"train": {"wall_s": 9.0}, "collect": {"wall_s": 2.0}}
    _write(out / "timings.json", [{"command": "kalmanbc reproduce --quick", "stages": stages,
                                   "wall_s": 12.0, "workers": 2}])  # fmt: skip
    _write(out / "data" / "a_train.json", {"seconds": 3.0, "transitions": 10})
    _write(out / "data" / "a_test.json", {"seconds": 1.0, "transitions": 5})
    for trial, (tr, off, win, stream) in enumerate([(10.0, 2.0, 1.0, 0.5), (6.0, 1.0, 1.0, 0.5)]):
        run = out / "runs" / "a" / "dkf" / f"trial{trial}"
        _write(run / "result.json", {"wall_s": tr})
        online = {"window": {"seconds": win}, "stream": {"seconds": stream}}
        _write(run / "eval.json", {"offline_seconds": off, "online": online, "seconds": 9})
    _write(out / "runs" / "a" / "ff" / "trial0" / "result.json", {"wall_s": 4.0})
    prof = _load().profile(out)
    assert prof["task_seconds_by_stage"] == {
        "collect": 4.0, "train": 20.0, "evaluate_offline": 3.0, "evaluate_online": 3.0
    }  # fmt: skip
    assert prof["task_seconds_total"] == 30.0
    assert prof["task_seconds_by_model"]["dkf"] == {
        "train": 16.0, "evaluate_offline": 3.0, "evaluate_online": 3.0
    }  # fmt: skip
    assert prof["evaluate_online"]["a"]["dkf"] == {"window": 2.0, "stream": 1.0}
    assert prof["trials"] == {"a/dkf": 2, "a/ff": 1}
    assert prof["largest"][0] == {"item": "train a dkf", "seconds": 16.0, "share": 0.5333}
    assert sum(r["seconds"] for r in prof["largest"]) == pytest.approx(30.0)
    assert prof["stage_wall_s"] == {"train": 9.0, "collect": 2.0}


def test_a_damaged_file_is_one_line_naming_it(tmp_path) -> None:
    (tmp_path / "timings.json").write_text("{not json")
    with pytest.raises(SystemExit, match=r"timings.json: not a readable JSON file"):
        _load().profile(tmp_path)
