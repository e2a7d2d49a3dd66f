"""Faults of processes: kill -9 at chosen points then resume (bit-identical results), and
concurrent runs on one output."""

from __future__ import annotations

import json
import os
import resource
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from faults_helpers import (
    HOLD_LOCK,
    Outcome,
    assert_one_line_error,
    env_one_thread,
    kalmanbc,
    kill9,
    popen_kalmanbc,
    same_weights,
    wait_for,
)

from kalmanbc.data.dataset import load_dataset
from kalmanbc.files import LOCK_NAME
from kalmanbc.policies import load_policy
from kalmanbc.training.fit import load_checkpoint

# Real processes killed, resumed and run side by side: each case takes seconds to minutes.
pytestmark = pytest.mark.slow

TRAIN = ["--policy", "ff", "--epochs", "2", "--batch-size", "32", "--checkpoint-every", "5",
         "--patience", "5", "--quiet"]  # fmt: skip


def _strip_wall(history: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if not k.endswith("wall_s")} for r in history]


def test_train_killed_mid_epoch_resumes_bit_identical(cartpole, tmp_path, run_cli, fault) -> None:
    data = cartpole["train"]
    ref, run = tmp_path / "ref", tmp_path / "run"
    assert run_cli("train", data, *TRAIN, "--out", ref).rc == 0
    with fault("kill", "kill -9 mid-epoch in train, then train --resume: bit-identical"):
        child = popen_kalmanbc("train", data, *TRAIN, "--out", run)
        wait_for(lambda: (run / "checkpoint.pt").exists(), child, "the first checkpoint")
        kill9(child)
        state = load_checkpoint(run)
        assert state["epoch"] == 0 and state["batch"] > 0 and not (run / "last.pt").exists()
        assert run_cli("train", "--resume", run, "--quiet").rc == 0
        for name in ("best.pt", "last.pt"):
            assert same_weights(load_policy(run / name).state_dict(),
                                load_policy(ref / name).state_dict()), name  # fmt: skip
        a, b = load_checkpoint(run), load_checkpoint(ref)
        assert same_weights(a["model"], b["model"])
        assert all(
            same_weights(a["optimizer"]["state"][k], b["optimizer"]["state"][k])
            for k in b["optimizer"]["state"]
        )
        assert _strip_wall(a["history"]) == _strip_wall(b["history"])


def _same_dataset(a, b) -> None:
    for name in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "episode",
                 "episode_seed", "state", "next_state"):  # fmt: skip
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            np.testing.assert_array_equal(x, y, err_msg=name)
    drop = ("command",)
    assert {k: v for k, v in a.metadata.items() if k not in drop} == {
        k: v for k, v in b.metadata.items() if k not in drop
    }


def test_collect_killed_between_its_two_datasets_reruns_bit_identical(
    tmp_path, run_cli, fault
) -> None:
    args = ["collect", "--env", "CartPole-v0", "--episodes", "3", "--test-episodes", "60",
            "--n-envs", "4", "--quiet"]  # fmt: skip
    ref = (tmp_path / "ref_train.npz", tmp_path / "ref_test.npz")
    assert run_cli(*args, "--out", ref[0], "--test-out", ref[1]).rc == 0
    with fault("kill", "kill -9 in collect (during the test split), then rerun: bit-identical"):
        out = (tmp_path / "train.npz", tmp_path / "test.npz")
        child = popen_kalmanbc(*args, "--out", out[0], "--test-out", out[1])
        wait_for(out[0].exists, child, "the training split's file")
        kill9(child)
        assert not out[1].exists()
        load_dataset(out[0])  # the finished file is whole
        assert run_cli(*args, "--out", out[0], "--test-out", out[1]).rc == 0
        for mine, theirs in zip(out, ref, strict=True):
            _same_dataset(load_dataset(mine), load_dataset(theirs))
        assert not list(tmp_path.glob(".*.tmp"))


# --------------------------------------------------------------------------- concurrent runs
def test_a_second_train_into_a_running_one_is_refused(cartpole, tmp_path, run_cli, fault) -> None:
    out = tmp_path / "run"
    args = ["train", cartpole["train"], "--policy", "ff", "--epochs", "6", "--batch-size", "16",
            "--checkpoint-every", "0", "--quiet", "--out", out]  # fmt: skip
    with fault("concurrency", "two trains into one --out (--seed 1 and --seed 2)"):
        first = popen_kalmanbc(*args, "--seed", "1")
        try:
            wait_for((out / LOCK_NAME).exists, first, "the first run's lock")
            second = run_cli(*args, "--seed", "2")
            line = assert_one_line_error(second, out)
            assert f"pid {first.pid}" in line and "in use" in line
        finally:
            first.wait(timeout=120)
        assert first.returncode == 0, first.stderr.read().decode()
        config = json.loads((out / "config.json").read_text())
        assert config["train"]["seed"] == 1
        state = load_checkpoint(out)
        assert same_weights(load_policy(out / "last.pt").state_dict(), state["model"])
        assert not (out / LOCK_NAME).exists()
    with fault("concurrency", "a reproduce into a directory another holds"):
        rep = tmp_path / "rep"
        hold = [sys.executable, "-c", HOLD_LOCK, str(rep)]
        holder = subprocess.Popen(hold, stdout=subprocess.PIPE, text=True, env=env_one_thread())
        try:
            assert holder.stdout.readline().strip() == "locked"
            o = run_cli("reproduce", "--out", rep, "--settings", "cartpole-v0", "--quiet")
            assert f"pid {holder.pid}" in assert_one_line_error(o, rep, "in use")
        finally:
            holder.kill()
            holder.wait()
        assert sorted(p.name for p in rep.iterdir()) == [LOCK_NAME]  # nothing written


# --------------------------------------------------------------------------- the file system
_DRIVER = """
import contextlib, io, json, sys
from kalmanbc.cli import main
out = []
for name, args in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(args)
        except BaseException as exc:  # a traceback would be a fault: report it
            rc, err = -1, io.StringIO(f"Traceback: {type(exc).__name__}: {exc}")
    out.append({"name": name, "rc": rc, "err": err.getvalue()})
print(json.dumps(out))
"""


def _drop_root_prefix() -> tuple[str, ...]:
    """As root, file permissions do not bind: drop CAP_DAC_OVERRIDE for the child."""
    if os.geteuid() != 0:
        return ()
    if shutil.which("setpriv") is None:
        pytest.skip("running as root without setpriv: a read-only folder would not bind")
    caps = "-dac_override,-dac_read_search"
    return ("setpriv", "--bounding-set", caps, "--inh-caps", caps)


def test_a_read_only_destination_fails_before_any_work(cartpole, tmp_path, fault) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    (ro / "keep.txt").write_text("earlier work")
    ro_run = tmp_path / "ro_run"
    shutil.copytree(cartpole["run"], ro_run)
    before = {p.name: p.read_bytes() for p in ro_run.iterdir()}
    data, test, run = (str(cartpole[k]) for k in ("train", "test", "run"))
    collect = ["collect", "--env", "CartPole-v1", "--episodes", "2", "--quiet"]
    cases = [
        ("collect --out", [*collect, "--out", f"{ro}/x.npz"]),
        ("collect --test-out", [*collect, "--out", f"{tmp_path}/ok.npz",
                                "--test-out", f"{ro}/t.npz"]),
        ("train --out", ["train", data, "--policy", "ff", "--quiet", "--out", f"{ro}/run"]),
        ("train --resume of a read-only run", ["train", "--resume", str(ro_run), "--quiet"]),
        ("tune --out", ["tune", data, "--policy", "ff", "--out", f"{ro}/tune", "--quiet"]),
        ("evaluate --plot", ["evaluate", run, "--test", test, "--offline-only",
                             "--plot", f"{ro}/d.png"]),
        ("reproduce --out", ["reproduce", "--out", f"{ro}/rep", "--quiet"]),
        ("expert train --out", ["expert", "train", "--env", "CartPole-v1", "--out",
                                f"{ro}/experts"]),
    ]  # fmt: skip
    for p in (ro, ro_run):
        p.chmod(0o555)
    try:
        child = subprocess.run(
            [*_drop_root_prefix(), sys.executable, "-c", _DRIVER, json.dumps(cases)],
            capture_output=True, text=True, timeout=300, env=env_one_thread(),
        )  # fmt: skip
    finally:
        for p in (ro, ro_run):
            p.chmod(0o755)
    assert child.returncode == 0, child.stderr[-2000:]
    for r in json.loads(child.stdout):
        with fault("read-only", r["name"]):
            o = Outcome(r["rc"], "", r["err"])
            line = assert_one_line_error(o, "cannot write")
            assert str(ro) in line or str(ro_run) in line
    assert sorted(p.name for p in ro.iterdir()) == ["keep.txt"]
    assert {p.name: p.read_bytes() for p in ro_run.iterdir()} == before
    assert not (tmp_path / "ok.npz").exists()  # refused before the first dataset too


def _limit_file_size(limit: int):
    def preexec() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return preexec


def test_a_file_size_limit_is_one_line_and_leaves_no_partial_file(
    cartpole, tmp_path, run_cli, fault
) -> None:
    with fault("file-size", "ulimit -f during collect"):
        earlier = tmp_path / "earlier.npz"
        shutil.copy(cartpole["test"], earlier)
        big = tmp_path / "big.npz"
        o = kalmanbc("collect", "--env", "CartPole-v1", "--episodes", "4", "--n-envs", "4",
                     "--out", big, "--quiet", preexec_fn=_limit_file_size(64 * 1024))  # fmt: skip
        assert_one_line_error(o, big, "File too large")
        assert not big.exists() and not list(tmp_path.glob(".*.tmp"))
        load_dataset(earlier)  # untouched
    with fault("file-size", "ulimit -f during train; then a rerun without the limit works"):
        out = tmp_path / "run"
        args = ["train", cartpole["train"], "--policy", "ff", "--epochs", "1", "--quiet",
                "--out", out]  # fmt: skip
        o = kalmanbc(*args, preexec_fn=_limit_file_size(8 * 1024))
        line = assert_one_line_error(o, "File too large")
        assert "checkpoint.pt" in line or "best.pt" in line, line
        assert not (out / "checkpoint.pt").exists() and not list(out.glob(".*.tmp"))
        assert run_cli(*args).rc == 0


def test_a_closed_stdout_ends_quietly(cartpole, fault) -> None:
    with fault("pipe", "dataset info with its stdout closed early"):
        child = subprocess.Popen(
            [sys.executable, "-m", "kalmanbc", "dataset", "info", str(cartpole["train"]), "--json"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env_one_thread(),
        )  # fmt: skip
        child.stdout.close()  # before it writes anything: its first write meets a closed pipe
        err = child.stderr.read().decode()
        child.wait(timeout=120)
        assert child.returncode == 141 and err == "", err
    with fault("pipe", "kalmanbc dataset info FILE | head -1"):
        p = subprocess.run(
            f"{shlex.quote(sys.executable)} -m kalmanbc dataset info "
            f"{shlex.quote(str(cartpole['train']))} | head -1",
            shell=True, capture_output=True, text=True, env=env_one_thread(), timeout=120,
        )  # fmt: skip
        assert p.stdout.count("\n") == 1 and p.stderr == "", p.stderr


# --------------------------------------------------------------------------- reproduce
REPRO = ["reproduce", "--settings", "cartpole-v0", "--models", "ff", "--trials", "1",
         "--train-episodes", "6", "--test-episodes", "2", "--online-episodes", "2",
         "--epochs", "3", "--workers", "1", "--quiet"]  # fmt: skip
TRIAL = Path("runs/cartpole-v0/ff/trial0")


def _timeless(obj):
    """results.json without what depends on the clock (timings, wall times, the command)."""
    if isinstance(obj, dict):
        return {
            k: _timeless(v)
            for k, v in obj.items()
            if k not in ("timings", "command", "stage_compute_s", "started")
            and not k.endswith(("wall_s", "seconds"))
        }
    if isinstance(obj, list):
        return [_timeless(v) for v in obj]
    return obj


def _snapshot(out: Path) -> dict:
    """What a reproduction must give again: results.json without the clock, the trial's weights
    and its evaluation."""
    return {
        "results": _timeless(json.loads((out / "results.json").read_text())),
        "weights": {n: load_policy(out / TRIAL / n).state_dict() for n in ("best.pt", "last.pt")},
        "eval": _timeless(json.loads((out / TRIAL / "eval.json").read_text())),
    }


def _same_reproduction(out: Path, reference: dict) -> None:
    mine = _snapshot(out)
    assert mine["results"] == reference["results"]
    assert mine["eval"] == reference["eval"]
    for name, w in reference["weights"].items():
        assert same_weights(mine["weights"][name], w), name


@pytest.fixture(scope="module")
def reproduction(tmp_path_factory) -> tuple[Path, dict]:
    """An uninterrupted tiny reproduction and its snapshot: the reference of the kill cases, and
    the directory the marker cases damage (each leaves it repaired)."""
    from kalmanbc.cli import main

    out = tmp_path_factory.mktemp("reproduce") / "ref"
    assert main([*REPRO, "--out", str(out)]) == 0
    return out, _snapshot(out)


def test_reproduce_killed_in_train_and_in_evaluate_reruns_bit_identical(
    reproduction, tmp_path, run_cli, fault
) -> None:
    out = tmp_path / "rep"
    with fault("kill", "kill -9 in reproduce's train stage, then in its evaluate stage, then "
               "rerun: bit-identical"):  # fmt: skip
        child = popen_kalmanbc(*REPRO, "--out", out)
        wait_for((out / TRIAL / "checkpoint.pt").exists, child, "the trial's first checkpoint")
        kill9(child)
        assert not (out / TRIAL / "result.json").exists()
        child = popen_kalmanbc(*REPRO, "--out", out)
        wait_for((out / TRIAL / "result.json").exists, child, "the end of training")
        kill9(child)
        assert not (out / TRIAL / "eval.json").exists()
        o = run_cli(*REPRO, "--out", out)
        assert o.rc == 0, o.err
        assert "stale lock" in o.err  # the killed run's lock was taken over, and said
        _same_reproduction(out, reproduction[1])


@pytest.mark.parametrize(
    ("marker", "damage"),
    [
        ("eval.json", ""),
        ("eval.json", '{"offline": 1'),
        ("metrics.jsonl", '{"epoch": 0}\nnot json\n'),
        ("result.json", "[]"),
    ],
)
def test_reproduce_redoes_a_task_whose_marker_is_damaged(
    marker, damage, reproduction, tmp_path, run_cli, fault
) -> None:
    out, reference = reproduction
    with fault("reproduce-markers", f"{marker} holding {damage[:12]!r}: rerun repairs it"):
        (out / TRIAL / marker).write_text(damage)
        o = run_cli(*REPRO, "--out", out)
        assert o.rc == 0, o.err
        assert f"redoing cartpole-v0/ff/trial0: {marker} is damaged" in o.err
        _same_reproduction(out, reference)
        assert run_cli(*REPRO, "--out", out).err == ""  # repaired: nothing to redo


# --------------------------------------------------------------------------- Ctrl-C
def _sigint(child: subprocess.Popen) -> Outcome:
    import signal

    os.kill(child.pid, signal.SIGINT)
    _, err = child.communicate(timeout=60)
    return Outcome(child.returncode, "", err.decode())


def test_ctrl_c_in_train_and_collect_is_one_line_and_exit_130(
    cartpole, tmp_path, run_cli, fault
) -> None:
    with fault("interrupt", "Ctrl-C in train mid-epoch: one line naming the resume, exit 130"):
        run = tmp_path / "run"
        child = popen_kalmanbc("train", cartpole["train"], *TRAIN, "--out", run)
        wait_for((run / "checkpoint.pt").exists, child, "the first checkpoint")
        o = _sigint(child)
        line = assert_one_line_error(o, "interrupted", f"kalmanbc train --resume {run}")
        assert o.rc == 130, line
        assert not (run / LOCK_NAME).exists() and not list(run.glob(".*.tmp"))
        assert run_cli("train", "--resume", run, "--quiet").rc == 0
    with fault("interrupt", "Ctrl-C in collect between its datasets: one line, exit 130"):
        out = (tmp_path / "train.npz", tmp_path / "test.npz")
        child = popen_kalmanbc("collect", "--env", "CartPole-v1", "--episodes", 2,
                               "--test-episodes", 5000, "--quiet", "--out", out[0],
                               "--test-out", out[1])  # fmt: skip
        wait_for(out[0].exists, child, "the training split's file")
        o = _sigint(child)
        assert_one_line_error(o, "kalmanbc collect: interrupted")
        assert o.rc == 130
        assert not out[1].exists() and not list(tmp_path.glob(".*.tmp"))


def test_a_second_tune_into_a_running_one_is_refused(cartpole, tmp_path, run_cli, fault) -> None:
    out = tmp_path / "tune"
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(out)], stdout=subprocess.PIPE,
                              text=True, env=env_one_thread())  # fmt: skip
    with fault("concurrency", "a tune into a directory another tune holds"):
        try:
            assert holder.stdout.readline().strip() == "locked"
            grid = ["--lr", "0.001", "--hidden", "8", "--seq-len", "1", "--epochs", "1"]
            o = run_cli("tune", cartpole["train"], "--policy", "ff", *grid, "--out", out, "--quiet")
            assert f"pid {holder.pid}" in assert_one_line_error(o, out, "in use")
        finally:
            holder.kill()
            holder.wait()
        assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]  # no tune.json, no trial
