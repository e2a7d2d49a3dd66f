"""The reproduction's settings, models, stages, scales and output paths.

A setting is a gymnasium environment with its wrappers and the models' hyperparameters,
``kalmanbc/configs/<setting>.json``; the models are the registered policies
(:data:`kalmanbc.core.registry.POLICY_NAMES`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from kalmanbc.core.checks import check_optional_positive_int, check_positive_int
from kalmanbc.core.registry import DISPLAY_NAMES, POLICY_NAMES

__all__ = [
    "ALL_SETTINGS",
    "FULL",
    "HARD_SETTING",
    "LUNAR_SETTING",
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

SETTINGS = (
    "cartpole-v0",
    "acrobot-v1",
    "cartpole-v1-masked",
    "cartpole-v1-masked-noise",
    "cartpole-v1-masked-noise-0.01",
)
#: Settings run only when named (``--settings``), so that the default run keeps its time budget:
#: LunarLander-v3 with its velocities masked needs gymnasium's ``box2d`` extra and about as much
#: compute as the five settings above together.
LUNAR_SETTING = "lunarlander-v3-masked"
OPTIONAL_SETTINGS = (LUNAR_SETTING,)
#: Every setting that ``--settings`` accepts.
ALL_SETTINGS = SETTINGS + OPTIONAL_SETTINGS
#: The harder masked level: observation noise std 0.01, where the 500-step cap binds for no model
#: (kalmanbc/configs/cartpole-v1-masked-noise-0.01.json says how it was chosen).
HARD_SETTING = "cartpole-v1-masked-noise-0.01"
MODELS = POLICY_NAMES
MODEL_NAMES = DISPLAY_NAMES
STAGES = ("collect", "train", "evaluate", "report")


@dataclass(frozen=True)
class Scale:
    """How big a run is. ``max_epochs`` caps every model's configured epochs (None: no cap)."""

    # "help" is the command line's help text (kalmanbc reproduce builds its options from these).
    train_episodes: int = field(default=800, metadata={"help": "expert episodes for training"})
    test_episodes: int = field(default=400, metadata={"help": "expert episodes for the test set"})
    trials: int = field(default=10, metadata={"help": "independent training seeds per model"})
    online_episodes: int = field(default=1000, metadata={"help": "online episodes per trial"})
    max_epochs: int | None = field(default=None, metadata={"help": "cap on every model's epochs"})
    online_envs: int = field(default=250, metadata={"help": "environments stepped at once online"})

    def __post_init__(self) -> None:
        for name in ("train_episodes", "test_episodes", "trials", "online_episodes", "online_envs"):
            check_positive_int(name, getattr(self, name))
        if self.train_episodes < 2:
            raise ValueError(
                f"train_episodes must be >= 2 (a validation split by episode), got "
                f"{self.train_episodes}"
            )
        check_optional_positive_int("max_epochs", self.max_epochs)


#: The thesis's setup: 800 / 400 episodes, 10 trials, 1,000 online episodes.
FULL = Scale()
#: ``--quick``: the same pipeline and the same configurations (every model trains its configured
#: epochs: capping them changed the models and with them the ranking) on less data, fewer trials
#: and fewer online episodes (under 5 minutes on 2 cores).
QUICK = Scale(
    train_episodes=200,
    test_episodes=50,
    trials=2,
    online_episodes=100,
    online_envs=100,
)


def load_setting(name: str) -> dict[str, Any]:
    """The packaged configuration ``kalmanbc/configs/<name>.json`` of a setting."""
    if name not in ALL_SETTINGS:
        raise ValueError(f"setting must be one of {ALL_SETTINGS}, got {name!r}")
    text = resources.files("kalmanbc").joinpath("configs", f"{name}.json").read_text()
    cfg = json.loads(text)
    missing = [k for k in ("env_id", "wrappers", "seeds", "models", "title") if k not in cfg]
    if missing or set(cfg["models"]) != set(MODELS):
        raise ValueError(
            f"kalmanbc/configs/{name}.json: needs keys env_id, wrappers, seeds, models, title and "
            f"a model entry for each of {MODELS}; missing {missing}, models {sorted(cfg['models'])}"
        )
    return cfg


def scale_from(quick: bool, **overrides: Any) -> Scale:
    """``FULL`` or ``QUICK`` with the given fields replaced (None values are ignored)."""
    base = QUICK if quick else FULL
    given = {k: v for k, v in overrides.items() if v is not None}
    return replace(base, **given)


def run_paths(out: Path, setting: str, model: str | None = None, trial: int | None = None) -> Any:
    """``{"train": path, "test": path}`` of a setting's datasets, or the run directory of one
    model's trial: ``data/<setting>_<split>.npz``, ``runs/<setting>/<model>/trial<k>``."""
    if model is None:
        return {s: out / "data" / f"{setting}_{s}.npz" for s in ("train", "test")}
    return out / "runs" / setting / model / f"trial{trial}"
