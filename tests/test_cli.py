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


def test_python_dash_m_kalmanbc():
    out = subprocess.run(
        [sys.executable, "-m", "kalmanbc", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.startswith("kalmanbc ")


def test_validate_json_and_exit_codes(capsys, monkeypatch):
    args = ["validate", "--json", "--cases", "6", "--max-length", "30", "--quiet"]
    assert cli.main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["cases"] == 6 and report["passed"] is True
    assert "dkf_vs_reference" in report["comparisons"]
    assert report["comparisons"]["filter_vs_filterpy"]["worst"] < validate.TOL_FILTERPY_WELL
    # An impossible tolerance must turn into a failing row and a non-zero exit.
    monkeypatch.setattr(validate, "TOL_TORCH64", 1e-300)
    assert cli.main(["validate", "--cases", "6", "--max-length", "30", "--quiet"]) == 1
    assert "FAIL" in capsys.readouterr().out


def test_bad_arguments_exit_2_with_a_message(capsys):
    assert cli.main(["validate", "--cases", "2", "--quiet"]) == 2
    assert "n_cases: expected at least 4" in capsys.readouterr().err
    assert cli.main(["--threads", "0", "validate"]) == 2
