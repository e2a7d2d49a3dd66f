"""The ``kalmanbc`` command.

One module per group of subcommands (:mod:`.data`: expert, collect, dataset; :mod:`.training`:
train, tune; :mod:`.evaluation`: validate, evaluate, shift, reproduce), each with an
``add_<name>(sub)`` function that declares a subcommand's arguments and sets ``func``; the
library does the work, these modules only parse and print. Imports of the heavy layers happen
inside the handlers so that ``kalmanbc --help`` is instant.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from kalmanbc import __version__
from kalmanbc.cli.data import add_collect, add_dataset, add_expert
from kalmanbc.cli.evaluation import add_evaluate, add_reproduce, add_shift, add_validate
from kalmanbc.cli.training import add_train, add_tune

__all__ = ["build_parser", "main"]


# --------------------------------------------------------------------------- main
_COMMANDS = (
    add_validate,
    add_expert,
    add_collect,
    add_dataset,
    add_train,
    add_tune,
    add_evaluate,
    add_shift,
    add_reproduce,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="kalmanbc",
        description="Offline reinforcement learning with Kalman filters.",
    )
    parser.add_argument("--version", action="version", version=f"kalmanbc {__version__}")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads for every subcommand (default 1: the filters' per-step ops "
        "are tiny, and extra threads on a busy machine cost more than they give; the worker "
        "processes of tune and reproduce run one thread each)",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in _COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads < 1:
        print(f"kalmanbc: error: --threads: expected >= 1, got {args.threads}", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(args.threads)
    try:
        if getattr(args, "imports", None):
            from kalmanbc.data.envs import import_modules

            import_modules(args.imports)
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:
        # Bad input from the user: say what is wrong, without a traceback.
        print(f"kalmanbc {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
