"""Faults at the command line: malformed run configurations, bad destinations, extreme data,
impossible physics, a module that fails to import, divergence, and --debug."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from faults_helpers import assert_one_line_error

from kalmanbc.data import WindowDataset, load_dataset, split_episodes
from kalmanbc.policies import make_policy
from kalmanbc.training import TrainConfig
from kalmanbc.training.fit import fit


def _copy_run(cartpole: dict[str, Path], dst: Path) -> Path:
    shutil.copytree(cartpole["run"], dst)
    return dst


@pytest.mark.parametrize(
    ("name", "text"),
    [
        ("a JSON list", "[1, 2]"),
        ("no train section", '{"policy": {}, "data": {}}'),
        ("invalid JSON", '{"train": '),
    ],
)
def test_a_malformed_run_config_is_one_line_naming_it(
    name, text, cartpole, tmp_path, run_cli, fault
) -> None:
    run = _copy_run(cartpole, tmp_path / "run")
    (run / "config.json").write_text(text)
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    with fault("config", f"config.json is {name}: train --resume"):
        assert_one_line_error(run_cli("train", "--resume", run, "--quiet"), "config.json")
    with fault("config", f"config.json is {name}: evaluate"):
        o = run_cli("evaluate", run, "--test", cartpole["test"], "--offline-only")
        assert_one_line_error(o, "config.json")
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before


def _no_work(*args: object, **kwargs: object) -> None:
    raise AssertionError("the work started before the destination was checked")


def test_bad_destinations_fail_before_any_work(
    cartpole, tmp_path, run_cli, fault, monkeypatch
) -> None:
    monkeypatch.setattr("kalmanbc.evaluation.shift.shift_sweep", _no_work)
    folder = tmp_path / "folder"
    folder.mkdir()
    (folder / "notes.txt").write_text("mine")
    a_file = tmp_path / "a_file.txt"
    a_file.write_text("mine")
    collect = ["collect", "--env", "CartPole-v1", "--episodes", 1, "--quiet"]
    train = ["train", cartpole["train"], "--policy", "ff", "--epochs", 1, "--quiet"]
    evaluate = ["evaluate", cartpole["run"], "--test", cartpole["test"], "--offline-only"]
    cases = {
        "collect --out a directory": ([*collect, "--out", folder], folder, "is a directory"),
        "collect --out below a file": (
            [*collect, "--out", a_file / "x.npz"],
            a_file,
            "is a file",
        ),
        "train --out a file": ([*train, "--out", a_file], a_file, "it is a file"),
        "train --out a non-empty folder that is not a run": (
            [*train, "--out", folder],
            folder,
            "holds no kalmanbc run",
        ),
        "evaluate --plot a directory": ([*evaluate, "--plot", folder], folder, "is a directory"),
        "reproduce --out a file": (["reproduce", "--out", a_file, "--quiet"], a_file, "is a file"),
        "shift --out a file": (
            ["shift", cartpole["run"], "--vary", "noise=0", "--out", a_file, "--quiet"],
            a_file,
            "is a file",
        ),
    }
    for name, (args, named, says) in cases.items():
        with fault("destination", name):
            assert_one_line_error(run_cli(*args), named, says)
    assert [p.name for p in folder.iterdir()] == ["notes.txt"]
    assert a_file.read_text() == "mine"


def test_export_minari_into_an_unwritable_folder_fails_before_any_work(
    cartpole, tmp_path, run_cli, fault, monkeypatch
) -> None:
    a_file = tmp_path / "a_file.txt"
    a_file.write_text("mine")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(a_file))
    monkeypatch.setattr("kalmanbc.data.minari_io.make_env", _no_work)
    with fault("destination", "dataset export-minari with MINARI_DATASETS_PATH a file"):
        o = run_cli("dataset", "export-minari", cartpole["train"], "--dataset-id", "kb/x-v0")
        assert_one_line_error(o, a_file, "expected a directory")
    assert a_file.read_text() == "mine"


def test_extreme_observations_are_refused_before_training(
    cartpole, tmp_path, run_cli, fault
) -> None:
    with np.load(cartpole["train"]) as z:
        arrays = {k: z[k] for k in z.files}
    for name, value in (("±3e38", 3e38), ("all 1e30", 1e30)):
        obs = arrays["obs"].copy()
        if value == 3e38:
            obs[7, 2], obs[8, 2] = value, -value
        else:
            obs[:] = value
        path = tmp_path / f"extreme{int(np.log10(value))}.npz"
        np.savez(path, **{**arrays, "obs": obs})
        out = tmp_path / f"run{int(np.log10(value))}"
        with fault("data", f"observations {name}: train refuses before it starts"):
            o = run_cli("train", path, "--policy", "ff", "--out", out, "--quiet")
            line = assert_one_line_error(o, path, "too large to train on")
            assert "above 1e+06" in line and "step" in line
            assert not out.exists()


def test_impossible_physics_is_refused(tmp_path, run_cli, fault) -> None:
    for value in ("length=-1", "masspole=0"):
        with fault("input", f"--physics {value}"):
            o = run_cli("collect", "--env", "CartPole-v1", "--episodes", 1, "--physics", value,
                        "--out", tmp_path / "x.npz")  # fmt: skip
            assert_one_line_error(o, value.split("=")[0], "must be > 0")
    assert not (tmp_path / "x.npz").exists()


def test_a_module_that_fails_to_import_is_one_line(cartpole, tmp_path, run_cli, fault) -> None:
    run = _copy_run(cartpole, tmp_path / "run")
    ds = load_dataset(cartpole["train"])
    ds.metadata["env_id"] = "no_such_module_here:CartPole-v1"
    data = tmp_path / "train.npz"
    ds.save(data)
    config = json.loads((run / "config.json").read_text())
    config["data"]["dataset"] = str(data)
    (run / "config.json").write_text(json.dumps(config))
    with fault("input", "evaluate: the env's module fails to import"):
        o = run_cli("evaluate", run, "--online-only", "--episodes", 1)
        assert_one_line_error(o, "no_such_module_here", "cannot import module")
    with fault("input", "collect: the env's module fails to import"):
        o = run_cli("collect", "--env", "no_such_module_here:X-v0", "--out", tmp_path / "x.npz")
        assert_one_line_error(o, "no_such_module_here")


def test_debug_shows_the_traceback(tmp_path, run_cli, monkeypatch, fault) -> None:
    missing = tmp_path / "missing.npz"
    with fault("cli", "--debug re-raises; KALMANBC_DEBUG=1 too; without: one line"):
        assert_one_line_error(run_cli("dataset", "info", missing), missing)
        with pytest.raises(FileNotFoundError):
            run_cli("--debug", "dataset", "info", missing)
        monkeypatch.setenv("KALMANBC_DEBUG", "1")
        with pytest.raises(FileNotFoundError):
            run_cli("dataset", "info", missing)


def _diverging_fit(cartpole, run_dir: Path, after: int, checkpoint_every: int):
    ds = load_dataset(cartpole["train"])
    tr, va = split_episodes(ds, 0.2, 0)
    policy = make_policy("ff", 4, 2, seed=0)
    forward, calls = policy.forward, [0]

    def poisoned(obs, mask):  # NaN logits from the `after`-th training batch on
        calls[0] += 1
        out = forward(obs, mask)
        return out * float("nan") if policy.training and calls[0] > after else out

    policy.forward = poisoned
    cfg = TrainConfig(epochs=3, batch_size=64, checkpoint_every=checkpoint_every, patience=None)
    windows = WindowDataset(ds, 1, episodes=tr), WindowDataset(ds, 1, episodes=va)
    return fit(policy, *windows, cfg, run_dir, progress=False)


def test_a_divergence_names_the_cause_and_only_an_existing_checkpoint(
    cartpole, tmp_path, fault
) -> None:
    torch.set_num_threads(1)
    with fault("divergence", "NaN loss before any checkpoint: says none exists"):
        with pytest.raises(ValueError, match="diverged") as info:
            _diverging_fit(cartpole, tmp_path / "a", after=3, checkpoint_every=0)
        msg = str(info.value)
        assert "learning rate" in msg and "no checkpoint was written" in msg
        assert not (tmp_path / "a" / "checkpoint.pt").exists()
    with fault("divergence", "NaN loss after checkpoints: names the one that exists"):
        with pytest.raises(ValueError, match="diverged") as info:
            _diverging_fit(cartpole, tmp_path / "b", after=60, checkpoint_every=10)
        msg = str(info.value)
        assert str(tmp_path / "b" / "checkpoint.pt") in msg
        assert (tmp_path / "b" / "checkpoint.pt").is_file()


# --------------------------------------------------------------------------- new users
def test_dt_as_a_policy_argument_on_a_dataset_without_dt(cartpole, fault) -> None:
    from kalmanbc.training.run import build_policy

    ds = load_dataset(cartpole["train"])
    ds.metadata.pop("dt", None)
    with fault("input", "--policy dkf --policy-arg dt=1.0 on a dataset without dt"):
        kwargs = {"dt": 1.0}
        policy = build_policy("dkf", ds, kwargs)
        assert policy.dt == 1.0 and kwargs["dt"] == 1.0
        with pytest.raises(ValueError, match="no time step dt"):
            build_policy("dkf", ds, {})


def test_a_policy_file_as_the_expert_says_so(cartpole, tmp_path, run_cli, fault) -> None:
    with fault("input", "collect --expert RUN/best.pt"):
        out = tmp_path / "x.npz"
        o = run_cli("collect", "--env", "CartPole-v1", "--episodes", 1, "--expert",
                    cartpole["run"] / "best.pt", "--out", out, "--quiet")  # fmt: skip
        assert_one_line_error(o, "best.pt", "a kalmanbc policy file, not an expert")
        assert not out.exists()


def test_expert_eval_labels_its_spread(run_cli) -> None:
    o = run_cli("expert", "eval", "--env", "CartPole-v1", "--episodes", 2, "--quiet")
    assert o.rc == 0 and "(standard deviation;" in o.out, o.out
