"""The benchmark scripts run (``--tiny``) and print the JSON they document; no speed is asserted
here (speed targets live in the scripts' output, never in timed tests)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, *args: str) -> dict:
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), "--tiny", "--json", *args],
        capture_output=True, text=True, timeout=600, check=True, cwd=ROOT,
    )  # fmt: skip
    return json.loads(out.stdout)


@pytest.mark.slow
def test_filter_speed_tiny_prints_every_case() -> None:
    r = _run("filter_speed.py", "--no-long", "--no-pin", "--no-peers")
    assert r["benchmark"] == "filter_speed" and len(r["results"]) == 2
    row = r["results"][0]
    for case in ("shared", "general", "missing_shared", "missing_per_sequence"):
        for ours in ("reference", "torch64", "torch32"):
            assert row[f"{ours}_{case}"] > 0 and row[f"{ours}_{case}_vs_filterpy"] > 0
    assert row["torch32_forward_backward"] > 0


@pytest.mark.slow
def test_policy_speed_tiny_prints_its_ratios() -> None:
    r = _run("policy_speed.py")
    res = r["results"]["4"]
    assert {"ff", "lstm", "dkf", "dkf_innovation"} <= set(res)
    assert res["dkf"]["fwd_bwd_over_lstm"] > 0
