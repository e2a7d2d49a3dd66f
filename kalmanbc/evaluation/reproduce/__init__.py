"""``kalmanbc reproduce``: the thesis's experiment end to end, over independent trials.

* :mod:`.settings`: the settings (``kalmanbc/configs/<setting>.json``), models, scales
  (:data:`FULL`, :data:`QUICK`) and the output directory's paths (re-exported here);
* :mod:`.pipeline`: :func:`~.pipeline.reproduce`, the four stages (collect, train, evaluate,
  report) in a pool of worker processes, resumable;
* :mod:`.aggregation`: every trial's results into results.json (mean ± standard error across the
  trials) and the targets;
* :mod:`.report`: results.md, rendered from the template ``report.md`` and the data, and the plots.

This file re-exports the settings only, so that reading them (the CLI's help does) loads neither
torch nor the environments; import the stages from their modules.
"""

from kalmanbc.evaluation.reproduce.settings import (
    ALL_SETTINGS,
    FULL,
    MODEL_NAMES,
    MODELS,
    OPTIONAL_SETTINGS,
    QUICK,
    SETTINGS,
    STAGES,
    Scale,
    load_setting,
    run_paths,
    scale_from,
)

__all__ = [
    "ALL_SETTINGS",
    "FULL",
    "MODELS",
    "MODEL_NAMES",
    "OPTIONAL_SETTINGS",
    "QUICK",
    "SETTINGS",
    "STAGES",
    "Scale",
    "load_setting",
    "run_paths",
    "scale_from",
]
