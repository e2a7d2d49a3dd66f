"""Faults in files: flipped bytes, truncation, malicious pickles, stale temporary files."""

from __future__ import annotations

import os
import pickle
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from faults_helpers import (
    assert_one_line_error,
    flip_byte,
    tensor_data_offset,
)

from kalmanbc.data.experts import EXPERTS_DIR, load_qnetwork
from kalmanbc.files import load_torch, remove_stale_temporaries, save_torch
from kalmanbc.policies import load_policy
from kalmanbc.training.fit import load_checkpoint

EXPERT = EXPERTS_DIR / "dqn_CartPole-v1.pt"


def _copy_run(cartpole: dict[str, Path], tmp_path: Path) -> Path:
    # A run names its dataset relative to the run directory: they are copied together.
    run = tmp_path / "run"
    shutil.copytree(cartpole["run"], run)
    shutil.copy(cartpole["train"], tmp_path / cartpole["train"].name)
    return run


def _evaluate_args(target: Path, cartpole: dict[str, Path]) -> list[object]:
    return ["evaluate", target, "--test", cartpole["test"], "--offline-only", "--quiet"]


# --------------------------------------------------------------------------- flipped bytes
def test_a_flipped_byte_in_each_kind_of_weights_file_is_refused_by_the_cli(
    cartpole, tmp_path, run_cli, fault
) -> None:
    run = _copy_run(cartpole, tmp_path)
    with fault("integrity", "flipped tensor byte in best.pt: evaluate RUN"):
        flip_byte(run / "best.pt", tensor_data_offset(run / "best.pt"))
        line = assert_one_line_error(run_cli(*_evaluate_args(run, cartpole)), "best.pt")
        assert "damaged" in line
    with fault("integrity", "flipped tensor byte in a policy file: evaluate FILE"):
        policy = tmp_path / "policy.pt"
        shutil.copy(cartpole["run"] / "last.pt", policy)
        flip_byte(policy, tensor_data_offset(policy))
        assert_one_line_error(run_cli(*_evaluate_args(policy, cartpole)), "policy.pt", "damaged")
    with fault("integrity", "flipped tensor byte in checkpoint.pt: train --resume"):
        ckpt = run / "checkpoint.pt"
        before = {p.name: p.read_bytes() for p in run.iterdir() if p.name != "checkpoint.pt"}
        flip_byte(ckpt, tensor_data_offset(ckpt))
        assert_one_line_error(run_cli("train", "--resume", run, "--quiet"), "checkpoint.pt")
        after = {p.name: p.read_bytes() for p in run.iterdir() if p.name != "checkpoint.pt"}
        assert after == before  # nothing rewritten
    with fault("integrity", "flipped tensor byte in an expert file: collect --expert"):
        expert = tmp_path / "dqn_CartPole-v1.pt"
        shutil.copy(EXPERT, expert)
        flip_byte(expert, tensor_data_offset(expert))
        out = tmp_path / "never.npz"
        o = run_cli("collect", "--env", "CartPole-v1", "--episodes", 1, "--expert", expert,
                    "--out", out, "--quiet")  # fmt: skip
        assert_one_line_error(o, expert, "damaged")
        assert not out.exists()
    with fault("integrity", "flipped byte in a dataset file: dataset info"):
        data = tmp_path / "data.npz"
        shutil.copy(cartpole["train"], data)
        with zipfile.ZipFile(data) as z:
            info = z.getinfo("obs.npy")
        flip_byte(data, info.header_offset + 30 + len(info.filename) + info.file_size // 2)
        assert_one_line_error(run_cli("dataset", "info", data), data)


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return load_policy(path).state_dict()


@pytest.mark.parametrize(
    ("kind", "load"),
    [
        ("policy", lambda p: load_policy(p).state_dict()),
        ("checkpoint", lambda p: load_checkpoint(p.parent)["model"]),
        ("expert", lambda p: load_qnetwork(p).state_dict()),
    ],
)
def test_every_single_byte_flip_is_refused_or_harmless(
    kind, load, cartpole, tmp_path, fault
) -> None:
    """64 flips spread over the whole file: each is either refused with a ValueError naming the
    file, or (a byte the zip format does not read, such as alignment padding) gives back exactly
    the original weights."""
    source = {
        "policy": cartpole["run"] / "best.pt",
        "checkpoint": cartpole["run"] / "checkpoint.pt",
        "expert": EXPERT,
    }[kind]
    path = tmp_path / source.name
    shutil.copy(source, path)
    reference = load(path)
    size = path.stat().st_size
    offsets = np.random.default_rng(0).choice(size, 64, replace=False)
    with fault("integrity", f"64 single-byte flips over a {kind} file"):
        refused = 0
        for off in offsets:
            shutil.copy(source, path)
            flip_byte(path, int(off))
            try:
                got = load(path)
            except ValueError as exc:
                assert path.name in str(exc)
                refused += 1
                continue
            assert set(got) == set(reference), off
            assert all(torch.equal(got[k], reference[k]) for k in reference), off
        assert refused >= 48  # almost every byte of a torch file is covered


def test_a_rewritten_payload_with_a_valid_zip_is_caught_by_the_digest(tmp_path, fault) -> None:
    with fault("integrity", "payload rewritten with correct zip CRCs (stale sha256)"):
        path = tmp_path / "ckpt.pt"
        save_torch(path, {"w": torch.zeros(4)})
        blob = torch.load(path, weights_only=True)
        blob["w"][2] = 1.0
        torch.save(blob, path)
        with zipfile.ZipFile(path) as z:
            assert z.testzip() is None  # the container is consistent
        with pytest.raises(ValueError, match=r"ckpt\.pt: damaged checkpoint file .*sha256"):
            load_torch(path, "checkpoint")


def test_a_file_without_a_digest_loads_with_the_crc_check(tmp_path, fault) -> None:
    with fault("integrity", "a file of the format before digests (CRC only)"):
        path = tmp_path / "old.pt"
        torch.save({"w": torch.arange(4.0)}, path)
        assert torch.equal(load_torch(path, "old")["w"], torch.arange(4.0))
        flip_byte(path, tensor_data_offset(path))
        with pytest.raises(ValueError, match=r"old\.pt: damaged old file \(CRC-32"):
            load_torch(path, "old")


# --------------------------------------------------------------------------- truncation
@pytest.mark.parametrize("keep", [0.0, 0.5, 0.999])
def test_truncated_files_are_refused_by_the_cli(keep, cartpole, tmp_path, run_cli, fault) -> None:
    def truncate(p: Path) -> None:
        data = p.read_bytes()
        p.write_bytes(data[: int(len(data) * keep)])

    run = _copy_run(cartpole, tmp_path)
    with fault("truncated", f"best.pt cut to {keep:.1%}: evaluate"):
        truncate(run / "best.pt")
        assert_one_line_error(run_cli(*_evaluate_args(run, cartpole)), "best.pt")
    with fault("truncated", f"checkpoint.pt cut to {keep:.1%}: train --resume"):
        truncate(run / "checkpoint.pt")
        assert_one_line_error(run_cli("train", "--resume", run, "--quiet"), "checkpoint.pt")
    with fault("truncated", f"expert cut to {keep:.1%}: expert eval"):
        expert = tmp_path / "dqn_CartPole-v1.pt"
        shutil.copy(EXPERT, expert)
        truncate(expert)
        o = run_cli("expert", "eval", "--env", "CartPole-v1", "--expert", expert, "--episodes", 1)
        assert_one_line_error(o, expert)
    with fault("truncated", f"dataset cut to {keep:.1%}: dataset info"):
        data = tmp_path / "data.npz"
        shutil.copy(cartpole["train"], data)
        truncate(data)
        assert_one_line_error(run_cli("dataset", "info", data), data)


# --------------------------------------------------------------------------- malicious pickles
class _Evil:
    """Unpickling it would create the file ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _evil_torch(path: Path, marker: Path, like: dict | None = None) -> None:
    blob = dict(like or {})
    blob["format"] = blob.get("format", "kalmanbc.policy")
    blob["payload"] = _Evil(marker)
    torch.save(blob, path)


def test_malicious_pickles_are_refused_by_every_loader_the_cli_reaches(
    cartpole, tmp_path, run_cli, fault
) -> None:
    marker = tmp_path / "PWNED"
    run = _copy_run(cartpole, tmp_path)
    evil_pt = tmp_path / "evil.pt"
    _evil_torch(evil_pt, marker)
    raw = tmp_path / "raw.pt"  # a plain pickle, not a torch zip
    raw.write_bytes(pickle.dumps(_Evil(marker)))
    evil_npz = tmp_path / "evil.npz"
    np.savez(evil_npz, obs=np.array([_Evil(marker)], dtype=object))
    raw_npz = tmp_path / "raw.npz"
    raw_npz.write_bytes(pickle.dumps(_Evil(marker)))
    shutil.copy(evil_pt, run / "best.pt")
    run2 = _copy_run(cartpole, tmp_path / "second")
    _evil_torch(run2 / "checkpoint.pt", marker)
    test = cartpole["test"]
    online = ["--online-only", "--episodes", 1]
    collect = ["collect", "--env", "CartPole-v1", "--episodes", 1, "--out", tmp_path / "x.npz"]
    expert_eval = ["expert", "eval", "--env", "CartPole-v1", "--episodes", 1]
    cases = {
        "evaluate RUN (best.pt)": (["evaluate", run, "--test", test, "--offline-only"], "best.pt"),
        "evaluate a policy file": (["evaluate", evil_pt, *online], evil_pt),
        "evaluate a raw pickle": (["evaluate", raw, *online], raw),
        "train --resume (checkpoint.pt)": (["train", "--resume", run2], "checkpoint.pt"),
        "collect --expert": ([*collect, "--expert", evil_pt], evil_pt),
        "expert eval --expert (raw pickle)": ([*expert_eval, "--expert", raw], raw),
        "dataset info (object array)": (["dataset", "info", evil_npz], evil_npz),
        "dataset info (raw pickle)": (["dataset", "info", raw_npz], raw_npz),
        "evaluate --test (object array)": (
            ["evaluate", cartpole["run"], "--test", evil_npz, "--offline-only"],
            evil_npz,
        ),
        "train DATA (object array)": (
            ["train", evil_npz, "--policy", "ff", "--out", tmp_path / "r", "--quiet"],
            evil_npz,
        ),
    }
    for name, (args, named) in cases.items():
        with fault("pickle", name):
            assert_one_line_error(run_cli(*args), named)
            assert not marker.exists(), "the pickle ran"
    assert not (tmp_path / "x.npz").exists() and not (tmp_path / "r" / "config.json").exists()


# --------------------------------------------------------------------------- temporary files
def test_a_killed_save_leaves_a_temporary_file_that_the_next_save_removes(tmp_path, fault) -> None:
    with fault("atomic", "kill -9 inside a save: the next save of that file cleans up"):
        target, other = tmp_path / "best.pt", tmp_path / "best.pt.bak"
        save_torch(target, {"w": torch.zeros(2)})
        code = (
            "import os, sys\n"
            "from kalmanbc.files import atomic_write\n"
            "writers = [atomic_write(p) for p in sys.argv[1:]]\n"
            "for w in writers:\n"
            "    f = w.__enter__()\n"
            "    f.write(b'half a file')\n"
            "    f.flush()\n"
            "os.kill(os.getpid(), 9)\n"
        )
        child = subprocess.run([sys.executable, "-c", code, str(target), str(other)])
        assert child.returncode == -9
        tmps = sorted(p.name for p in tmp_path.glob(".*.tmp"))
        assert len(tmps) == 2
        assert torch.equal(load_torch(target, "test")["w"], torch.zeros(2))  # old file intact
        save_torch(target, {"w": torch.ones(2)})
        left = sorted(p.name for p in tmp_path.glob(".*.tmp"))
        assert left == [t for t in tmps if t.startswith(".best.pt.bak.")]  # only the other's
        assert torch.equal(load_torch(target, "test")["w"], torch.ones(2))


def test_stale_temporary_rules(tmp_path) -> None:
    target = tmp_path / "a.json"
    live = tmp_path / f".a.json.{os.getpid()}-abcd1234.tmp"  # this process: a live writer
    dead = tmp_path / ".a.json.4194999-abcd1234.tmp"  # above the kernel's largest pid
    old_style_new = tmp_path / ".a.json.k3j2h1g0.tmp"
    old_style_old = tmp_path / ".a.json.z9y8x7w6.tmp"
    foreign = tmp_path / ".a.json.bak.4194999-abcd1234.tmp"
    for p in (live, dead, old_style_new, old_style_old, foreign):
        p.write_text("x")
    os.utime(old_style_old, (1e9, 1e9))
    removed = remove_stale_temporaries(target)
    assert sorted(removed) == sorted([dead, old_style_old])
    assert live.exists() and old_style_new.exists() and foreign.exists()


def test_resuming_a_finished_run_repairs_a_damaged_best_pt(cartpole, tmp_path, run_cli, fault):
    run = _copy_run(cartpole, tmp_path)
    with fault("integrity", "a finished run with a damaged best.pt: train --resume repairs it"):
        flip_byte(run / "best.pt", tensor_data_offset(run / "best.pt"))
        (run / "metrics.jsonl").write_text("")
        o = run_cli("train", "--resume", run, "--quiet")
        assert o.rc == 0 and "rewriting best.pt" in o.err, o.err
        best = load_checkpoint(run)["best"]["model"]
        got = load_policy(run / "best.pt").state_dict()
        assert all(torch.equal(got[k], best[k]) for k in best)
        original = (cartpole["run"] / "metrics.jsonl").read_text()
        assert (run / "metrics.jsonl").read_text() == original
