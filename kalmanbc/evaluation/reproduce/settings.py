"""The reproduction's settings, models, stages, scales and output paths.

A setting is a gymnasium environment with its wrappers and the models' hyperparameters,
``kalmanbc/configs/<setting>.json``; the models are the registered policies
(:data:`kalmanbc.core.registry.POLICY_NAMES`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

from kalmanbc.core.checks import check_optional_positive_int, check_positive_int
from kalmanbc.core.registry import DISPLAY_NAMES, POLICY_NAMES

SETTINGS = ("cartpole-v0", "acrobot-v1", "cartpole-v1-masked", "cartpole-v1-masked-noise")
MODELS = POLICY_NAMES
MODEL_NAMES = DISPLAY_NAMES
STAGES = ("collect", "train", "evaluate", "report")


@dataclass(frozen=True)
class Scale:
    """How big a run is. ``max_epochs`` caps every model's configured epochs (None: no cap)."""

    train_episodes: int = 800
    test_episodes: int = 400
    trials: int = 10
    online_episodes: int = 1000
    max_epochs: int | None = None
    online_envs: int = 250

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
#: ``--quick``: the same pipeline, smaller everywhere (under 5 minutes on 2 cores).
QUICK = Scale(
    train_episodes=200,
    test_episodes=50,
    trials=2,
    online_episodes=100,
    max_epochs=4,
    online_envs=100,
)


def load_setting(name: str) -> dict[str, Any]:
    """The packaged configuration ``kalmanbc/configs/<name>.json`` of a setting."""
    if name not in SETTINGS:
        raise ValueError(f"setting must be one of {SETTINGS}, got {name!r}")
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
