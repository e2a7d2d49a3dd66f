"""Robustness to distribution shift: trained policies played online over a grid of shifts.

Each axis of the grid changes one thing of the environment a policy was trained in, one value at
a time, the rest held at the training setting: a simulator constant (``length``, CartPole's HALF
pole length, 0.5 by default; ``masspole``; any numeric attribute of the unwrapped environment) or
the observation noise std (axis ``noise``). At every value each policy plays the same
``n_episodes`` episodes (same reset seeds, so the policies are compared on common random numbers)
through :func:`kalmanbc.evaluation.online.evaluate_online`, in the training data's wrappers with
the shift applied (:func:`kalmanbc.data.envs.shift_wrappers`: a masked policy stays masked).

:func:`shift_sweep` returns the results; :func:`write_shift_report` writes ``shift.json``,
``shift.md`` (one table per axis: mean return per episode ± standard error) and ``shift.png``
(return against shift, one panel per axis, the training value dashed).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kalmanbc._io import atomic_write_json, atomic_write_text, save_png
from kalmanbc.core.checks import check_choice
from kalmanbc.core.progress import progress_bar
from kalmanbc.core.rollout import ONLINE_SEED

__all__ = [
    "NOISE_AXIS",
    "ShiftAxis",
    "parse_axis",
    "plot_shift",
    "render_shift_markdown",
    "shift_sweep",
    "write_shift_report",
]

#: The axis name that varies the observation noise std instead of a simulator constant.
NOISE_AXIS = "noise"


@dataclass(frozen=True)
class ShiftAxis:
    """One axis of the grid: ``name`` (a simulator constant, or ``"noise"``) and its values."""

    name: str
    values: tuple[float, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.isidentifier():
            raise ValueError(f"shift axis name must be an identifier, got {self.name!r}")
        if not self.values or not all(
            isinstance(v, (int, float)) and math.isfinite(v) for v in self.values
        ):
            raise ValueError(
                f"shift axis {self.name}: expected finite numbers, got {list(self.values)!r}"
            )
        if self.name == NOISE_AXIS and min(self.values) < 0:
            raise ValueError(f"shift axis noise: std must be >= 0, got {list(self.values)!r}")

    @property
    def kind(self) -> str:
        return "noise" if self.name == NOISE_AXIS else "physics"

    def shift(self, value: float) -> dict[str, Any]:
        """The keyword arguments of :func:`~kalmanbc.data.envs.shift_wrappers` for ``value``."""
        if self.kind == "noise":
            return {"noise": float(value)}
        return {"physics": {self.name: float(value)}}


def parse_axis(text: str) -> ShiftAxis:
    """``"length=0.25,0.5,1.0"`` -> ``ShiftAxis("length", (0.25, 0.5, 1.0))``."""
    name, sep, values = text.partition("=")
    try:
        parsed = tuple(float(v) for v in values.split(",") if v.strip())
    except ValueError:
        parsed = ()
    if not sep or not name.strip() or not parsed:
        raise ValueError(f"--vary expects NAME=V1,V2,... (e.g. length=0.25,0.5,1), got {text!r}")
    return ShiftAxis(name.strip(), parsed)


def _nominal(env_id: str, wrappers: list[dict[str, Any]], axis: ShiftAxis) -> float | None:
    """The axis's value in the training environment (None if the simulator lacks it)."""
    from kalmanbc.data.envs import make_env

    if axis.kind == "noise":
        noise = [w for w in wrappers if w["kind"] == "noise"]
        if not noise:
            return 0.0
        std = noise[0]["std"]
        return float(std) if not isinstance(std, list) else None
    env = make_env(env_id, wrappers)
    try:
        value = getattr(env.unwrapped, axis.name, None)
    finally:
        env.close()
    return float(value) if isinstance(value, (int, float)) else None


def shift_sweep(
    targets: Mapping[str, str | Path],
    axes: Sequence[ShiftAxis],
    n_episodes: int = 200,
    seed: int = ONLINE_SEED,
    mode: str | None = None,
    n_envs: int = 100,
    progress: bool = False,
) -> dict[str, Any]:
    """Play every policy of ``targets`` (label -> run directory or policy file) at every value of
    every axis; the environment and wrappers are each policy's training data's. ``mode``:
    ``None`` deploys each policy as it was trained
    (:func:`kalmanbc.policies.deployment.default_mode`: a DKF trained on whole episodes streams),
    as ``kalmanbc evaluate`` does, so the sweep's training value replays ``evaluate``'s episodes;
    ``"window"`` or ``"stream"`` imposes one mode on every policy.

    Returns ``{"env_id", "n_episodes", "seed", "mode" (None: as trained), "policies": {label:
    {target, kind, wrappers, mode}}, "axes": [{"name", "kind", "nominal", "values", "results":
    {label: [{value, mean_return, stderr_return, min_return, max_return, wrappers}]}}]}``.
    """
    from kalmanbc.data import load_dataset
    from kalmanbc.data.envs import env_info, shift_wrappers
    from kalmanbc.evaluation.evaluate import resolve_target
    from kalmanbc.evaluation.online import environment_of, evaluate_online
    from kalmanbc.policies import load_policy
    from kalmanbc.policies.deployment import MODES, default_mode

    if mode is not None:  # None: each policy as it was trained
        check_choice("mode", mode, MODES)
    if not targets:
        raise ValueError("targets: expected at least one run directory or policy file")
    if not axes:
        raise ValueError("axes: expected at least one shift axis (--vary NAME=V1,V2,...)")
    names = [a.name for a in axes]
    if len(set(names)) != len(names):
        raise ValueError(f"axes: each name at most once, got {names}")
    loaded: dict[str, tuple[Any, str, list[dict[str, Any]]]] = {}
    for label, target in targets.items():
        tgt = resolve_target(target)
        if tgt.train_dataset is None or not tgt.train_dataset.is_file():
            raise ValueError(
                f"{label} ({target}): its training dataset is not reachable, so its environment "
                "is unknown"
            )
        env_id, wrappers = environment_of(load_dataset(tgt.train_dataset).metadata)
        loaded[label] = (load_policy(tgt.policy_path), env_id, wrappers)
    envs = sorted({env for _, env, _ in loaded.values()})
    if len(envs) != 1:
        raise ValueError(f"targets: the policies were trained in different environments {envs}")
    env_id = envs[0]
    # Every shifted spec is built (and so checked) before any episode is played.
    plan = [
        (axis, v, label, shift_wrappers(w, **axis.shift(v)))
        for axis in axes
        for v in axis.values
        for label, (_, _, w) in loaded.items()
    ]
    for _, _, _, spec in plan:
        env_info(env_id, spec)  # an unknown constant fails here, before any episode
    first_wrappers = next(iter(loaded.values()))[2]
    results: dict[str, Any] = {
        "env_id": env_id,
        "n_episodes": int(n_episodes),
        "seed": int(seed),
        "mode": mode,
        "policies": {
            label: {
                "target": str(targets[label]),
                "kind": p.kind,
                "wrappers": w,
                "mode": default_mode(p) if mode is None else mode,
            }
            for label, (p, _, w) in loaded.items()
        },
        "axes": [
            {
                "name": a.name,
                "kind": a.kind,
                "nominal": _nominal(env_id, first_wrappers, a),
                "values": list(a.values),
                "results": {label: [] for label in loaded},
            }
            for a in axes
        ],
    }
    by_name = {a["name"]: a for a in results["axes"]}
    bar = progress_bar(len(plan), "shift", unit="evaluation", enabled=progress)
    try:
        for axis, value, label, spec in plan:
            on = evaluate_online(
                loaded[label][0],
                env_id,
                spec,
                n_episodes=n_episodes,
                seed=seed,
                mode=mode,
                n_envs=n_envs,
            )
            by_name[axis.name]["results"][label].append(
                {
                    "value": float(value),
                    **{
                        k: on[k]
                        for k in ("mean_return", "stderr_return", "min_return", "max_return")
                    },
                    "wrappers": spec,
                }
            )
            bar.update(1)
    finally:
        bar.close()
    return results


def render_shift_markdown(results: Mapping[str, Any]) -> str:
    """One table per axis: a row per value, a column per policy (mean ± s.e. per episode)."""
    labels = list(results["policies"])
    if results["mode"] is not None:
        modes = f"{results['mode']} mode"
    else:
        modes = "each policy deployed as trained: " + ", ".join(
            f"{label} {p.get('mode', 'window')}" for label, p in results["policies"].items()
        )
    lines = [
        f"# Return under distribution shift: `{results['env_id']}`",
        "",
        f"Each cell: mean return per episode ± standard error over {results['n_episodes']} "
        f"episodes (seed {results['seed']}, {modes}; every policy and value plays "
        "the same reset seeds). One thing changes per axis; the rest is the training setting.",
        "",
    ]
    for ax in results["axes"]:
        nominal = ax["nominal"]
        lines += [
            f"## {ax['name']} ({ax['kind']}; training value "
            f"{'n/a' if nominal is None else f'{nominal:g}'})",
            "",
            "| " + " | ".join([ax["name"], *labels]) + " |",
            "|" + "---|" * (len(labels) + 1),
        ]
        for i, value in enumerate(ax["values"]):
            cells = [
                f"{r['mean_return']:.1f} ± {r['stderr_return']:.1f}"
                for r in (ax["results"][label][i] for label in labels)
            ]
            mark = " (training)" if nominal is not None and math.isclose(value, nominal) else ""
            lines.append("| " + " | ".join([f"{value:g}{mark}", *cells]) + " |")
        lines.append("")
    return "\n".join(lines)


def plot_shift(path: str | Path, results: Mapping[str, Any]) -> Path:
    """``shift.png``: mean return ± s.e. against each axis's values, a line per policy, the
    training value as a dashed line; written atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    axes_res = results["axes"]
    fig = Figure(figsize=(4.6 * len(axes_res), 3.9), layout="constrained")
    FigureCanvasAgg(fig)
    panels = fig.subplots(1, len(axes_res), squeeze=False)[0]
    for ax, res in zip(panels, axes_res, strict=True):
        for label, rows in res["results"].items():
            ax.errorbar(
                [r["value"] for r in rows],
                [r["mean_return"] for r in rows],
                yerr=[r["stderr_return"] for r in rows],
                marker="o",
                linewidth=1.8,
                capsize=3,
                label=label,
            )
        if res["nominal"] is not None:
            ax.axvline(res["nominal"], color="gray", linestyle="--", linewidth=1, label="training")
        xlabel = "observation noise std" if res["kind"] == "noise" else res["name"]
        ax.set(xlabel=xlabel, ylabel="return per episode", title=f"shift in {res['name']}")
        ax.legend(fontsize=8, framealpha=0.9)
    fig.suptitle(f"{results['env_id']}: {results['n_episodes']} episodes per point, ± s.e.")
    path = Path(path)
    save_png(fig, path, dpi=100)
    return path


def write_shift_report(out_dir: str | Path, results: Mapping[str, Any]) -> dict[str, Path]:
    """Write ``shift.json``, ``shift.md`` and ``shift.png`` into ``out_dir``; their paths."""
    out = Path(out_dir)
    paths = {"json": out / "shift.json", "markdown": out / "shift.md", "png": out / "shift.png"}
    atomic_write_json(paths["json"], results)
    atomic_write_text(paths["markdown"], render_shift_markdown(results))
    plot_shift(paths["png"], results)
    return paths
