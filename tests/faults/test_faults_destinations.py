"""Destinations that are the command's own inputs: an output must never overwrite a file the
command reads, whether named alike, through a symbolic link or as a hard link."""

from __future__ import annotations

import importlib
import os
import shutil
from pathlib import Path

import pytest
from faults_helpers import assert_one_line_error

from kalmanbc.data.experts import EXPERTS_DIR


def _no_work(*args: object, **kwargs: object) -> None:
    raise AssertionError("the work started before the destinations were compared with the inputs")


def _snapshot(*folders: Path) -> dict[str, bytes]:
    return {str(p): p.read_bytes() for d in folders for p in sorted(d.rglob("*")) if p.is_file()}


def test_no_destination_overwrites_an_input(cartpole, tmp_path, run_cli, fault, monkeypatch):
    for module, name in (
        ("kalmanbc.training.sysid", "fit_dataset"),
        ("kalmanbc.evaluation.evaluate", "evaluate"),
        ("kalmanbc.data.collect", "collect"),
        ("kalmanbc.training.run", "train_bc"),
        ("kalmanbc.training.tune", "tune"),
        ("kalmanbc.evaluation.shift", "shift_sweep"),
    ):  # a package may export a function of its module's name: patch the module itself
        monkeypatch.setattr(importlib.import_module(module), name, _no_work)
    run = tmp_path / "run"
    shutil.copytree(cartpole["run"], run)
    data = tmp_path / "train.npz"
    shutil.copy(cartpole["train"], data)
    test = tmp_path / "test.npz"
    shutil.copy(cartpole["test"], test)
    expert = tmp_path / "dqn_CartPole-v1.pt"
    shutil.copy(EXPERTS_DIR / expert.name, expert)
    linked = tmp_path / "linked.pt"  # a hard link: another name, the same inode
    os.link(run / "best.pt", linked)
    symlink = tmp_path / "data-link.npz"
    symlink.symlink_to(data)
    before = _snapshot(tmp_path)
    evaluate = ["evaluate", run, "--test", test, "--offline-only", "--quiet"]
    collect = ["collect", "--env", "CartPole-v1", "--episodes", 1, "--quiet"]
    cases = {
        "monitor fit DATA --out DATA": (["monitor", "fit", data, "--out", data], "--out"),
        "monitor fit DATA --out a symlink to DATA": (
            ["monitor", "fit", data, "--out", symlink],
            "--out",
        ),
        "evaluate RUN --plot RUN/best.pt": ([*evaluate, "--plot", run / "best.pt"], "--plot"),
        "evaluate RUN --risk-plot RUN/config.json": (
            [*evaluate, "--risk-plot", run / "config.json"],
            "--risk-plot",
        ),
        "evaluate RUN --filter-plot (a hard link to best.pt)": (
            [*evaluate, "--filter-plot", linked],
            "--filter-plot",
        ),
        "evaluate RUN --plot the --test file": ([*evaluate, "--plot", test], "--plot"),
        "evaluate RUN --plot the training dataset (via ..)": (
            [*evaluate, "--plot", run / ".." / "train.npz"],
            "--plot",
        ),
        "evaluate FILE --plot X --risk-plot X": (
            [*evaluate, "--plot", tmp_path / "x.png", "--risk-plot", tmp_path / "x.png"],
            "--risk-plot",
        ),
        "collect --expert E --out E": ([*collect, "--expert", expert, "--out", expert], "--out"),
        "collect --out A --test-out (a hard link to A)": (
            [*collect, "--out", run / "best.pt", "--test-out", linked],
            "--test-out",
        ),
        "train DATA --out RUN where DATA is RUN/config.json": (
            ["train", run / "config.json", "--policy", "ff", "--out", run, "--quiet"],
            "config.json",
        ),
        "tune DATA --grid OUT/tune.json --out OUT": (
            ["tune", data, "--grid", tmp_path / "tune.json", "--out", tmp_path, "--quiet"],
            "tune.json",
        ),
        "shift RUN --out DIR where DIR holds RUN's policy as shift.png": (
            ["shift", tmp_path / "shift.png", "--vary", "noise=0", "--out", tmp_path, "--quiet"],
            "shift.png",
        ),
    }
    (tmp_path / "tune.json").write_text('{"lr": [0.001], "hidden": [8], "seq_len": [1]}')
    shutil.copy(run / "best.pt", tmp_path / "shift.png")
    before = _snapshot(tmp_path)
    for name, (args, says) in cases.items():
        with fault("destination", f"an output onto an input: {name}"):
            line = assert_one_line_error(run_cli(*args), says)
            assert "destroy" in line or "the same file" in line, line
    assert _snapshot(tmp_path) == before


def test_minari_export_and_import_refuse_a_destination_that_is_a_source_before_any_work(
    cartpole, tmp_path, run_cli, fault, monkeypatch
) -> None:
    """export-minari FILE where FILE lies in the dataset's own folder, and import-minari --out one
    of the Minari dataset's files (directly or through a symbolic link): each refused in one line
    before the conversion starts, every file as it was."""
    pytest.importorskip("minari")
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    assert run_cli("dataset", "export-minari", cartpole["test"], "--dataset-id", "kb/t-v0").rc == 0
    folder = root / "kb" / "t-v0"
    hdf5 = next(folder.rglob("main_data.hdf5"))
    inside = folder / "mine.npz"  # a dataset kept in the Minari dataset's own folder
    shutil.copy(cartpole["test"], inside)
    (tmp_path / "link.hdf5").symlink_to(hdf5)
    monkeypatch.setattr("kalmanbc.data.minari_io.make_env", _no_work)
    monkeypatch.setattr("kalmanbc.data.minari_io.require_minari", _no_work)
    before = _snapshot(tmp_path)
    cases = {
        "dataset export-minari FILE --dataset-id ID where ID's folder holds FILE": (
            ["dataset", "export-minari", inside, "--dataset-id", "kb/t-v0"],
            ("kb/t-v0", inside, "destroy"),
        ),
        "dataset export-minari --dataset-id ID where ID exists": (
            ["dataset", "export-minari", cartpole["train"], "--dataset-id", "kb/t-v0"],
            ("kb/t-v0", "already exists"),
        ),
        "dataset import-minari ID --out ID's main_data.hdf5": (
            ["dataset", "import-minari", "kb/t-v0", "--out", hdf5],
            ("--out", "main_data.hdf5", "destroy"),
        ),
        "dataset import-minari ID --out (a symbolic link to ID's main_data.hdf5)": (
            ["dataset", "import-minari", "kb/t-v0", "--out", tmp_path / "link.hdf5"],
            ("--out", "main_data.hdf5", "destroy"),
        ),
    }
    for name, (args, says) in cases.items():
        with fault("destination", f"an output onto an input: {name}"):
            assert_one_line_error(run_cli(*args), *says)
    assert _snapshot(tmp_path) == before
