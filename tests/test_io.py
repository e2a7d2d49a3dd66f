"""Atomic writes: all or nothing, ordinary permissions, no temporary files left behind; the
directory lock taken, released and taken again in one process."""

from __future__ import annotations

import fcntl
import json
import os
import random

import numpy as np
import pytest
import torch

from kalmanbc._io import (
    LOCK_NAME,
    atomic_write,
    atomic_write_json,
    atomic_write_text,
    directory_lock,
    seed_everything,
)


def test_atomic_write_replaces_whole_file_with_umask_permissions(tmp_path):
    p = tmp_path / "a" / "f.txt"
    atomic_write_text(p, "one")
    atomic_write_text(p, "two")
    assert p.read_text() == "two"
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(p).st_mode & 0o777 == 0o666 & ~umask
    assert [q.name for q in p.parent.iterdir()] == ["f.txt"]


def test_interrupted_write_keeps_the_old_file(tmp_path):
    p = tmp_path / "f.json"
    atomic_write_json(p, {"a": 1})
    with pytest.raises(RuntimeError), atomic_write(p, "w") as f:
        f.write('{"a": 2, "trunc')
        raise RuntimeError("killed mid-write")
    assert p.read_text().strip().startswith('{\n  "a": 1')
    assert [q.name for q in tmp_path.iterdir()] == ["f.json"]


def test_bad_mode_is_refused(tmp_path):
    with (
        pytest.raises(ValueError, match="mode must be 'wb' or 'w', got 'a'"),
        atomic_write(tmp_path / "x", "a"),
    ):
        pass


def _locked_by_someone(path) -> bool:
    """Whether another open file description holds the flock of ``path`` (flocks of two
    descriptions conflict even within one process)."""
    fd = os.open(path, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


def test_a_released_directory_lock_is_taken_again_for_real(tmp_path):
    """After its ``with`` block a lock is released in the process too: the next lock of that
    directory takes the flock again and records its own purpose (not a silent re-entrant hold
    of the first); a nested lock is re-entrant and leaves the outer one held."""
    d = tmp_path / "run"
    for purpose in ("first", "second"):
        with directory_lock(d, purpose) as path:
            assert path == d / LOCK_NAME and _locked_by_someone(path)
            assert json.loads(path.read_text())["purpose"] == purpose
            with directory_lock(d, "nested"):
                assert json.loads(path.read_text())["purpose"] == purpose
            assert _locked_by_someone(path)
        assert not path.exists() and not d.exists()  # the lock and the folder it made are gone


def test_seed_everything_seeds_python_numpy_and_torch():
    """The three global generators draw what generators seeded alone with the seed draw; numpy's
    takes the seed modulo 2**32 (its range). A negative or non-int seed is refused."""
    for seed in (3, 2**32 + 3):
        seed_everything(seed)
        assert random.random() == random.Random(seed).random()
        assert np.random.random() == np.random.RandomState(3).random()
        g = torch.Generator().manual_seed(seed)
        assert torch.rand(1).item() == torch.rand(1, generator=g).item()
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match=rf"^seed must be a non-negative int, got {bad}$"):
            seed_everything(bad)
