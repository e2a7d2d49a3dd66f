"""Tests of kalmanbc.training: the fit loop, its run directory, exact resume, and the search."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import nn
from torch.utils.data import Dataset, TensorDataset

from kalmanbc._io import atomic_save
from kalmanbc.training import TrainConfig, fit, load_checkpoint, predict

TESTS = Path(__file__).resolve().parent


# --------------------------------------------------------------------------- stand-ins
class TinyPolicy(nn.Module):
    """A stand-in following the policy interface: masked mean of the window and its last
    frame through a small MLP with dropout (so that resuming must restore torch's RNG)."""

    def __init__(
        self,
        obs_dim: int,
        n_actions: int,
        hidden: int = 8,
        dropout: float = 0.2,
    ) -> None:
        super().__init__()
        self.config = {
            "obs_dim": obs_dim,
            "n_actions": n_actions,
            "hidden": hidden,
            "dropout": dropout,
        }
        self.net = nn.Sequential(
            nn.Linear(2 * obs_dim, hidden),
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(hidden, n_actions),
        )

    def forward(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        m = mask.unsqueeze(-1).to(obs.dtype)
        mean = (obs * m).sum(1) / m.sum(1).clamp(min=1.0)
        return self.net(torch.cat([mean, obs[:, -1]], dim=-1))

    def save(self, path: str | os.PathLike[str]) -> None:
        blob = {"kind": "tiny", "config": self.config, "state": self.state_dict()}
        atomic_save(path, lambda f: torch.save(blob, f))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> TinyPolicy:
        blob = torch.load(path, weights_only=True)
        p = cls(**blob["config"])
        p.load_state_dict(blob["state"])
        return p


def make_windows(n: int, seed: int, length: int = 4, obs_dim: int = 3) -> TensorDataset:
    """Windows with front padding; the action is a learnable function of the last frame."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, length, obs_dim, generator=g)
    t = torch.randint(0, length, (n,), generator=g)  # steps into the episode
    mask = torch.arange(length)[None, :] >= (length - 1 - t)[:, None]
    obs = obs * mask.unsqueeze(-1)
    action = (obs[:, -1, 0] + 0.5 * obs[:, -1, 1] > 0).long()
    return TensorDataset(obs, mask, action)


class CrashAfter(Dataset):
    """Raises after ``n_items`` fetched windows: a crash at an arbitrary point of an epoch."""

    class Crash(Exception):
        pass

    def __init__(self, inner: Dataset, n_items: int, sleep_s: float = 0.0) -> None:
        self.inner, self.left, self.sleep_s = inner, n_items, sleep_s

    def __len__(self) -> int:
        return len(self.inner)

    def __getitem__(self, i: int) -> Any:
        self.left -= 1
        if self.left < 0:
            raise CrashAfter.Crash
        if self.sleep_s:
            time.sleep(self.sleep_s)
        return self.inner[i]


CFG = TrainConfig(lr=1e-2, batch_size=16, epochs=3, patience=None, checkpoint_every=4, seed=3)
N_TRAIN = 300  # 19 batches per epoch, the last one of 12


def _policy(seed: int = 0) -> TinyPolicy:
    torch.manual_seed(seed)
    return TinyPolicy(3, 2)


def _same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def _same_optimizer(a: dict[str, Any], b: dict[str, Any]) -> None:
    assert a["param_groups"] == b["param_groups"]
    assert a["state"].keys() == b["state"].keys()
    for k in a["state"]:
        for name, v in a["state"][k].items():
            assert torch.equal(v, b["state"][k][name]), (k, name)


def _strip_wall(history: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if not k.endswith("wall_s")} for r in history]


@pytest.fixture(autouse=True)
def _one_thread():
    # Bit-for-bit comparisons between processes: same thread count in both.
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory) -> tuple[Path, Any, TinyPolicy]:
    """One uninterrupted run, shared by the resume tests."""
    run = tmp_path_factory.mktemp("ref") / "run"
    policy = _policy()
    torch.set_num_threads(1)
    result = fit(policy, make_windows(N_TRAIN, 1), make_windows(80, 2), CFG, run, progress=False)
    return run, result, policy


# --------------------------------------------------------------------------- fit
def test_fit_learns_and_writes_the_run_directory(reference_run) -> None:
    run, result, policy = reference_run
    names = {p.name for p in run.iterdir()}
    assert names == {
        "config.json",
        "metrics.jsonl",
        "checkpoint.pt",
        "best.pt",
        "last.pt",
        "result.json",
    }  # and no temporary files left behind
    config = json.loads((run / "config.json").read_text())
    assert config["train"]["lr"] == CFG.lr and config["train"]["select"] == "accuracy"
    assert config["policy"] == {"class": "TinyPolicy", "config": policy.config}
    lines = (run / "metrics.jsonl").read_text().splitlines()
    history = [json.loads(x) for x in lines]
    assert [r["epoch"] for r in history] == [0, 1, 2] == [r["epoch"] for r in result.history]
    for r in history:
        assert 0.0 <= r["val_ece"] <= 1.0 and r["val_loss"] > 0
    # The linear rule is learnable: well above chance on validation.
    assert result.best["val_accuracy"] > 0.85
    assert history[-1]["train_loss"] < history[0]["train_loss"]
    # The policy holds the best weights, and best.pt holds them too.
    best = TinyPolicy.load(run / "best.pt")
    _same_state(best.state_dict(), policy.state_dict())
    acc = max(r["val_accuracy"] for r in history)
    assert result.best["val_accuracy"] == acc
    assert result.best_epoch == next(r["epoch"] for r in history if r["val_accuracy"] == acc)
    # predict() on the validation windows reproduces the logged best accuracy.
    logits, labels = predict(best, make_windows(80, 2))
    assert float((logits.argmax(1) == labels).float().mean()) == pytest.approx(acc)
    summary = json.loads((run / "result.json").read_text())
    assert summary["best_epoch"] == result.best_epoch and summary["epochs_run"] == 3


def test_same_seed_same_weights_and_seed_matters(tmp_path) -> None:
    a, b, c = _policy(), _policy(), _policy()
    tr, va = make_windows(120, 1), make_windows(40, 2)
    cfg = TrainConfig(lr=1e-2, batch_size=16, epochs=1, patience=None, seed=5)
    fit(a, tr, va, cfg, tmp_path / "a", progress=False)
    fit(b, tr, va, cfg, tmp_path / "b", progress=False)
    fit(c, tr, va, TrainConfig(**{**cfg.__dict__, "seed": 6}), tmp_path / "c", progress=False)
    _same_state(a.state_dict(), b.state_dict())
    assert not torch.equal(a.net[0].weight, c.net[0].weight)


def test_early_stopping_by_loss_and_patience(tmp_path) -> None:
    # lr so large that the validation loss gets worse after the first epochs; patience 1 stops.
    cfg = TrainConfig(
        lr=0.5, batch_size=8, epochs=30, patience=1, select="loss", seed=0, grad_clip=None
    )
    res = fit(
        _policy(), make_windows(160, 1), make_windows(40, 2), cfg, tmp_path / "r", progress=False
    )
    assert res.stopped_early and res.epochs_run < 30
    losses = [r["val_loss"] for r in res.history]
    assert res.best["val_loss"] == min(losses)
    assert res.epochs_run == res.best_epoch + 2  # exactly `patience` epochs after the best
    assert [r["best"] for r in res.history].count(True) >= 1


def test_gradient_clipping_bounds_the_gradient(tmp_path) -> None:
    # After fit, each parameter's .grad is the (clipped) gradient of the last batch.
    tr, va = make_windows(64, 1), make_windows(16, 2)
    base = dict(lr=1e-2, batch_size=16, epochs=1, patience=None, seed=0)

    def last_grad_norm(policy: TinyPolicy) -> float:
        return float(
            torch.linalg.vector_norm(
                torch.stack([torch.linalg.vector_norm(p.grad) for p in policy.parameters()])
            )
        )

    a, b = _policy(), _policy()
    ra = fit(a, tr, va, TrainConfig(**base, grad_clip=None), tmp_path / "a", progress=False)
    rb = fit(b, tr, va, TrainConfig(**base, grad_clip=0.05), tmp_path / "b", progress=False)
    assert last_grad_norm(a) > 0.1  # unclipped gradients are larger than the clip ...
    assert last_grad_norm(b) <= 0.05 * (1 + 1e-5)  # ... and clipping caps them
    # The logged norm is the norm before clipping, in both runs.
    assert ra.history[0]["grad_norm_mean"] > 0.1 and rb.history[0]["grad_norm_mean"] > 0.05


def test_fresh_run_refuses_an_existing_run(reference_run, tmp_path) -> None:
    run, _, _ = reference_run
    with pytest.raises(ValueError, match="already holds a run"):
        fit(_policy(), make_windows(N_TRAIN, 1), make_windows(80, 2), CFG, run, progress=False)


def test_resume_with_other_config_is_refused(reference_run) -> None:
    run, _, _ = reference_run
    other = TrainConfig(**{**CFG.__dict__, "lr": 0.5})
    with pytest.raises(ValueError, match=r"train.lr: 0.01 in the run, 0.5 now"):
        fit(
            _policy(),
            make_windows(N_TRAIN, 1),
            make_windows(80, 2),
            other,
            run,
            resume=True,
            progress=False,
        )


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"lr": 0.0}, "lr must be"),
        ({"batch_size": 0}, "batch_size"),
        ({"select": "f1"}, "select must be one of"),
        ({"patience": 0}, "patience"),
        ({"grad_clip": -1.0}, "grad_clip"),
        ({"seed": -1}, "seed"),
    ],
)
def test_bad_config(kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        TrainConfig(**kwargs)
    with pytest.raises(ValueError, match="unknown training options"):
        TrainConfig.from_dict({"learning_rate": 1e-3})


def test_bad_windows_and_policy(tmp_path) -> None:
    tr = make_windows(20, 1)
    with pytest.raises(ValueError, match="mask must be bool"):
        bad = TensorDataset(tr.tensors[0], tr.tensors[1].float(), tr.tensors[2])
        fit(_policy(), bad, tr, CFG, tmp_path / "x", progress=False)
    with pytest.raises(ValueError, match="do not match the training windows"):
        fit(_policy(), tr, make_windows(20, 2, length=5), CFG, tmp_path / "x", progress=False)
    with pytest.raises(ValueError, match="policy interface"):
        fit(nn.Linear(3, 2), tr, tr, CFG, tmp_path / "x", progress=False)
    assert not (tmp_path / "x").exists()  # refused before any work


# --------------------------------------------------------------------------- exact resume
def test_resume_after_crash_mid_epoch_gives_the_same_weights(reference_run, tmp_path) -> None:
    ref_dir, ref_result, ref_policy = reference_run
    run = tmp_path / "run"
    # Crash in epoch 1 after 10 of its 19 batches plus 5 windows: the last checkpoint is the
    # one after batch 8 of epoch 1.
    crashing = CrashAfter(make_windows(N_TRAIN, 1), N_TRAIN + 10 * 16 + 5)
    with pytest.raises(CrashAfter.Crash):
        fit(_policy(), crashing, make_windows(80, 2), CFG, run, progress=False)
    state = load_checkpoint(run)
    assert (state["epoch"], state["batch"]) == (1, 8)
    assert len(state["history"]) == 1
    # A differently initialised policy: everything must come from the checkpoint.
    policy = _policy(seed=99)
    result = fit(
        policy, make_windows(N_TRAIN, 1), make_windows(80, 2), CFG, run, resume=True, progress=False
    )
    _same_state(policy.state_dict(), ref_policy.state_dict())
    _same_state(
        TinyPolicy.load(run / "last.pt").state_dict(),
        TinyPolicy.load(ref_dir / "last.pt").state_dict(),
    )
    a, b = load_checkpoint(run), load_checkpoint(ref_dir)
    _same_state(a["model"], b["model"])
    _same_optimizer(a["optimizer"], b["optimizer"])
    assert torch.equal(a["rng"]["torch"], b["rng"]["torch"])
    assert _strip_wall(result.history) == _strip_wall(ref_result.history)
    # Resuming a finished run changes nothing.
    again = fit(
        _policy(seed=7),
        make_windows(N_TRAIN, 1),
        make_windows(80, 2),
        CFG,
        run,
        resume=True,
        progress=False,
    )
    assert _strip_wall(again.history) == _strip_wall(result.history)


_CHILD = """
import sys, torch
sys.path.insert(0, {tests!r})
torch.set_num_threads(1)
from test_training import CFG, N_TRAIN, CrashAfter, _policy, make_windows
from kalmanbc.training import fit
slow = CrashAfter(make_windows(N_TRAIN, 1), 10**9, sleep_s=0.002)
fit(_policy(), slow, make_windows(80, 2), CFG, {run!r}, progress=False)
"""


def test_resume_after_sigkill_mid_epoch_gives_the_same_weights(reference_run, tmp_path) -> None:
    ref_dir, ref_result, ref_policy = reference_run
    run = tmp_path / "run"
    child = subprocess.Popen([sys.executable, "-c", _CHILD.format(tests=str(TESTS), run=str(run))])
    try:
        deadline = time.monotonic() + 60
        while not (run / "checkpoint.pt").exists():
            assert child.poll() is None, "the training process ended before its first checkpoint"
            assert time.monotonic() < deadline, "no checkpoint within 60 s"
            time.sleep(0.01)
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait(timeout=30)
    state = load_checkpoint(run)
    assert state["batch"] > 0 and not state["finished"]  # killed mid-epoch
    policy = _policy(seed=99)
    result = fit(
        policy, make_windows(N_TRAIN, 1), make_windows(80, 2), CFG, run, resume=True, progress=False
    )
    _same_state(policy.state_dict(), ref_policy.state_dict())
    _same_state(load_checkpoint(run)["model"], load_checkpoint(ref_dir)["model"])
    assert _strip_wall(result.history) == _strip_wall(ref_result.history)
