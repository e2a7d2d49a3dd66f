"""tools/check_benchmark_json.py, which CI's smoke step runs on every benchmark's JSON: the
committed results pass it, and a non-finite, non-positive or missing field fails it."""

from __future__ import annotations

import copy
import importlib.util
import io
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location(
    "check_benchmark_json", ROOT / "tools" / "check_benchmark_json.py"
)
check = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(check)

COMMITTED = ("filter_speed", "policy_speed", "online_speed", "offline_rl_speed")


def _results(name: str) -> dict:
    return json.loads((ROOT / "benchmarks" / f"results_{name}.json").read_text())


@pytest.mark.parametrize("name", COMMITTED)
def test_the_committed_results_pass(name: str) -> None:
    assert check.problems(name, _results(name)) == []


def test_a_bad_field_fails_and_is_named(capsys, monkeypatch) -> None:
    good = _results("filter_speed")
    for value, said in (
        (float("nan"), "not finite"),
        (0.0, "not positive"),
        (-1.0, "not positive"),
    ):
        bad = copy.deepcopy(good)
        bad["results"][1]["torch32_general"] = value
        assert any(p.startswith("results.1.torch32_general:") and said in p
                   for p in check.problems("filter_speed", bad)), value  # fmt: skip
    bad = copy.deepcopy(good)
    del bad["results"][0]["torch64_shared_vs_filterpy"]
    assert check.problems("filter_speed", bad) == [
        "results.0.torch64_shared_vs_filterpy: None, not a positive number"
    ]
    policy = _results("policy_speed")
    del policy["results"]["16"]["dkf_innovation"]
    assert "results.16: no dkf_innovation" in check.problems("policy_speed", policy)
    online = _results("online_speed")
    online["results"]["acrobot-v1"]["ff"]["same_returns"] = False
    assert check.problems("online_speed", online) == [
        "results.acrobot-v1.ff.same_returns: False, not true"
    ]
    assert check.problems("collect_speed", {"benchmark": "policy_speed"}) == [
        "benchmark: 'policy_speed', expected 'collect_speed'"
    ]
    collect = {"benchmark": "collect_speed", "episodes": 16, "transitions": 300,
               "seconds": 0.5, "transitions_per_s": 600, "mean_return": -3.0}  # fmt: skip
    assert check.problems("collect_speed", collect) == []
    # the command line: exit 1 and one line per problem on stderr
    monkeypatch.setattr("sys.stdin", io.StringIO(json.dumps({**collect, "seconds": 0})))
    assert check.main(["collect_speed"]) == 1
    assert capsys.readouterr().err == "collect_speed: seconds: 0, not a positive number\n"
