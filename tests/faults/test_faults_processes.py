"""Faults of processes: kill -9 at chosen points then resume (bit-identical results), and
concurrent runs on one output."""

from __future__ import annotations

import numpy as np
from faults_helpers import kill9, popen_kalmanbc, same_weights, wait_for

from kalmanbc.data.dataset import load_dataset
from kalmanbc.policies import load_policy
from kalmanbc.training.fit import load_checkpoint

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
