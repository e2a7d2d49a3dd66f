"""Where the time of ``kalmanbc reproduce`` goes: by stage, by setting and by model.

    python benchmarks/reproduce_profile.py --run DIR          # reproduce --quick into DIR first
    python benchmarks/reproduce_profile.py DIR --json > benchmarks/results_reproduce_profile.json

It reads what a reproduction writes (``DIR/timings.json``, ``DIR/data/*.json``, and per trial
``runs/SETTING/MODEL/trialK/result.json`` and ``eval.json``) and sums each task's own seconds:
collecting a dataset, training a model (its ``wall_s``), and evaluating it offline (the test
metrics, the calibrators' selection, the probe) and online per deployment mode. A task runs in
one single-threaded worker, so its seconds are CPU seconds of that worker; their total is what
``--workers`` divides. ``largest`` lists the items by their share of that total, which is the
list to attack first. ``--run`` makes the small-scale reproduction itself (``--quick``, the
given ``--workers``) when DIR holds none yet.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any


def _read(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SystemExit(f"reproduce_profile: {path}: not a readable JSON file ({exc})") from None


def profile(out: Path) -> dict[str, Any]:
    """The profile of the reproduction in ``out`` (see the module docstring)."""
    timings = _read(out / "timings.json")
    last = timings[-1] if isinstance(timings, list) else timings
    collect = {p.stem: float(_read(p)["seconds"]) for p in sorted((out / "data").glob("*.json"))}
    train: dict[str, dict[str, float]] = defaultdict(dict)
    offline: dict[str, dict[str, float]] = defaultdict(dict)
    online: dict[str, dict[str, dict[str, float]]] = defaultdict(lambda: defaultdict(dict))
    trials: dict[str, int] = defaultdict(int)
    for trial in sorted((out / "runs").glob("*/*/trial*")):
        setting, model = trial.parent.parent.name, trial.parent.name
        key = f"{setting}/{model}"
        trials[key] += 1
        if (trial / "result.json").is_file():
            t = float(_read(trial / "result.json")["wall_s"])
            train[setting][model] = train[setting].get(model, 0.0) + t
        if (trial / "eval.json").is_file():
            ev = _read(trial / "eval.json")
            off = float(ev["offline_seconds"])
            offline[setting][model] = offline[setting].get(model, 0.0) + off
            for mode, rep in ev["online"].items():
                prev = online[setting][model].get(mode, 0.0)
                online[setting][model][mode] = prev + float(rep["seconds"])
    items: list[tuple[str, float]] = [(f"collect {k}", v) for k, v in collect.items()]
    for setting, models in train.items():
        items += [(f"train {setting} {m}", v) for m, v in models.items()]
    for setting, models in offline.items():
        items += [(f"evaluate offline {setting} {m}", v) for m, v in models.items()]
    for setting, models in online.items():
        for m, modes in models.items():
            items += [(f"evaluate online {setting} {m} {mode}", v) for mode, v in modes.items()]
    total = sum(v for _, v in items)
    by_model: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for setting in set(train) | set(offline) | set(online):
        for m, v in train.get(setting, {}).items():
            by_model[m]["train"] += v
        for m, v in offline.get(setting, {}).items():
            by_model[m]["evaluate_offline"] += v
        for m, modes in online.get(setting, {}).items():
            by_model[m]["evaluate_online"] += sum(modes.values())
    stage_tasks = {
        "collect": sum(collect.values()),
        "train": sum(v for ms in train.values() for v in ms.values()),
        "evaluate_offline": sum(v for ms in offline.values() for v in ms.values()),
        "evaluate_online": sum(
            v for ms in online.values() for md in ms.values() for v in md.values()
        ),
    }
    largest = sorted(items, key=lambda kv: -kv[1])
    return {
        "benchmark": "reproduce_profile",
        "unit": "seconds of each task's own (single-threaded) worker, summed",
        "command": last.get("command"),
        "workers": last.get("workers"),
        "stage_wall_s": {k: v.get("wall_s") for k, v in last.get("stages", {}).items()},
        "wall_s": last.get("wall_s"),
        "task_seconds_total": total,
        "task_seconds_by_stage": stage_tasks,
        "task_seconds_by_model": {m: dict(v) for m, v in sorted(by_model.items())},
        "trials": dict(trials),
        "train": {s: dict(v) for s, v in train.items()},
        "evaluate_offline": {s: dict(v) for s, v in offline.items()},
        "evaluate_online": {s: {m: dict(md) for m, md in v.items()} for s, v in online.items()},
        "collect": collect,
        "largest": [
            {"item": k, "seconds": round(v, 2), "share": round(v / total, 4) if total else 0.0}
            for k, v in largest[:15]
        ],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path, help="a reproduction's output directory")
    p.add_argument("--run", action="store_true", help="run reproduce --quick into it first")
    p.add_argument("--workers", type=int, default=2, help="with --run (default 2)")
    p.add_argument("--json", action="store_true", help="print the profile as JSON")
    args = p.parse_args()
    if args.run and not (args.out / "timings.json").is_file():
        cmd = [sys.executable, "-m", "kalmanbc", "reproduce", "--quick", "--out", str(args.out)]
        subprocess.run([*cmd, "--workers", str(args.workers)], check=True)
    prof = profile(args.out)
    if args.json:
        print(json.dumps(prof, indent=1))
        return
    print(
        f"{prof['command']}: {prof['wall_s']} s wall, {prof['task_seconds_total']:.0f} s of tasks"
    )
    for stage, s in prof["task_seconds_by_stage"].items():
        print(f"  {stage:<17} {s:8.1f} s  ({s / prof['task_seconds_total']:.0%})")
    for row in prof["largest"]:
        print(f"  {row['share']:6.1%}  {row['seconds']:8.1f} s  {row['item']}")


if __name__ == "__main__":
    main()
