"""Tests of kalmanbc.training: the fit loop, its run directory, exact resume, and the search."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import nn
from torch.utils.data import Dataset, TensorDataset

from kalmanbc._io import atomic_save
from kalmanbc.training import TrainConfig, fit, load_checkpoint, predict
from kalmanbc.training.rundir import TrainState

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


def _policy_weights(path: Path) -> dict[str, torch.Tensor]:
    """The weights in a kalmanbc policy file (best.pt, last.pt)."""
    from kalmanbc.policies import load_policy

    return load_policy(path).state_dict()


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


def test_the_default_batch_size_grows_with_the_dataset() -> None:
    """None: 32, doubled while an epoch would take over 1,000 batches, at most 512; a given size
    is kept whatever the data."""
    from kalmanbc.training.config import resolve_batch_size

    assert TrainConfig().batch_size is None
    cases = {1: 32, 32_000: 32, 32_001: 64, 64_000: 64, 64_001: 128, 160_000: 256}
    cases |= {512_001: 512, 10_000_000: 512}
    for n, want in cases.items():
        assert resolve_batch_size(None, n) == want, n
    assert resolve_batch_size(16, 10_000_000) == 16


def test_fit_records_the_batch_size_it_used_and_resumes_with_it(tmp_path) -> None:
    """A run with batch_size None over 33,000 windows trains in batches of 64 (517 updates an
    epoch) and writes 64 into config.json; resuming that run continues with 64."""
    tr, va = make_windows(33_000, 1, length=2), make_windows(40, 2, length=2)
    cfg = TrainConfig(lr=1e-2, epochs=1, patience=None, seed=5, checkpoint_every=0)
    from torch.optim.optimizer import register_optimizer_step_post_hook

    steps = []
    hook = register_optimizer_step_post_hook(lambda *a: steps.append(1))
    try:
        fit(_policy(), tr, va, cfg, tmp_path / "run", progress=False)
    finally:
        hook.remove()
    written = json.loads((tmp_path / "run" / "config.json").read_text())["train"]
    assert written["batch_size"] == 64
    assert len(steps) == -(-33_000 // 64)
    # The recorded size, not the rule, is the resumed run's: the same config resumes.
    again = TrainConfig.from_dict(written)
    fit(_policy(), tr, va, again, tmp_path / "run", resume=True, progress=False)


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
        ({"lr": 0.0}, "lr: expected a finite number > 0"),
        ({"batch_size": 0}, "batch_size"),
        ({"select": "f1"}, "select: expected one of"),
        ({"patience": 0}, "patience"),
        ({"grad_clip": -1.0}, "grad_clip"),
        ({"seed": -1}, "seed"),
        ({"ema": 1.0}, "ema: expected a finite number > 0 and < 1"),
        ({"ema": True}, "ema: expected"),
        ({"grad_clip": float("inf")}, "grad_clip: expected a finite number"),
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
def _crash_mid_epoch(cfg: TrainConfig, run: Path) -> None:
    """A run of ``cfg`` killed in epoch 1 after 10 of its 19 batches plus 5 windows: its last
    checkpoint is the one after batch 8 of epoch 1."""
    crashing = CrashAfter(make_windows(N_TRAIN, 1), N_TRAIN + 10 * 16 + 5)
    with pytest.raises(CrashAfter.Crash):
        fit(_policy(), crashing, make_windows(80, 2), cfg, run, progress=False)


def _resume(cfg: TrainConfig, run: Path, policy: TinyPolicy | None = None) -> Any:
    """Resume ``run`` into a differently initialised policy: everything must come from the
    checkpoint."""
    policy = _policy(seed=99) if policy is None else policy
    return fit(
        policy, make_windows(N_TRAIN, 1), make_windows(80, 2), cfg, run, resume=True, progress=False
    )


def test_resume_after_crash_mid_epoch_gives_the_same_weights(reference_run, tmp_path) -> None:
    ref_dir, ref_result, ref_policy = reference_run
    run = tmp_path / "run"
    _crash_mid_epoch(CFG, run)
    state = load_checkpoint(run)
    assert (state["epoch"], state["batch"]) == (1, 8)
    assert len(state["history"]) == 1
    policy = _policy(seed=99)
    result = _resume(CFG, run, policy)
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
    again = _resume(CFG, run, _policy(seed=7))
    assert _strip_wall(again.history) == _strip_wall(result.history)


# --------------------------------------------------------------------------- weight average
EMA_CFG = dataclasses.replace(CFG, ema=0.9)


def test_weight_average_is_the_stated_recursion_and_what_is_validated(tmp_path) -> None:
    from kalmanbc.training.averaging import WeightAverage

    # The recursion by hand on a module whose weights we set.
    module = nn.Linear(2, 1)
    avg = WeightAverage(module, 0.9, None)
    expected = module.weight.detach().clone()
    for t in range(1, 30):
        with torch.no_grad():
            module.weight.add_(1.0)
        avg.update()
        d = min(0.9, (1 + t) / (10 + t))
        expected = d * expected + (1 - d) * module.weight.detach()
        torch.testing.assert_close(avg.avg["weight"], expected)
    with avg.swapped():
        torch.testing.assert_close(module.weight.detach(), expected)
    assert not torch.allclose(module.weight.detach(), expected)  # raw weights back after

    # In fit: best.pt / last.pt hold the average, not the raw iterate, and validation scored it.
    run = tmp_path / "run"
    result = fit(
        _policy(), make_windows(N_TRAIN, 1), make_windows(80, 2), EMA_CFG, run, progress=False
    )
    state = load_checkpoint(run)
    raw, averaged = state["model"], state["ema"]["avg"]
    assert any(not torch.equal(raw[k], averaged[k]) for k in raw)
    _same_state(TinyPolicy.load(run / "last.pt").state_dict(), averaged)
    best = _policy()
    best.load_state_dict(state["best"]["model"])
    best.eval()
    val = make_windows(80, 2)
    acc = float((best(val.tensors[0], val.tensors[1]).argmax(1) == val.tensors[2]).float().mean())
    assert acc == pytest.approx(result.best["val_accuracy"])


def test_resume_with_a_weight_average_gives_the_same_weights(tmp_path) -> None:
    ref = tmp_path / "ref"
    fit(_policy(), make_windows(N_TRAIN, 1), make_windows(80, 2), EMA_CFG, ref, progress=False)
    run = tmp_path / "run"
    _crash_mid_epoch(EMA_CFG, run)
    _resume(EMA_CFG, run)
    a, b = load_checkpoint(run), load_checkpoint(ref)
    _same_state(a["model"], b["model"])
    _same_state(a["ema"]["avg"], b["ema"]["avg"])
    assert a["ema"]["updates"] == b["ema"]["updates"]
    _same_state(
        TinyPolicy.load(run / "best.pt").state_dict(), TinyPolicy.load(ref / "best.pt").state_dict()
    )


#: A run of EMA_CFG killed in epoch 1 (``_crash_mid_epoch``), written by the loop before its state
#: was a TrainState: the checkpoint format of version 1 as it was on disk.
V1_RUN = Path(__file__).parent / "data" / "train-checkpoint-v1"
V1_KEYS = ["format", "version", "epoch", "batch", "running", "history", "best", "since_best"]
V1_KEYS += ["finished", "stopped_early", "wall_s", "model", "optimizer", "rng", "ema"]


def test_train_state_round_trips_the_checkpoint_dictionary() -> None:
    raw = load_checkpoint(V1_RUN)
    assert list(raw) == V1_KEYS
    state = TrainState.from_dict(raw)
    assert (state.epoch, state.batch, len(state.history), state.finished) == (1, 8, 1, False)
    assert state.ema is not None and state.extra == {}
    again = state.to_dict()
    assert list(again) == V1_KEYS and all(again[k] is raw[k] for k in V1_KEYS[2:])
    # a fresh state writes the keys it has, in the same order; unknown keys are kept
    assert list(TrainState().to_dict()) == V1_KEYS[:11]
    assert list(TrainState.from_dict({**raw, "later": 1}).to_dict()) == [*V1_KEYS, "later"]
    with pytest.raises(ValueError, match=r"lacks \['since_best'\]"):
        TrainState.from_dict({k: v for k, v in raw.items() if k != "since_best"})


def test_a_version_1_checkpoint_resumes_to_the_same_weights(tmp_path) -> None:
    run = tmp_path / "run"
    shutil.copytree(V1_RUN, run)
    ref = tmp_path / "ref"
    fit(_policy(), make_windows(N_TRAIN, 1), make_windows(80, 2), EMA_CFG, ref, progress=False)
    result = _resume(EMA_CFG, run)
    a, b = load_checkpoint(run), load_checkpoint(ref)
    assert list(a) == V1_KEYS
    _same_state(a["model"], b["model"])
    _same_state(a["ema"]["avg"], b["ema"]["avg"])
    _same_optimizer(a["optimizer"], b["optimizer"])
    assert torch.equal(a["rng"]["torch"], b["rng"]["torch"])
    assert _strip_wall(result.history) == _strip_wall(a["history"]) == _strip_wall(b["history"])
    _same_state(
        TinyPolicy.load(run / "best.pt").state_dict(), TinyPolicy.load(ref / "best.pt").state_dict()
    )


class PrevActionPolicy(TinyPolicy):
    """A stand-in with a control input: it reads the previous actions of the window."""

    uses_prev_action = True

    def forward(self, obs, mask, prev_action=None):  # type: ignore[override]
        assert prev_action is not None and prev_action.shape == mask.shape
        return super().forward(obs, mask) + 0.1 * prev_action[:, -1:].float()


def test_prev_action_windows_reach_policies_with_a_control_input(tmp_path) -> None:
    obs, mask, action = make_windows(64, 1).tensors
    prev = torch.where(mask, torch.randint(0, 2, mask.shape), torch.full_like(action[:1], -1))
    with_prev = TensorDataset(obs, mask, action, prev)
    cfg = TrainConfig(epochs=1, patience=None, batch_size=16)
    torch.manual_seed(0)
    res = fit(PrevActionPolicy(3, 2), with_prev, with_prev, cfg, tmp_path / "a", progress=False)
    assert res.epochs_run == 1
    with pytest.raises(ValueError, match="no prev_action"):
        fit(
            PrevActionPolicy(3, 2),
            make_windows(64, 1),
            with_prev,
            cfg,
            tmp_path / "b",
            progress=False,
        )


# --------------------------------------------------------------------------- real policies, data
def _synthetic_dataset(path: Path, n_episodes: int, seed: int) -> Path:
    """A dataset file in the `kalmanbc collect` format; the action depends on the last two
    observations (a velocity sign), so a window helps."""
    from kalmanbc.data import Dataset as BCDataset
    from kalmanbc.data import save_dataset

    rng = np.random.default_rng(seed)
    lengths = rng.integers(15, 35, size=n_episodes)
    obs = rng.normal(size=(int(lengths.sum()), 3)).astype(np.float32)
    episode = np.repeat(np.arange(n_episodes), lengths)
    prev = np.roll(obs[:, 0], 1)
    prev[np.r_[0, np.cumsum(lengths)[:-1]]] = 0.0  # no previous step at an episode's start
    action = ((obs[:, 0] - prev) + 0.3 * obs[:, 1] > 0).astype(np.int64)
    last = np.r_[episode[1:] != episode[:-1], True]
    ds = BCDataset(
        obs=obs,
        action=action,
        reward=np.ones(len(obs), np.float32),
        next_obs=np.roll(obs, -1, axis=0),
        terminated=last,
        truncated=np.zeros(len(obs), bool),
        episode=episode,
        metadata={"env_id": "Synthetic-v0", "dt": 0.02, "seed": seed},
    )
    save_dataset(ds, path)
    return path


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory) -> Path:
    return _synthetic_dataset(tmp_path_factory.mktemp("data") / "small.npz", 40, 0)


@pytest.mark.parametrize(
    ("name", "kwargs"),
    [
        ("lstm", {"hidden": 8, "window": 4}),
        ("dkf", {"latent_dim": 2, "window": 4, "dt": 0.02}),
        ("ff", {"hidden": 8, "frame_stack": 2}),
    ],
)
def test_real_policies_resume_after_crash(small_dataset, tmp_path, name, kwargs) -> None:
    from kalmanbc.data import WindowDataset, load_dataset, split_episodes
    from kalmanbc.policies import make_policy

    ds = load_dataset(small_dataset)
    tr_eps, va_eps = split_episodes(ds, 0.25, seed=0)
    tr, va = WindowDataset(ds, 4, episodes=tr_eps), WindowDataset(ds, 4, episodes=va_eps)
    cfg = TrainConfig(lr=1e-2, batch_size=32, epochs=2, patience=None, checkpoint_every=3)
    n_batches = -(-len(tr) // 32)
    ref = make_policy(name, 3, 2, **kwargs)
    ref_res = fit(ref, tr, va, cfg, tmp_path / "ref", progress=False)
    # Crash in epoch 1, a little after its 4th batch: resume from the checkpoint after batch 3.
    crash = CrashAfter(tr, len(tr) + 4 * 32 + 7)
    with pytest.raises(CrashAfter.Crash):
        fit(make_policy(name, 3, 2, **kwargs), crash, va, cfg, tmp_path / "run", progress=False)
    assert (
        load_checkpoint(tmp_path / "run")["epoch"],
        load_checkpoint(tmp_path / "run")["batch"],
    ) == (1, 3) and n_batches > 4
    policy = make_policy(name, 3, 2, **kwargs)
    with torch.no_grad():  # other weights: everything must come from the checkpoint
        for p in policy.parameters():
            p.add_(1.0)
    res = fit(policy, tr, va, cfg, tmp_path / "run", resume=True, progress=False)
    _same_state(policy.state_dict(), ref.state_dict())
    _same_state(
        _policy_weights(tmp_path / "run" / "last.pt"), _policy_weights(tmp_path / "ref" / "last.pt")
    )
    assert _strip_wall(res.history) == _strip_wall(ref_res.history)
    assert res.best["val_accuracy"] > 0.6  # it learned something in two epochs


# --------------------------------------------------------------------------- the CLI
def _cli(*argv: str) -> int:
    from kalmanbc.cli import main

    return main(list(argv))


TRAIN_ARGS = (
    "--policy",
    "lstm",
    "--hidden",
    "8",
    "--seq-len",
    "4",
    "--epochs",
    "2",
    "--batch-size",
    "16",
    "--lr",
    "1e-2",
    "--checkpoint-every",
    "5",
    "--quiet",
)


def test_cli_train_writes_a_run_and_refuses_options_with_resume(
    small_dataset, tmp_path, capsys
) -> None:
    from kalmanbc.policies import load_policy

    run = tmp_path / "run"
    assert _cli("train", str(small_dataset), *TRAIN_ARGS, "--out", str(run), "--json") == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["epochs_run"] == 2 and summary["best"]["val_accuracy"] > 0.6
    config = json.loads((run / "config.json").read_text())
    assert config["data"]["policy"] == "lstm" and config["data"]["seq_len"] == 4
    assert config["data"]["policy_args"] == {"hidden": 8, "window": 4, "seed": 0}
    assert config["train"]["lr"] == 1e-2 and config["train"]["patience"] == 5
    best = load_policy(run / "best.pt")
    assert best.config["hidden"] == 8 and best.metadata["env_id"] == "Synthetic-v0"
    # Resuming a finished run is a no-op that prints the same result.
    assert _cli("train", "--resume", str(run), "--quiet", "--json") == 0
    assert json.loads(capsys.readouterr().out)["best"] == summary["best"]
    assert _cli("train", "--resume", str(run), "--lr", "0.1") == 2
    assert "drop ['lr']" in capsys.readouterr().err
    assert _cli("train", str(small_dataset), "--out", str(tmp_path / "x")) == 2
    assert "--policy" in capsys.readouterr().err
    assert _cli("train", str(small_dataset), *TRAIN_ARGS, "--out", str(run)) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert (
        _cli(
            "train",
            str(small_dataset),
            "--policy",
            "dkf",
            "--policy-arg",
            "nodes=3",
            "--out",
            str(tmp_path / "y"),
        )
        == 2
    )
    assert "does not take ['nodes']" in capsys.readouterr().err


def test_cli_train_dkf_with_control_input(small_dataset, tmp_path, capsys) -> None:
    run = tmp_path / "dkf"
    argv = (
        "train",
        str(small_dataset),
        "--policy",
        "dkf",
        "--hidden",
        "2",
        "--seq-len",
        "3",
        "--epochs",
        "1",
        "--policy-arg",
        "control=true",
        "--out",
        str(run),
        "--quiet",
    )
    assert _cli(*argv) == 0
    data = json.loads((run / "config.json").read_text())["data"]
    # dt and the other unset arguments from the dataset (training.run.dataset_defaults); the
    # control input gets prev_action windows.
    assert data["policy_args"] == {
        "latent_dim": 2,
        "window": 3,
        "control": True,
        "seed": 0,
        "dt": 0.02,
        "head_inputs": ["mean", "prediction", "obs"],
        "head_hidden": 64,
        "head_residual": True,
        "method": "euler",
    }
    assert "best epoch 0 of 1" in capsys.readouterr().out


@pytest.mark.slow
def test_cli_train_killed_mid_epoch_resumes_to_the_same_weights(tmp_path, capsys) -> None:
    data = _synthetic_dataset(tmp_path / "big.npz", 150, 1)  # ~3,600 windows, 180 batches
    ref, run = tmp_path / "ref", tmp_path / "run"
    assert _cli("train", str(data), *TRAIN_ARGS, "--out", str(ref)) == 0
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # the same thread count as this process
    child = subprocess.Popen(
        [sys.executable, "-m", "kalmanbc", "train", str(data), *TRAIN_ARGS, "--out", str(run)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        while not (run / "checkpoint.pt").exists():
            assert child.poll() is None, "the training process ended before its first checkpoint"
            assert time.monotonic() < deadline, "no checkpoint within 60 s"
            time.sleep(0.005)
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL
    state = load_checkpoint(run)
    assert state["epoch"] == 0 and state["batch"] > 0  # killed in the middle of the first epoch
    assert not (run / "last.pt").exists()
    assert _cli("train", "--resume", str(run), "--quiet") == 0
    for name in ("best.pt", "last.pt"):
        _same_state(_policy_weights(run / name), _policy_weights(ref / name))
    a, b = load_checkpoint(run), load_checkpoint(ref)
    _same_optimizer(a["optimizer"], b["optimizer"])
    assert _strip_wall(a["history"]) == _strip_wall(b["history"])


# --------------------------------------------------------------------------- tune
def test_rank_is_accuracy_then_loss() -> None:
    from kalmanbc.training.tune import rank

    trials = [
        {"key": "a", "val_accuracy": 0.90, "val_loss": 0.20},
        {"key": "b", "val_accuracy": 0.95, "val_loss": 0.40},
        {"key": "c", "val_accuracy": 0.95, "val_loss": 0.30},
    ]
    assert [t["key"] for t in rank(trials)] == ["c", "b", "a"]


def test_grid_parsing_and_validation(tmp_path) -> None:
    from kalmanbc.training.tune import check_grid, load_grid, parse_values

    assert parse_values("1e-3, 1e-2", "lr") == [0.001, 0.01]
    assert parse_values("4,16", "hidden") == [4, 16]
    with pytest.raises(ValueError, match="--seq-len: expected comma-separated ints"):
        parse_values("4,x", "seq_len")
    with pytest.raises(ValueError, match="missing \\['seq_len'\\]"):
        check_grid({"lr": [1e-3], "hidden": [4]})
    with pytest.raises(ValueError, match="ints >= 1"):
        check_grid({"lr": [1e-3], "hidden": [0], "seq_len": [4]})
    (tmp_path / "g.json").write_text('{"lr": [0.001], "hidden": [4, 8], "seq_len": [2]}')
    assert load_grid(tmp_path / "g.json") == {"lr": [0.001], "hidden": [4, 8], "seq_len": [2]}


@pytest.mark.slow
def test_cli_tune_parallel_ranked_and_resumable(small_dataset, tmp_path, capsys) -> None:
    out = tmp_path / "search"
    common = (
        "tune",
        str(small_dataset),
        "--policy",
        "lstm",
        "--lr",
        "1e-2,3e-2",
        "--seq-len",
        "3",
        "--epochs",
        "1",
        "--batch-size",
        "32",
        "--workers",
        "2",
        "--out",
        str(out),
        "--quiet",
        "--json",
    )
    assert _cli(*common, "--hidden", "4,8") == 0
    state = json.loads(capsys.readouterr().out)
    keys = {"lr0.01_h4_L3", "lr0.01_h8_L3", "lr0.03_h4_L3", "lr0.03_h8_L3"}
    assert set(state["trials"]) == keys
    ranked = [state["trials"][k] for k in state["ranking"]]
    assert [(-t["val_accuracy"], t["val_loss"]) for t in ranked] == sorted(
        (-t["val_accuracy"], t["val_loss"]) for t in ranked
    )
    assert state["best"]["key"] == state["ranking"][0]
    on_disk = json.loads((out / "tune.json").read_text())
    assert on_disk["trials"] == state["trials"]
    # Each trial is a training run of its own configuration.
    cfg = json.loads((out / "trials" / "lr0.03_h8_L3" / "config.json").read_text())
    assert cfg["train"]["lr"] == 0.03 and cfg["data"]["policy_args"]["hidden"] == 8
    assert cfg["data"]["policy_args"]["window"] == 3 and cfg["train"]["patience"] is None
    # Running again with one more hidden size trains only the two new configurations.
    stamps = {k: (out / "trials" / k / "result.json").stat().st_mtime_ns for k in keys}
    assert _cli(*common, "--hidden", "4,8,2", "--workers", "1") == 0
    again = json.loads(capsys.readouterr().out)
    assert set(again["trials"]) == keys | {"lr0.01_h2_L3", "lr0.03_h2_L3"}
    assert {k: again["trials"][k] for k in keys} == state["trials"]
    assert stamps == {k: (out / "trials" / k / "result.json").stat().st_mtime_ns for k in keys}
    # A different search in the same directory is refused.
    assert _cli(*common[:-4], "--epochs", "2", "--out", str(out), "--hidden", "4") == 2
    assert "different search" in capsys.readouterr().err


def test_cli_tune_errors(small_dataset, tmp_path, capsys, monkeypatch) -> None:
    base = ("tune", str(small_dataset), "--out", str(tmp_path / "s"), "--quiet")
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "ray", None)  # as where the extra is not installed
        ray_args = ("--backend", "ray", "--hidden", "4", "--lr", "1e-3", "--seq-len", "2")
        assert _cli(*base, *ray_args) == 2
    err = capsys.readouterr().err
    assert "kalmanbc[ray]" in err and "not installed" in err
    assert _cli(*base, "--lr", "fast") == 2
    assert "--lr: expected comma-separated floats" in capsys.readouterr().err
    (tmp_path / "g.json").write_text('{"lr": [0.001], "hidden": [4], "seq_len": [2]}')
    assert _cli(*base, "--grid", str(tmp_path / "g.json"), "--lr", "1e-3") == 2
    assert "not both" in capsys.readouterr().err
    assert (
        _cli(
            *base,
            "--policy",
            "dkf",
            "--policy-arg",
            "mode=bogus",
            "--lr",
            "1e-3",
            "--hidden",
            "2",
            "--seq-len",
            "2",
        )
        == 2
    )
    assert "configuration lr0.001_h2_L2" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()  # nothing was started


def test_run_files_hold_paths_relative_to_the_run_directory(small_dataset, tmp_path) -> None:
    import shutil

    from kalmanbc.evaluation.evaluate import resolve_target
    from kalmanbc.policies import read_policy_file
    from kalmanbc.training import resume_bc, train_bc

    work = tmp_path / "a"
    (work / "data").mkdir(parents=True)
    shutil.copy(small_dataset, work / "data" / "d.npz")
    cfg = TrainConfig(lr=1e-2, batch_size=64, epochs=1, patience=None)
    train_bc(work / "data" / "d.npz", "ff", work / "runs" / "r", cfg, progress=False)
    run = work / "runs" / "r"
    config = json.loads((run / "config.json").read_text())
    assert config["data"]["dataset"] == "../../data/d.npz"
    assert json.loads((run / "result.json").read_text())["run_dir"] == "."
    meta = read_policy_file(run / "best.pt")["metadata"]
    assert meta["run_dir"] == "." and meta["dataset"] == "../../data/d.npz"
    for path in run.iterdir():  # no file of the run names the machine's folders
        if path.suffix in (".json", ".jsonl"):
            assert str(tmp_path) not in path.read_text(), path.name
    # the run and its data moved together still find each other
    shutil.move(work, tmp_path / "b")
    moved = tmp_path / "b" / "runs" / "r"
    tgt = resolve_target(moved / "best.pt")
    assert tgt.run_dir == moved and tgt.train_dataset.resolve() == (
        tmp_path / "b" / "data" / "d.npz"
    )
    assert resume_bc(moved, progress=False).epochs_run == 1  # finished: reloads, trains nothing


def test_polyak_update_is_the_stated_lerp_and_copies_integer_state() -> None:
    from kalmanbc.training.averaging import polyak_update

    target, source = nn.BatchNorm1d(3), nn.BatchNorm1d(3)
    with torch.no_grad():
        source.weight.fill_(2.0)
        target.weight.fill_(1.0)
    source.num_batches_tracked.fill_(7)
    polyak_update(target, source, 0.25)
    torch.testing.assert_close(target.weight.detach(), torch.full((3,), 1.25))
    assert int(target.num_batches_tracked) == 7
    polyak_update(target, source, 1.0)
    torch.testing.assert_close(target.weight.detach(), source.weight.detach())
    with pytest.raises(ValueError, match="different state entries"):
        polyak_update(nn.Linear(2, 1), nn.Linear(2, 1, bias=False), 0.5)
