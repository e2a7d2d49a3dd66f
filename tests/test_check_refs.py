"""tools/check_refs.py: the names it finds, and which resolve."""

from __future__ import annotations

import importlib.util
from pathlib import Path

_SPEC = importlib.util.spec_from_file_location(
    "check_refs", Path(__file__).resolve().parent.parent / "tools" / "check_refs.py"
)
check_refs = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(check_refs)


def test_names_are_found_and_file_formats_skipped() -> None:
    text = (
        "see `kalmanbc.training.offline_rl.CQLConfig` and kalmanbc.data.transitions. "
        'format "kalmanbc.policy" and kalmanbc.train-checkpoint'
    )
    assert check_refs.names_in(text) == {
        "kalmanbc.training.offline_rl.CQLConfig",
        "kalmanbc.data.transitions",
    }


def test_resolution_imports_the_module_and_reads_attributes() -> None:
    assert check_refs.resolves("kalmanbc.training.offline_rl.CQLConfig")
    assert check_refs.resolves("kalmanbc.evaluation.evaluate_offline")
    assert check_refs.resolves("kalmanbc.calibration.metrics.offline_report")
    assert not check_refs.resolves("kalmanbc.evaluation.metrics")
    assert not check_refs.resolves("kalmanbc.training.offline_rl.NoSuchConfig")
