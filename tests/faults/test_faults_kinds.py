"""Every kind of file kalmanbc reads, each damaged in every way that applies: truncated, empty,
random bytes, another kind's valid file, JSON of the wrong type, a file of another policy type,
a symbolic-link loop. Each case is one line naming the file, and nothing is written."""

from __future__ import annotations

import json
import os
import random
import shutil
from pathlib import Path

import pytest
from faults_helpers import assert_one_line_error

from kalmanbc.data.experts import EXPERTS_DIR

EXPERT = EXPERTS_DIR / "dqn_CartPole-v1.pt"


def _copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_resume_with_another_policy_types_checkpoint(
    cartpole, lstm_run, tmp_path, run_cli, fault
) -> None:
    run = _copy_run(cartpole["run"], tmp_path / "run")
    shutil.copy(cartpole["train"], tmp_path / cartpole["train"].name)
    shutil.copy(lstm_run / "checkpoint.pt", run / "checkpoint.pt")
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    with fault("other-policy", "an LSTM run's checkpoint.pt in an FF run: train --resume"):
        line = assert_one_line_error(run_cli("train", "--resume", run, "--quiet"), "checkpoint.pt")
        assert "another policy" in line and "config.json" in line, line
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before


def test_a_symlink_loop_as_the_dataset(cartpole, tmp_path, run_cli, fault) -> None:
    loop = tmp_path / "loop.npz"
    loop.symlink_to(tmp_path / "loop2.npz")
    (tmp_path / "loop2.npz").symlink_to(loop)
    cases = {
        "train": ["train", loop, "--policy", "ff", "--out", tmp_path / "run", "--quiet"],
        "tune": ["tune", loop, "--policy", "ff", "--out", tmp_path / "tune", "--quiet"],
        "dataset info": ["dataset", "info", loop],
        "evaluate --test": ["evaluate", cartpole["run"], "--test", loop, "--offline-only"],
        "monitor fit": ["monitor", "fit", loop, "--out", tmp_path / "m.json"],
    }
    for name, args in cases.items():
        with fault("symlink-loop", f"the dataset a symbolic-link loop: {name}"):
            assert_one_line_error(run_cli(*args), loop)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["loop.npz", "loop2.npz"]


# --------------------------------------------------------------------------- the matrix
# Each kind of file: how a command reads it. ``setup(env, d)`` prepares the folder ``d`` with
# valid files and returns (the command's arguments, the file of this kind it reads).
def _dataset(env, d):
    return ["dataset", "info", d / "data.npz"], d / "data.npz"


def _best_pt(env, d):
    run = _copy_run(env["run"], d / "run")
    shutil.copy(env["train"], d / env["train"].name)
    return ["evaluate", run, "--test", env["test"], "--offline-only", "--quiet"], run / "best.pt"


def _policy_file(env, d):
    p = d / "policy.pt"
    shutil.copy(env["run"] / "last.pt", p)
    return ["evaluate", p, "--test", env["test"], "--val", env["test"], "--offline-only",
            "--quiet"], p  # fmt: skip


def _checkpoint(env, d):
    run = _copy_run(env["run"], d / "run")
    shutil.copy(env["train"], d / env["train"].name)
    return ["train", "--resume", run, "--quiet"], run / "checkpoint.pt"


def _expert(env, d):
    p = d / "dqn_CartPole-v1.pt"
    shutil.copy(EXPERT, p)
    return ["expert", "eval", "--env", "CartPole-v1", "--expert", p, "--episodes", 1,
            "--quiet"], p  # fmt: skip


def _manifest(env, d):
    args, p = _expert(env, d)
    shutil.copy(EXPERT.with_suffix(".json"), p.with_suffix(".json"))
    return args, p.with_suffix(".json")


def _config(env, d):
    args, best = _best_pt(env, d)
    return args, best.parent / "config.json"


def _calibrator(env, d):
    p = d / "policy.pt"
    shutil.copy(env["run"] / "best.pt", p)
    (d / "calibrator.json").write_text(CALIBRATOR)
    return [
        "evaluate",
        p,
        "--test",
        env["test"],
        "--offline-only",
        "--quiet",
    ], d / "calibrator.json"


def _monitor_model(env, d):
    (d / "model.json").write_text(MODEL)
    return ["monitor", "run", env["test"], "--model", d / "model.json"], d / "model.json"


def _grid(env, d):
    (d / "grid.json").write_text('{"lr": [0.001], "hidden": [8], "seq_len": [1]}')
    return ["tune", env["train"], "--policy", "ff", "--grid", d / "grid.json", "--epochs", 1,
            "--out", d / "tune", "--quiet"], d / "grid.json"  # fmt: skip


def _tune_json(env, d):
    out = d / "tune"
    shutil.copytree(env["tune"], out)
    return ["tune", env["train"], "--policy", "ff", "--lr", 0.001, "--hidden", 8, "--seq-len", 1,
            "--epochs", 1, "--out", out, "--quiet"], out / "tune.json"  # fmt: skip


KINDS = {
    "dataset": (_dataset, "best.pt"),  # (setup, another kind's valid file to put in its place)
    "best.pt": (_best_pt, "data.npz"),
    "policy file": (_policy_file, "dqn_CartPole-v1.pt"),
    "checkpoint.pt": (_checkpoint, "best.pt"),
    "expert Q-network": (_expert, "best.pt"),
    "expert manifest": (_manifest, "config.json"),
    "config.json": (_config, "calibrator.json"),
    "calibrator.json": (_calibrator, "config.json"),
    "monitor model": (_monitor_model, "calibrator.json"),
    "tune grid": (_grid, "config.json"),
    "tune.json": (_tune_json, "config.json"),
}
JSON_KINDS = {"expert manifest", "config.json", "calibrator.json", "monitor model", "tune grid",
              "tune.json"}  # fmt: skip
FAULTS = ("truncated", "empty", "random bytes", "another kind's file", "wrong JSON type",
          "symlink loop")  # fmt: skip
CALIBRATOR = json.dumps({"format": "kalmanbc.calibrator", "format_version": 1,
                         "calibrator": {"kind": "raw"}, "selection": None})  # fmt: skip


def _model_json() -> str:
    import numpy as np

    from kalmanbc.training.sysid import LinearGaussianModel

    m = LinearGaussianModel(F=np.eye(2), H=np.eye(4, 2), Q=np.eye(2), R=np.eye(4), x0=np.zeros(2),
                            P0=np.eye(2))  # fmt: skip
    return json.dumps(m.to_dict(), default=lambda a: a.tolist())


MODEL = _model_json()


@pytest.fixture(scope="module")
def files(cartpole, tmp_path_factory) -> dict[str, Path]:
    """The environment of the matrix: the shared datasets and run, a finished tiny search, and
    one valid file of every kind (the 'another kind's file' sources)."""
    from kalmanbc.cli import main

    d = tmp_path_factory.mktemp("kinds")
    env = dict(cartpole)
    out = d / "tune"
    assert main(["tune", str(env["train"]), "--policy", "ff", "--lr", "0.001", "--hidden", "8",
                 "--seq-len", "1", "--epochs", "1", "--out", str(out), "--quiet"]) == 0  # fmt: skip
    env["tune"] = out
    sources = d / "sources"
    sources.mkdir()
    shutil.copy(cartpole["train"], sources / "data.npz")
    for name in ("best.pt", "config.json"):
        shutil.copy(cartpole["run"] / name, sources / name)
    shutil.copy(EXPERT, sources / EXPERT.name)
    (sources / "calibrator.json").write_text(CALIBRATOR)
    env["sources"] = sources
    return env


def _cases() -> list[tuple[str, str]]:
    out = []
    for kind in KINDS:
        for f in FAULTS:
            if f == "wrong JSON type" and kind not in JSON_KINDS:
                continue
            out.append((kind, f))
    return out


def _damage(path: Path, how: str, other: Path) -> None:
    good = path.read_bytes()
    path.unlink()
    if how == "truncated":
        path.write_bytes(good[: len(good) // 2])
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "random bytes":
        path.write_bytes(random.Random(0).randbytes(4096))
    elif how == "another kind's file":
        path.write_bytes(other.read_bytes())
    elif how == "wrong JSON type":
        path.write_text("[1, 2]")
    elif how == "symlink loop":
        twin = path.with_name(path.name + ".twin")
        path.symlink_to(twin)
        twin.symlink_to(path)


@pytest.mark.parametrize(("kind", "how"), _cases())
def test_every_kind_of_file_damaged_every_way(kind, how, files, tmp_path, run_cli, fault):
    setup, other = KINDS[kind]
    d = tmp_path / "d"
    d.mkdir()
    shutil.copy(files["train"], d / "data.npz")
    args, path = setup(files, d)
    _damage(path, how, files["sources"] / other)
    before = _tree(d)
    with fault(f"kind: {kind}", f"{kind} {how}: {' '.join(map(str, args[:2]))}"):
        o = run_cli(*args)
        assert_one_line_error(o, path)
        assert _tree(d) == before  # nothing rewritten, nothing left behind


def _tree(d: Path) -> dict[str, bytes | str]:
    out: dict[str, bytes | str] = {}
    for p in sorted(d.rglob("*")):
        if p.is_symlink():
            out[str(p)] = "-> " + os.readlink(p)
        elif p.is_file():
            out[str(p)] = p.read_bytes()
    return out
