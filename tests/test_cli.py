"""The `kalmanbc` command as a whole: every subcommand has --help, `python -m kalmanbc` works,
and `kalmanbc validate` prints one JSON object and exits non-zero on any failure."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from kalmanbc import cli
from kalmanbc.evaluation import validate


def _subcommands(parser) -> list[list[str]]:
    """Every (sub)subcommand path of the parser, e.g. ['expert', 'train']."""
    import argparse

    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out.append([name])
                out += [[name, *rest] for rest in _subcommands(sub)]
    return out


def test_every_subcommand_has_help(capsys):
    paths = _subcommands(cli.build_parser())
    assert {"validate", "collect", "train", "evaluate", "reproduce"} <= {p[0] for p in paths}
    for path in paths:
        with pytest.raises(SystemExit) as exc:
            cli.main([*path, "--help"])
        assert exc.value.code == 0, path
        assert "usage: kalmanbc " + " ".join(path) in capsys.readouterr().out


@pytest.mark.slow
def test_python_dash_m_kalmanbc():
    out = subprocess.run(
        [sys.executable, "-m", "kalmanbc", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.startswith("kalmanbc ")


@pytest.mark.slow
def test_validate_json_and_exit_codes(capsys, monkeypatch):
    args = ["validate", "--json", "--cases", "6", "--max-length", "30", "--quiet"]
    assert cli.main([*args, "--nonlinear-cases", "2"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["cases"] == 6 and report["passed"] is True
    assert "dkf_vs_reference" in report["comparisons"]
    assert report["nonlinear"]["cases"] == 5  # filterpy's radar, two more examples, 2 random
    assert report["comparisons"]["ukf_merwe_vs_filterpy"]["passed"]
    assert report["comparisons"]["filter_vs_filterpy"]["worst"] < validate.TOL_FILTERPY_WELL
    # An impossible tolerance must turn into a failing row and a non-zero exit.
    monkeypatch.setattr(validate.run, "TOL_TORCH64", 1e-300)
    args = ["validate", "--cases", "6", "--max-length", "30", "--quiet", "--nonlinear-cases", "0"]
    assert cli.main(args) == 1
    assert "FAIL" in capsys.readouterr().out


@pytest.mark.slow
def test_validate_off_a_terminal_prints_plain_progress_lines(capsys):
    # stderr is captured here, so not a terminal: plain lines, never a redrawn tqdm bar
    args = ["validate", "--json", "--cases", "4", "--max-length", "10", "--nonlinear-cases", "0"]
    assert cli.main(args) == 0
    err = capsys.readouterr().err
    assert "validate" in err and "4/4" in err and "\r" not in err


def test_bad_arguments_exit_2_with_a_message(capsys):
    assert cli.main(["validate", "--cases", "2", "--quiet"]) == 2
    assert "n_cases: expected at least 4" in capsys.readouterr().err
    assert cli.main(["--threads", "0", "validate"]) == 2


def _options(parser, *path: str) -> dict[str, object]:
    """{dest: action} of the subcommand at ``path``."""
    import argparse

    for name in path:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return {a.dest: a for a in parser._actions}


def test_train_tune_and_reproduce_options_come_from_the_dataclasses():
    import dataclasses

    from kalmanbc.cli.evaluation import SCALE_OPTIONS
    from kalmanbc.cli.training import TRAIN_OPTIONS
    from kalmanbc.core.registry import POLICY_NAMES
    from kalmanbc.evaluation.reproduce import FULL, QUICK, Scale
    from kalmanbc.training import TrainConfig
    from kalmanbc.training.tune import TUNE_TRAIN_DEFAULTS

    parser = cli.build_parser()
    train, tune, rep = (_options(parser, c) for c in ("train", "tune", "reproduce"))
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    for name in TRAIN_OPTIONS:
        f = fields[name]
        for opts in (train, tune):
            assert opts[name].default is None  # absent: the dataclass's default applies
            assert opts[name].help.startswith(f.metadata["help"])
        default = TrainConfig().__getattribute__(name)
        shown = f.metadata.get("shown") or cli._common.shown_value(
            f.metadata.get("cli_none") if default is None else default
        )
        assert train[name].help.endswith(f"({shown})"), name
    assert tune["epochs"].help.endswith(f"({TUNE_TRAIN_DEFAULTS['epochs']})")
    assert tune["patience"].help.endswith("(0)")  # None on the command line is 0
    assert train["select"].choices == tuple(fields["select"].metadata["choices"])
    assert tuple(train["policy"].choices) == POLICY_NAMES == tuple(tune["policy"].choices)
    scale_fields = {f.name: f for f in dataclasses.fields(Scale)}
    for name in SCALE_OPTIONS:
        assert rep[name].help.startswith(scale_fields[name].metadata["help"])
        assert f"quick {cli._common.shown_value(getattr(QUICK, name))}" in rep[name].help
        assert f"full {cli._common.shown_value(getattr(FULL, name))}" in rep[name].help
    # --patience 0 / --grad-clip 0 mean None (off); absent options keep TrainConfig's defaults
    from kalmanbc.cli.training import _train_config

    args = parser.parse_args(["train", "d.npz", "--policy", "ff", "--patience", "0", "--lr", "0.1"])
    assert _train_config(args, lr=args.lr) == TrainConfig(patience=None, lr=0.1)


def test_threads_is_honoured_by_collect_and_expert(monkeypatch, tmp_path):
    import importlib

    import torch

    from kalmanbc.data import synthetic_dataset

    # the modules (kalmanbc.data's names `collect` and `experts` are a function and a module)
    collect_module = importlib.import_module("kalmanbc.data.collect")
    experts_module = importlib.import_module("kalmanbc.data.experts")

    seen = []

    def fake_collect(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return synthetic_dataset([3, 2])

    def fake_train(*args, **kwargs):
        seen.append(torch.get_num_threads())
        raise ValueError("stop here")

    monkeypatch.setattr(collect_module, "collect", fake_collect)
    monkeypatch.setattr(experts_module, "train_until_solved", fake_train)
    before = torch.get_num_threads()
    try:
        out = str(tmp_path / "d.npz")
        assert cli.main(["--threads", "2", "collect", "--env", "CartPole-v1", "--out", out]) == 0
        assert cli.main(["--threads", "2", "expert", "train", "--env", "CartPole-v1"]) == 2
    finally:
        torch.set_num_threads(before)
    assert seen == [2, 2]


def test_command_line_is_the_given_words_with_files_named_not_pathed() -> None:
    import argparse

    from kalmanbc.cli._common import command_line

    given = "--threads 2 collect --env CartPole-v0 --out /a/train.npz --test-out /x/test.npz "
    given = [*given.split(), "--test-episodes", "2", "--target", "-1", "--json"]
    args = argparse.Namespace(argv=given)
    assert command_line(
        args, {"--out": "train.npz", "--seed": 0}, drop=("--test-out", "--test-episodes")
    ) == (
        "kalmanbc --threads 2 collect --env CartPole-v0 --out train.npz --target -1 --json --seed 0"
    )
    merged = argparse.Namespace(argv=["dataset", "merge", "/d/a.npz:0.5", "--out=/d/m.npz"])
    assert (
        command_line(merged, {"--out": "m.npz"}, positional=lambda w: w.rpartition("/")[2])
        == "kalmanbc dataset merge a.npz:0.5 --out m.npz"
    )


def test_train_says_when_the_best_epoch_was_the_last(capsys) -> None:
    from kalmanbc.cli.training import _print_fit

    class Result:
        def __init__(self, best_epoch: int) -> None:
            self.best_epoch = best_epoch

        def to_dict(self) -> dict:
            best = {"val_accuracy": 0.9, "val_loss": 0.3, "val_ece": 0.01}
            return {"run_dir": "r", "best_epoch": self.best_epoch, "epochs_run": 5,
                    "stopped_early": False, "best": best, "wall_s": 1.0}  # fmt: skip

    _print_fit(Result(4), as_json=False)
    assert "still improving" in capsys.readouterr().out
    _print_fit(Result(2), as_json=False)
    assert "still improving" not in capsys.readouterr().out
