"""Evaluation (layer 6): offline and online, under shift, against filterpy, and the reproduction.

The entry points, importable from here (loaded on first use, so that ``kalmanbc.evaluation.
reproduce``'s settings load neither torch nor the environments):

* :func:`evaluate` (``kalmanbc evaluate``), :func:`evaluate_offline`, :func:`evaluate_online`;
* :func:`shift_sweep` (``kalmanbc shift``);
* :func:`monitor_episodes` (``kalmanbc monitor run``'s per-episode statistics);
* :func:`run_validation` (``kalmanbc validate``);
* :mod:`~kalmanbc.evaluation.reproduce` (``kalmanbc reproduce``).
"""

from __future__ import annotations

import importlib
from typing import Any

#: public name -> the module that defines it
_EXPORTS = {
    "evaluate": "kalmanbc.evaluation.evaluate",
    "evaluate_offline": "kalmanbc.evaluation.evaluate",
    "resolve_target": "kalmanbc.evaluation.evaluate",
    "evaluate_online": "kalmanbc.evaluation.online",
    "shift_sweep": "kalmanbc.evaluation.shift",
    "monitor_episodes": "kalmanbc.evaluation.monitor",
    "run_validation": "kalmanbc.evaluation.validate",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'kalmanbc.evaluation' has no attribute {name!r}")
