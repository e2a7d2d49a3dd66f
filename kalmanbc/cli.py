"""The ``kalmanbc`` command.

Each subcommand has an ``_add_<name>(sub)`` function that declares its arguments and sets
``func``; the library does the work, this module only parses and prints. Imports of the heavy layers
happen inside the handlers so that ``kalmanbc --help`` is instant.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from kalmanbc import __version__


def _print_json(obj: object) -> None:
    from kalmanbc._io import _json_default

    print(json.dumps(obj, indent=2, sort_keys=True, default=_json_default))


# --------------------------------------------------------------------------- validate
def _add_validate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "validate",
        help="compare the numpy and torch Kalman filters (and the DKF) with filterpy",
        description="Compare the reference and torch Kalman filters with filterpy on random "
        "linear-Gaussian systems; exit non-zero on any failure.",
    )
    p.add_argument("--cases", type=int, default=500, help="number of random systems (default 500)")
    p.add_argument("--max-length", type=int, default=1000, help="longest sequence (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random systems")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_validate)


def _run_validate(args: argparse.Namespace) -> int:
    from kalmanbc.evaluation.validate import format_table, run_validation

    report = run_validation(
        n_cases=args.cases, max_length=args.max_length, seed=args.seed, progress=not args.quiet
    )
    if args.json:
        _print_json(report)
    else:
        print(format_table(report))
    return 0 if report["passed"] else 1


# --------------------------------------------------------------------------- main
_COMMANDS = (_add_validate,)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="kalmanbc",
        description="Offline reinforcement learning with Kalman filters.",
    )
    parser.add_argument("--version", action="version", version=f"kalmanbc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in _COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:
        # Bad input from the user: say what is wrong, without a traceback.
        print(f"kalmanbc {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
