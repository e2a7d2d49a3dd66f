"""The ``kalmanbc`` command.

One module per group of subcommands (:mod:`.data`: expert, collect; :mod:`.dataset`: dataset;
:mod:`.training`: train, tune; :mod:`.evaluation`: validate, evaluate, shift, reproduce), each
with an ``add_<name>(sub)`` function that declares a subcommand's arguments and sets ``func``; the
library does the work, these modules only parse and print. Imports of the heavy layers happen
inside the handlers so that ``kalmanbc --help`` is instant.

Errors: every expected fault (bad input or data, a damaged file, a full, read-only or missing
destination, a directory another run holds: ``ValueError`` and ``OSError``) ends the command with
ONE line on stderr, ``kalmanbc COMMAND: error: ...``, naming the path and the cause, and exit
status 2; ``--debug`` or ``KALMANBC_DEBUG=1`` shows the traceback instead. A closed stdout
(``kalmanbc dataset info FILE | head``) ends the command quietly. Ctrl-C (SIGINT) ends it with
one line, ``kalmanbc COMMAND: interrupted`` and how to resume where that applies (a handler sets
``args.on_interrupt``), and exit status 130. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from kalmanbc import __version__
from kalmanbc.cli.data import add_collect, add_expert
from kalmanbc.cli.dataset import add_dataset
from kalmanbc.cli.evaluation import add_evaluate, add_reproduce, add_shift, add_validate
from kalmanbc.cli.monitor import add_monitor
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
    add_monitor,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="kalmanbc",
        description="Offline reinforcement learning with Kalman filters.",
    )
    parser.add_argument("--version", action="version", version=f"kalmanbc {__version__}")
    parser.add_argument(
        "--debug",
        action="store_true",
        help="show the traceback of an error (also KALMANBC_DEBUG=1)",
    )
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


def error_line(exc: BaseException) -> str:
    """One line naming the path and the cause of an expected fault."""
    if isinstance(exc, OSError) and exc.strerror:
        where = " -> ".join(str(f) for f in (exc.filename, exc.filename2) if f is not None)
        text = f"{where}: {exc.strerror}" if where else exc.strerror
    else:
        text = str(exc) or type(exc).__name__
    return " ".join(text.split())  # one line, whatever the message held


def _debug(args: argparse.Namespace | None = None) -> bool:
    return bool(getattr(args, "debug", False)) or os.environ.get("KALMANBC_DEBUG", "") not in (
        "",
        "0",
    )


def _stdout_closed() -> int:
    # The reader went away (`| head`): say nothing more, and keep the interpreter's final flush
    # from raising again on the dead pipe.
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 141  # 128 + SIGPIPE, what a shell reports for a command killed by it


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # for provenance (command_line)
    if args.threads < 1:
        print(f"kalmanbc: error: --threads: expected >= 1, got {args.threads}", file=sys.stderr)
        return 2
    try:
        import torch

        torch.set_num_threads(args.threads)
        if getattr(args, "imports", None):
            from kalmanbc.data.envs import import_modules

            import_modules(args.imports)
        rc = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not at exit
        return rc
    except BrokenPipeError:
        return _stdout_closed()
    except KeyboardInterrupt:
        if _debug(args):
            raise
        # Every write is atomic and every run resumable: say how to go on, no traceback.
        hint = getattr(args, "on_interrupt", None)
        hint = hint() if callable(hint) else hint
        print(f"kalmanbc {args.command}: interrupted" + (f"; {hint}" if hint else ""),
              file=sys.stderr)  # fmt: skip
        return 130  # 128 + SIGINT, what a shell reports for a command stopped by Ctrl-C
    except (ValueError, OSError) as exc:  # json.JSONDecodeError is a ValueError
        if _debug(args):
            raise
        print(f"kalmanbc {args.command}: error: {error_line(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
