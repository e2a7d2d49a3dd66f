"""Check the JSON a benchmark script prints (read from stdin): CI's smoke step pipes each one here.

    python benchmarks/policy_speed.py --tiny --json | python tools/check_benchmark_json.py \
        policy_speed

It fails (exit 1, naming each problem) unless every number in the JSON is finite, every number
under ``results`` (rates, times, ratios, counts) is positive, and the fields that the documents
and ``tools/gen_numbers.py`` read from the committed ``benchmarks/results_*.json`` are there and
positive: the speeds of each case and their ratios to filterpy (``filter_speed``), each policy's
timings and the DKF's ratio to the LSTM (``policy_speed``), the transitions per second
(``collect_speed``), the old and new steps per second and the speed-up of each policy, with the
same returns (``online_speed``), the updates per second of each learner (``offline_rl_speed``). No
speed is asserted: the tiny sizes measure nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Iterator
from typing import Any

FILTER_CASES = ("shared", "general", "missing_shared", "missing_per_sequence")
POLICIES = ("ff", "lstm", "dkf", "dkf_innovation")


def _numbers(x: Any, path: str = "") -> Iterator[tuple[str, float]]:
    """(dotted path, value) of every number (not bool) in a JSON value."""
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _numbers(v, f"{path}.{k}" if path else str(k))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _numbers(v, f"{path}.{i}" if path else str(i))
    elif isinstance(x, (int, float)) and not isinstance(x, bool):
        yield path, float(x)


def _positive(row: dict[str, Any], keys: list[str], where: str) -> list[str]:
    where = f"{where}." if where else ""
    bad = []
    for k in keys:
        v = row.get(k)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
            bad.append(f"{where}{k}: {v!r}, not a positive number")
    return bad


def _rows_positive(r: dict[str, Any], keys: list[str]) -> list[str]:
    """Every row of the list ``r["results"]`` has each of ``keys`` positive."""
    rows = r.get("results")
    if not isinstance(rows, list) or not rows:
        return ["results: no rows"]
    return [p for i, row in enumerate(rows) for p in _positive(row, keys, f"results.{i}")]


def _filter_speed(r: dict[str, Any]) -> list[str]:
    ours = ("reference", "torch64", "torch32")
    keys = [f"{o}_{case}" for o in ours for case in FILTER_CASES]
    keys += [f"{k}_vs_filterpy" for k in keys] + ["torch32_forward_backward", "B", "T"]
    return _rows_positive(r, keys)


def _policy_speed(r: dict[str, Any]) -> list[str]:
    sizes = r.get("results")
    if not isinstance(sizes, dict) or not sizes:
        return ["results: no sizes"]
    bad = []
    for n, res in sizes.items():
        missing = [p for p in POLICIES if p not in res]
        bad += [f"results.{n}: no {p}" for p in missing]
        for p in set(POLICIES) - set(missing):
            bad += _positive(res[p], ["fwd_bwd_ms", "stream_step_ms"], f"results.{n}.{p}")
        if "dkf" in res:
            bad += _positive(res["dkf"], ["fwd_bwd_over_lstm"], f"results.{n}.dkf")
    return bad


def _collect_speed(r: dict[str, Any]) -> list[str]:
    return _positive(r, ["episodes", "transitions", "seconds", "transitions_per_s"], "")


def _online_speed(r: dict[str, Any]) -> list[str]:
    envs = r.get("results")
    if not isinstance(envs, dict) or not envs:
        return ["results: no environments"]
    bad = []
    for env, policies in envs.items():
        for p, row in policies.items():
            where = f"results.{env}.{p}"
            keys = ["env_steps", "old_steps_per_s", "new_steps_per_s", "speedup"]
            bad += _positive(row, keys, where)
            if row.get("same_returns") is not True:
                bad.append(f"{where}.same_returns: {row.get('same_returns')!r}, not true")
    return bad


def _offline_rl_speed(r: dict[str, Any]) -> list[str]:
    return _rows_positive(r, ["updates_per_s", "updates_per_cpu_s", "steps"])


CHECKS: dict[str, Callable[[dict[str, Any]], list[str]]] = {
    "filter_speed": _filter_speed,
    "policy_speed": _policy_speed,
    "collect_speed": _collect_speed,
    "online_speed": _online_speed,
    "offline_rl_speed": _offline_rl_speed,
}


def problems(name: str, r: Any) -> list[str]:
    """Everything wrong with benchmark ``name``'s JSON ``r``; empty when it passes."""
    if not isinstance(r, dict):
        return [f"not a JSON object: {type(r).__name__}"]
    if "benchmark" in r and r["benchmark"] != name:
        return [f"benchmark: {r['benchmark']!r}, expected {name!r}"]
    bad = [f"{p}: {v!r}, not finite" for p, v in _numbers(r) if not math.isfinite(v)]
    bad += [
        f"{p}: {v!r}, not positive"
        for p, v in _numbers(r.get("results", {}), "results")
        if math.isfinite(v) and not v > 0
    ]
    return bad + CHECKS[name](r)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("benchmark", choices=sorted(CHECKS))
    args = p.parse_args(argv)
    text = sys.stdin.read()
    try:
        r = json.loads(text)
    except json.JSONDecodeError as exc:
        print(f"{args.benchmark}: the output is not JSON ({exc})", file=sys.stderr)
        return 1
    bad = problems(args.benchmark, r)
    for line in bad:
        print(f"{args.benchmark}: {line}", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
