"""``kalmanbc dataset``: the subcommands that read, combine and convert dataset files.

``dataset info FILE`` (the summary of a dataset file: its episodes, transitions, returns and
metadata), ``dataset merge SOURCE... --out FILE`` (one dataset from several, with shares),
``dataset export-minari FILE --dataset-id ID`` and ``dataset import-minari ID --out FILE``
(the Minari format; needs the ``minari`` extra). The datasets themselves are made by
``kalmanbc collect`` (:mod:`kalmanbc.cli.data`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from kalmanbc.cli._common import add_json_arg, command_line, print_json

__all__ = ["add_dataset"]


def add_dataset(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "dataset",
        help="inspect datasets; Minari export/import",
        description="Inspect kalmanbc datasets; export them to / import them "
        "from Minari (needs the 'minari' extra).",
    )
    dsub = p.add_subparsers(dest="dataset_command", required=True, metavar="ACTION")
    i = dsub.add_parser(
        "info",
        help="episodes, transitions, returns and metadata",
        description="Print episodes, transitions, returns (mean, min, max) and "
        "the metadata of a dataset file.",
    )
    i.add_argument("file", help="dataset .npz")
    add_json_arg(i, "the summary")
    i.set_defaults(func=_run_dataset_info)
    x = dsub.add_parser(
        "export-minari",
        help="write a dataset as a local Minari dataset",
        description="Write FILE as the local Minari dataset --dataset-id (under "
        "$MINARI_DATASETS_PATH, default ~/.minari/datasets).",
    )
    x.add_argument("file", help="dataset .npz")
    x.add_argument("--dataset-id", required=True, help="e.g. kalmanbc/cartpole-expert-v0")
    x.add_argument("--author", help="recorded in the Minari metadata")
    x.set_defaults(func=_run_dataset_export_minari)
    m = dsub.add_parser(
        "import-minari",
        help="read a local Minari dataset into a .npz",
        description="Read the local Minari dataset DATASET_ID (discrete actions,"
        " vector observations) and write it as a kalmanbc dataset.",
    )
    m.add_argument("dataset_id", help="a local Minari dataset id")
    m.add_argument("--out", required=True, help="dataset .npz to write")
    m.set_defaults(func=_run_dataset_import_minari)
    g = dsub.add_parser(
        "merge",
        help="merge datasets of one environment in stated proportions",
        description="Draw round(p N) episodes (without replacement, --seed) from each FILE:p and "
        "write them as one dataset; the proportions sum to 1, N (--episodes) defaults to the "
        "largest every file can supply. The metadata records each episode's source (file, "
        "sha256, episode ids) and the data's mean return. Example, the 'mixed' dataset: "
        "kalmanbc dataset merge random.npz:0.5 expert.npz:0.5 --out mixed.npz",
    )
    g.add_argument("sources", nargs="+", metavar="FILE:P", help="a dataset and its share")
    g.add_argument("--out", required=True, help="dataset .npz to write")
    g.add_argument("--episodes", type=int, help="episodes of the merge (the most available)")
    g.add_argument("--seed", type=int, default=0, help="seed of the draw (0)")
    add_json_arg(g, "the summary")
    g.set_defaults(func=_run_dataset_merge)


def _merge_source(text: str) -> tuple[str, float]:
    path, sep, share = text.rpartition(":")
    try:
        value = float(share)
    except ValueError:
        value = float("nan")
    if not sep or not path or not value == value:
        raise ValueError(f"merge source: expected FILE:PROPORTION (e.g. a.npz:0.5), got {text!r}")
    return path, value


def _run_dataset_merge(args: argparse.Namespace) -> int:
    from kalmanbc._io import check_writable
    from kalmanbc.data.dataset import load_dataset
    from kalmanbc.data.recipes import describe_file, merge

    specs = [_merge_source(t) for t in args.sources]
    out = check_writable(args.out, "--out")
    for path, _ in specs:
        if Path(path).exists() and out.exists() and os.path.samefile(path, out):
            raise ValueError(f"--out {args.out} is one of the merged files ({path})")
    sources = [(describe_file(p, load_dataset(p)), share, Path(p).name) for p, share in specs]
    ds = merge(sources, n_episodes=args.episodes, seed=args.seed)
    # the sources and --out by their names, not the machine's paths to them
    ds.metadata["command"] = command_line(
        args,
        {"--episodes": ds.n_episodes, "--seed": args.seed, "--out": out.name},
        positional=lambda word: Path(word).name,
    )
    ds.save(out)
    summary = {
        "out": str(args.out),
        "episodes": ds.n_episodes,
        "transitions": ds.n_transitions,
        "behaviour_return": ds.metadata["behaviour_return"],
        "sources": [
            {k: src[k] for k in ("label", "episodes", "mean_return")}
            for src in ds.metadata["sources"]
        ],
    }
    if args.json:
        print_json(summary)
        return 0
    parts = ", ".join(
        f"{s['label']} {s['episodes']} (return {s['mean_return']:.2f})" for s in summary["sources"]
    )
    print(
        f"{args.out}: {ds.n_episodes} episodes, {ds.n_transitions} transitions from {parts}; "
        f"behaviour return {summary['behaviour_return']:.2f}"
    )
    return 0


def _run_dataset_info(args: argparse.Namespace) -> int:
    import numpy as np

    from kalmanbc.data.dataset import load_dataset

    s = load_dataset(args.file).summary()
    if args.json:
        print_json(s)
        return 0
    r, meta = s["returns"], s["metadata"]
    print(f"{args.file}")
    print(f"  episodes     {s['episodes']}")
    print(
        f"  transitions  {s['transitions']}  (length mean {s['length']['mean']:.1f}, "
        f"min {s['length']['min']}, max {s['length']['max']})"
    )
    print(
        f"  returns      mean {r['mean_return']:.2f}  std {r['std_return']:.2f}  "
        f"min {r['min_return']:.2f}  max {r['max_return']:.2f}"
    )
    print(
        f"  behaviour    the data's mean return {r['mean_return']:.2f} ± {r['stderr_return']:.2f} "
        "(standard error): what an offline learner must beat"
    )
    if "action_counts" in s:
        print(f"  actions      {s['action_counts']}   true state stored: {s['has_state']}")
    else:
        box, st = s["action_space"], s["action_stats"]
        print(
            f"  actions      continuous {box['shape']} in [{box['low']}, {box['high']}]: mean "
            f"{_rounded(st['mean'])}, std {_rounded(st['std'])}, min {_rounded(st['min'])}, max "
            f"{_rounded(st['max'])}   true state stored: {s['has_state']}"
        )
    print("  metadata")
    for key in sorted(meta):
        value = meta[key]
        if key == "episode_source" and isinstance(value, list):
            ids, n = np.unique(value, return_counts=True)
            counts = {int(k): int(c) for k, c in zip(ids, n, strict=True)}
            print(f"    {key}: episodes per source {counts}")
            continue
        print(f"    {key}: {json.dumps(value, sort_keys=True)}")
    return 0


def _rounded(values: list[float]) -> list[float]:
    return [round(float(v), 3) for v in values]


def _minari_missing(exc: ImportError, command: str) -> int:
    print(f"kalmanbc dataset {command}: error: {exc}", file=sys.stderr)
    return 2


def _run_dataset_export_minari(args: argparse.Namespace) -> int:
    from kalmanbc.data.dataset import load_dataset

    try:
        from kalmanbc.data.minari_io import check_export_destination, export_minari

        check_export_destination(args.dataset_id, args.file)  # before the dataset is read
        mds = export_minari(load_dataset(args.file), args.dataset_id, author=args.author)
    except ImportError as exc:
        return _minari_missing(exc, "export-minari")
    print(
        f"wrote Minari dataset {args.dataset_id}: {mds.total_episodes} episodes, "
        f"{mds.total_steps} steps"
    )
    return 0


def _run_dataset_import_minari(args: argparse.Namespace) -> int:
    from kalmanbc._io import check_writable

    check_writable(args.out, "--out")
    try:
        from kalmanbc.data.minari_io import check_import_destination, import_minari

        check_import_destination(args.dataset_id, args.out)  # before the dataset is read
        ds = import_minari(args.dataset_id)
    except ImportError as exc:
        return _minari_missing(exc, "import-minari")
    ds.save(args.out)
    print(f"wrote {args.out}: {ds.n_episodes} episodes, {ds.n_transitions} transitions")
    return 0
