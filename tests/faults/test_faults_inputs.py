"""Faults in what the user gives: out-of-range or non-finite data, locks held by others."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from faults_helpers import HOLD_LOCK, assert_one_line_error, env_one_thread

from kalmanbc.files import LOCK_NAME, directory_lock


def _rewrite(src: Path, dst: Path, **changes: object) -> Path:
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    np.savez(dst, **arrays)
    return dst


def _bad_datasets(train: Path, tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """name -> (file, what the error must say)."""
    with np.load(train) as z:
        action, next_obs, obs = z["action"], z["next_obs"], z["obs"]
    out = {}
    a = action.copy()
    a[250] = 7  # CartPole has 2 actions; step 250 is episode 1's step 50 (200-step episodes)
    out["action 7 of 2"] = (_rewrite(train, tmp_path / "a7.npz", action=a), "got 7 at step 250")
    a = action.copy()
    a[3] = -1
    out["negative action"] = (_rewrite(train, tmp_path / "neg.npz", action=a), "got -1 at step 3")
    out["float actions 0.5/1.5"] = (
        _rewrite(train, tmp_path / "float.npz", action=action + 0.5),
        "integer actions",
    )
    n = next_obs.copy()
    n[401, 2] = np.nan
    out["NaN in next_obs"] = (
        _rewrite(train, tmp_path / "nan.npz", next_obs=n),
        "next_obs: expected finite values",
    )
    o = obs.copy()
    o[5, 0] = np.inf
    out["inf in obs"] = (_rewrite(train, tmp_path / "inf.npz", obs=o), "obs: expected finite")
    return out


def test_out_of_range_data_is_refused_by_dataset_info_and_train(
    cartpole, tmp_path, run_cli, fault
) -> None:
    for name, (path, says) in _bad_datasets(cartpole["train"], tmp_path).items():
        with fault("data", f"{name}: dataset info"):
            line = assert_one_line_error(run_cli("dataset", "info", path), path, says)
            assert "episode" in line or "integer actions" in line
        with fault("data", f"{name}: train"):
            out = tmp_path / f"run-{path.stem}"
            o = run_cli("train", path, "--policy", "ff", "--out", out, "--quiet")
            assert_one_line_error(o, path, says)
            assert not out.exists()  # no half-made run directory to refuse a rerun


# --------------------------------------------------------------------------- locks
def test_a_held_lock_names_its_holder_and_a_dead_holders_lock_is_taken_over(
    tmp_path, fault
) -> None:
    d = tmp_path / "out"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(d)],
        stdout=subprocess.PIPE,
        text=True,
        env=env_one_thread(),
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        with (
            fault("lock", "a second process is refused, naming the holder's pid"),
            pytest.raises(ValueError, match=rf"in use by .*pid {holder.pid} on "),
            directory_lock(d, "train"),
        ):
            pass
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait(timeout=30)
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait()
    with fault("lock", "kill -9 of the holder: its lock is taken over, and said"):
        assert (d / LOCK_NAME).is_file()  # the dead holder could not clean up
        said: list[str] = []
        with directory_lock(d, "train", log=said.append):
            assert len(said) == 1 and f"pid {holder.pid}" in said[0]
            assert "no longer running" in said[0]
            with directory_lock(d, "nested"):  # re-entrant in one process
                pass
            assert (d / LOCK_NAME).is_file()
        assert not (d / LOCK_NAME).exists()


# --------------------------------------------------------------------------- conflicting options
def test_tbptt_without_whole_episodes_is_refused(cartpole, tmp_path, run_cli, fault) -> None:
    with fault("input", "train --tbptt 5 without --unit episode"):
        out = tmp_path / "run"
        o = run_cli("train", cartpole["train"], "--policy", "ff", "--tbptt", 5, "--out", out,
                    "--quiet")  # fmt: skip
        assert_one_line_error(o, "tbptt", "unit")
        assert not out.exists()


def test_a_failed_tune_configuration_is_one_line_naming_it_and_its_cause(
    cartpole, tmp_path, run_cli, fault
) -> None:
    """A grid point whose training diverges (lr 1e30): the other configuration is scored, and
    the search ends with one line naming the failed configuration, the cause and tune.json."""
    import json

    out = tmp_path / "tune"
    with fault("input", "tune: a grid point that diverges (lr 1e30)"):
        o = run_cli("tune", cartpole["train"], "--policy", "ff", "--lr", "1e30,0.001", "--hidden",
                    8, "--seq-len", 1, "--epochs", 1, "--out", out, "--quiet")  # fmt: skip
        assert o.rc == 2
        line = assert_one_line_error(o, "lr1e+30_h8_L1", "lr 1e+30, hidden 8, seq_len 1",
                                     "diverged", out / "tune.json")  # fmt: skip
        assert "1 of 2 configurations failed" in line
        state = json.loads((out / "tune.json").read_text())
        assert set(state["failed"]) == {"lr1e+30_h8_L1"} and set(state["trials"]) == {
            "lr0.001_h8_L1"
        }


# --------------------------------------------------------------------------- the filters' inputs
def _lgssm(T: int = 5):
    n = 2
    return {"F": np.eye(n), "H": np.eye(n), "Q": 0.1 * np.eye(n), "R": np.eye(n),
            "x0": np.zeros(n), "P0": np.eye(n), "zs": np.ones((T, n))}  # fmt: skip


def _both_filters(args: dict, **extra):
    """(name, call) for the numpy reference and the torch filter on the same arguments."""
    import torch

    from kalmanbc.filters import reference, torchkf

    def as_torch(v):
        return torch.as_tensor(v) if isinstance(v, np.ndarray) else v

    order = ("zs", "F", "H", "Q", "R", "x0", "P0")
    yield "reference", lambda: reference.kalman_filter(*(args[k] for k in order), **extra)
    yield (
        "torch",
        lambda: torchkf.kalman_filter(
            *(as_torch(args[k]) for k in order), **{k: as_torch(v) for k, v in extra.items()}
        ),
    )


@pytest.mark.parametrize("value", [1e155, 1e200, 1e300])
def test_huge_observations_are_refused_by_both_filters(value, fault) -> None:
    args = _lgssm()
    args["zs"][3, 1] = value
    for name, call in _both_filters(args):
        with (
            fault("input", f"{name} filter: an observation of {value:g}"),
            pytest.raises(ValueError, match=r"zs: .*too large"),
        ):
            call()


def test_a_float_mask_is_refused_by_both_filters(fault) -> None:
    args = _lgssm()
    mask = np.array([1.0, 0.5, 1.0, 1.0, 0.0])
    for name, call in _both_filters(args, mask=mask):
        with (
            fault("input", f"{name} filter: a float mask holding 0.5"),
            pytest.raises(ValueError, match=r"mask: expected bool"),
        ):
            call()
    ok = np.array([True, False, True, True, True])
    for _, call in _both_filters(args, mask=ok):
        call()  # a bool mask still works


@pytest.mark.parametrize("dt", [float("inf"), float("nan"), -0.02, 0.0])
def test_a_dkf_with_a_bad_dt_is_refused_at_construction(dt, fault) -> None:
    from kalmanbc.policies import make_policy

    with fault("input", f"make_policy('dkf', dt={dt})"), pytest.raises(ValueError, match="dt"):
        make_policy("dkf", 4, 2, dt=dt)
