"""Argument helpers the subcommands share: JSON output, wrapper options, list parsers, and
options generated from a config dataclass (:func:`add_dataclass_options`)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
import types
import typing
from collections.abc import Callable, Collection, Mapping, Sequence
from typing import Any

__all__ = [
    "ENV_HELP",
    "add_backend_args",
    "add_dataclass_options",
    "add_import_arg",
    "add_json_arg",
    "add_n_envs_arg",
    "add_online_seed_arg",
    "add_quiet_arg",
    "add_wrapper_args",
    "command_line",
    "dataclass_values",
    "name_list",
    "policy_arg",
    "print_json",
    "seed_list",
    "shown_value",
    "wrappers_from_args",
]


def print_json(obj: object) -> None:
    from kalmanbc._io import json_default

    print(json.dumps(obj, indent=2, sort_keys=True, default=json_default))


def command_line(
    args: argparse.Namespace,
    set_options: Mapping[str, object] | None = None,
    drop: Collection[str] = (),
    positional: Callable[[str], str] | None = None,
) -> str:
    """The command that ran, for a file's provenance: ``shlex.join`` of ``kalmanbc`` and the
    words it was given (``args.argv``, recorded by :func:`kalmanbc.cli.main`).

    ``set_options`` gives options their recorded value (replacing the given one, or added when
    it was not given: a file's own name instead of the machine's path to it, the episodes and
    seed of one of two files written); the options in ``drop`` are left out, with their values
    (options that take one); ``positional`` maps every other word that is not an option (a
    source file's path to its name; it sees the other options' values too, and the command's
    own words). An option is matched by its full spelling, ``--opt value`` or ``--opt=value``.
    """
    words = list(getattr(args, "argv", None) or sys.argv[1:])
    settings = {k: str(v) for k, v in (set_options or {}).items()}
    out: list[str] = []
    i = 0
    while i < len(words):
        word = words[i]
        name, eq, _ = word.partition("=")
        if word.startswith("--") and (name in settings or name in drop):
            if not eq and i + 1 < len(words) and not words[i + 1].startswith("--"):
                i += 1  # the option's value
            if name in settings:
                out += [name, settings.pop(name)]
        elif word.startswith("-"):
            out.append(word)
        else:
            out.append(positional(word) if positional is not None else word)
        i += 1
    for name, value in settings.items():
        out += [name, value]
    return shlex.join(["kalmanbc", *out])


#: ``--env``'s help: gymnasium ids, the module:Id form, --import.
ENV_HELP = (
    "gymnasium id, e.g. CartPole-v1; MODULE:ID imports MODULE first (from the working directory "
    "too), which registers ID; for an ID that a module's import registers, --import MODULE"
)


def add_import_arg(p: argparse.ArgumentParser) -> None:
    """``--import MODULE`` (repeatable): modules imported before the command runs."""
    p.add_argument(
        "--import",
        dest="imports",
        metavar="MODULE",
        action="append",
        default=[],
        help="import MODULE first (repeatable), e.g. one whose import registers your "
        "environment ids with gymnasium.register; the working directory is searched too",
    )


def add_backend_args(p: argparse.ArgumentParser, workers: int, what: str) -> None:
    """``--workers``, ``--backend process|ray`` and ``--address`` (kalmanbc.core.parallel)."""
    p.add_argument(
        "--workers",
        type=int,
        default=workers,
        help=f"{what} run at once: processes, or Ray tasks in flight ({workers})",
    )
    p.add_argument(
        "--backend",
        choices=("process", "ray"),
        default="process",
        help="process: a process pool on this machine (default); ray: Ray tasks of one CPU "
        "each, on a local Ray instance of --workers CPUs or on the cluster at --address "
        "(optional extra kalmanbc[ray])",
    )
    p.add_argument(
        "--address",
        help="with --backend ray: a running Ray cluster, 'auto' for the one `ray start --head` "
        "started on this machine or ray://HOST:10001 (default: $RAY_ADDRESS, else a local "
        "instance for this run); its nodes need kalmanbc and the same file paths",
    )


def add_quiet_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--quiet",
        action="store_true",
        help="no progress (default: a bar on a terminal, else a plain line every 30 s on "
        "stderr; KALMANBC_PROGRESS_INTERVAL sets the seconds)",
    )


def add_json_arg(p: argparse.ArgumentParser, what: str = "the result") -> None:
    """``--json``: print ``what`` as one JSON object instead of the text summary."""
    p.add_argument("--json", action="store_true", help=f"print {what} as JSON")


def add_n_envs_arg(p: argparse.ArgumentParser, default: int) -> None:
    """``--n-envs``: how many environments a rollout steps at once (one vectorised batch)."""
    p.add_argument(
        "--n-envs", type=int, default=default, help=f"environments stepped at once ({default})"
    )


def add_online_seed_arg(p: argparse.ArgumentParser) -> None:
    """``--seed`` of online episodes, the same default for ``evaluate``, ``shift`` and ``expert
    eval`` (:data:`kalmanbc.core.rollout.ONLINE_SEED`), so an expert and its clones meet the
    same episodes unless told otherwise."""
    from kalmanbc.core.rollout import ONLINE_SEED

    p.add_argument(
        "--seed",
        type=int,
        default=ONLINE_SEED,
        help=f"seed of the online episodes (default {ONLINE_SEED}, the same for evaluate, shift "
        "and expert eval: an expert and the policies cloned from it play the same episodes)",
    )


def add_wrapper_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("observation and physics wrappers (recorded in the metadata)")
    g.add_argument(
        "--mask",
        metavar="I,J",
        help="observation entries set to 0, e.g. 1,3 "
        "(CartPole's velocities: the standard partially observed CartPole)",
    )
    g.add_argument(
        "--noise",
        metavar="STD",
        help="Gaussian observation noise std (one value or one per entry, comma-separated)",
    )
    g.add_argument(
        "--physics",
        metavar="NAME=VALUE",
        action="append",
        help="change a simulator "
        "constant, e.g. length=1.0 masspole=0.2 (CartPole), LINK_MASS_1=1.5 (Acrobot);"
        " repeatable",
    )
    g.add_argument(
        "--freeze",
        metavar="I,J",
        help="observation entries held at their value at reset (a stuck sensor), e.g. 2",
    )
    g.add_argument(
        "--wrappers",
        metavar="JSON",
        help='a full wrapper spec list instead, e.g. \'[{"kind": "mask", "indices": [1, 3]}]\'',
    )


def wrappers_from_args(args: argparse.Namespace) -> list[dict]:
    from kalmanbc.data.envs import parse_wrapper_args, validate_wrappers

    if args.wrappers is not None:
        freeze = getattr(args, "freeze", None)
        if args.mask is not None or args.noise is not None or args.physics or freeze:
            raise ValueError("--wrappers cannot be combined with --mask/--noise/--physics/--freeze")
        try:
            spec = json.loads(args.wrappers)
        except json.JSONDecodeError as exc:
            raise ValueError(f"--wrappers is not valid JSON: {exc}") from None
        return validate_wrappers(spec)
    return parse_wrapper_args(args.mask, args.noise, args.physics, getattr(args, "freeze", None))


def seed_list(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated ints, got {text!r}") from None
    if not seeds or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"expected non-negative seeds, got {text!r}")
    return seeds


def policy_arg(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` with VALUE parsed as JSON when it is JSON (3, 0.5, true, "x"), else a str."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key.strip(), json.loads(value)
    except json.JSONDecodeError:
        return key.strip(), value


def name_list(choices: tuple[str, ...], what: str) -> object:
    def parse(text: str) -> list[str]:
        names = [t.strip() for t in text.split(",") if t.strip()]
        bad = [n for n in names if n not in choices]
        if not names or bad:
            raise argparse.ArgumentTypeError(
                f"{what}: expected a comma-separated list from {', '.join(choices)}, got {text!r}"
            )
        return names

    return parse


def _option_type(annotation: Any) -> Any:
    """``int`` for ``int`` and ``int | None``; likewise float and str."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) in (typing.Union, types.UnionType) and len(args) == 1:
        return args[0]
    return annotation


def shown_value(value: Any) -> str:
    """A default as the help text shows it: 0.001, 20, accuracy, none."""
    if value is None:
        return "none"
    return f"{value:g}" if isinstance(value, float) else str(value)


def add_dataclass_options(
    group: argparse._ActionsContainer,
    cls: type,
    names: Sequence[str],
    *,
    defaults: Mapping[str, Any] | None = None,
    flags: Mapping[str, str] | None = None,
    shown: Mapping[str, str] | None = None,
) -> None:
    """One ``--name`` option per field ``names`` of the dataclass ``cls``: its type and help text
    from the field (``metadata["help"]``, ``metadata["choices"]``), the default in the help taken
    from the field (or ``defaults``, or the text ``shown`` or the field's ``metadata["shown"]``).
    The parsed value is None when the option is absent, so the dataclass's own default applies;
    :func:`dataclass_values` reads them.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for name in names:
        f = fields[name]
        default = (defaults or {}).get(name, f.default)
        if default is None and "cli_none" in f.metadata:
            default = f.metadata["cli_none"]
        # a field whose default depends on the data names it in words (metadata["shown"])
        text = (shown or {}).get(name, f.metadata.get("shown", shown_value(default)))
        flag = (flags or {}).get(name, "--" + name.replace("_", "-"))
        kwargs: dict[str, Any] = {
            "dest": name,
            "default": None,
            "help": f"{f.metadata['help']} ({text})",
        }
        if "choices" in f.metadata:
            kwargs["choices"] = tuple(f.metadata["choices"])
        elif hints[name] is bool:  # a switch: given = True, absent = the field's default
            kwargs["action"] = "store_true"
            kwargs["help"] = f.metadata["help"]
        else:
            kwargs["type"] = _option_type(hints[name])
            kwargs["metavar"] = flag.lstrip("-").replace("-", "_").upper()
        group.add_argument(flag, **kwargs)


def dataclass_values(
    args: argparse.Namespace, cls: type, names: Sequence[str], **overrides: Any
) -> dict[str, Any]:
    """The fields ``names`` given on the command line (and ``overrides``; None = not given), with
    each field's ``metadata["cli_none"]`` number turned back into None."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    given = {name: getattr(args, name) for name in names}
    given.update(overrides)
    out = {}
    for name, value in given.items():
        if value is None:
            continue
        if "cli_none" in fields[name].metadata and value == fields[name].metadata["cli_none"]:
            value = None
        out[name] = value
    return out
