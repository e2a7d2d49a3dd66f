"""Atomic writes: all or nothing, ordinary permissions, no temporary files left behind; the
directory lock taken, released and taken again in one process, and the holder it names; the
writability probe's refusals; the loaders' one-line refusals, word for word."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import random
import re
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from kalmanbc._io import (
    _STALE_TMP_AGE_S,
    LOCK_NAME,
    atomic_write,
    atomic_write_json,
    atomic_write_text,
    check_distinct,
    check_input_file,
    check_writable,
    directory_lock,
    file_sha256,
    load_torch,
    payload_sha256,
    read_json,
    remove_stale_temporaries,
    resolved,
    safe_load_error,
    save_png,
    save_torch,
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


def test_json_files_are_sorted_indented_and_take_numpy_values(tmp_path):
    p = tmp_path / "f.json"
    atomic_write_json(p, {"b": np.float32(1.5), "a": np.arange(2), "c": Path("x")})
    assert p.read_text() == '{\n  "a": [\n    0,\n    1\n  ],\n  "b": 1.5,\n  "c": "x"\n}\n'
    with pytest.raises(TypeError, match=r"^object of type set is not JSON serialisable$"):
        atomic_write_json(tmp_path / "g.json", {"a": {1}})  # named by its type


def test_file_sha256_is_the_digest_of_every_byte(tmp_path):
    p = tmp_path / "f.bin"
    data = bytes(range(256)) * (3 << 12) + b"tail"  # 3 MiB and 4 bytes: four chunks
    p.write_bytes(data)
    assert file_sha256(p) == hashlib.sha256(data).hexdigest()


def test_read_json_names_the_file_and_each_fault_word_for_word(tmp_path):
    p = tmp_path / "m.json"
    with pytest.raises(FileNotFoundError, match=r"m\.json: no such run manifest file$"):
        read_json(p, dict, "run manifest")
    for data, fault in [
        (b" \n", "the file is empty"),
        (b"\xff\xfe{}", "not UTF-8 text: a binary file?"),
        (b"[1]", "expected a JSON object, got a JSON array"),
        (b"true", "expected a JSON object or number, got a JSON boolean"),
    ]:
        p.write_bytes(data)
        with pytest.raises(ValueError) as info:
            read_json(p, (dict, int, float) if data == b"true" else dict, "run manifest")
        assert str(info.value) == f"{p}: not a run manifest ({fault})"
    p.write_bytes(b"[1]")
    assert read_json(p, list, "list") == [1]  # one type, not a tuple of them
    p.write_bytes(b"false")
    assert read_json(p, (bool, dict), "flag") is False  # a bool where bool is asked for


def _symlink_loop(tmp_path: Path) -> Path:
    """``a -> b -> a`` in ``tmp_path``; returns ``a``."""
    a, b = tmp_path / "a", tmp_path / "b"
    a.symlink_to(b)
    b.symlink_to(a)
    return a


def test_a_loop_of_symbolic_links_is_named_as_such(tmp_path):
    a = _symlink_loop(tmp_path)
    with pytest.raises(ValueError) as info:
        resolved(a, "dataset")
    assert str(info.value) == f"{a}: a loop of symbolic links, not a dataset"
    assert resolved(tmp_path / "missing", "dataset") == (tmp_path / "missing").resolve()


def test_check_distinct_names_both_paths_and_save_torch_its_reserved_key(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.write_text("")
    b.write_text("")
    check_distinct({"--out": a}, {"the dataset": b})  # two files that both exist, distinct
    with pytest.raises(ValueError) as info:
        check_distinct({"--out": a}, {"the dataset": a})
    assert str(info.value) == (
        f"--out {a} is the dataset ({a}): writing it would destroy what the command reads; "
        "choose another destination"
    )
    with pytest.raises(ValueError) as info:
        check_distinct({"--out": a, "--log": a}, {})
    assert str(info.value) == f"--out {a} and --log {a} are the same file"
    with pytest.raises(ValueError) as info:
        save_torch(tmp_path / "c.pt", {"payload_sha256": "x"})
    assert str(info.value) == "payload: the key 'payload_sha256' is reserved for the digest"


def test_a_temporary_file_is_stale_only_when_its_writer_is_gone(tmp_path, monkeypatch):
    """A writer's temporary file stays while its pid runs (asking sends it no signal) and goes
    once it has ended; a pid of another user (the kernel refuses the probe) counts as alive."""
    p = tmp_path / "f.json"
    child = subprocess.Popen(["sleep", "30"])
    tmp = tmp_path / f".f.json.{child.pid}-abcd1234.tmp"
    tmp.write_text("")
    try:
        assert remove_stale_temporaries(p) == [] and tmp.exists()
        with pytest.raises(subprocess.TimeoutExpired):  # still running: not signalled
            child.wait(timeout=0.2)
    finally:
        child.kill()
        child.wait()
    assert remove_stale_temporaries(p) == [tmp] and not tmp.exists()

    def denied(pid: int, sig: int) -> None:
        raise PermissionError(1, "Operation not permitted")

    tmp.write_text("")
    monkeypatch.setattr(os, "kill", denied)
    assert remove_stale_temporaries(p) == [] and tmp.exists()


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


@pytest.mark.parametrize(
    ("content", "holder"),
    [
        (
            '{"pid": 42, "host": "h", "purpose": "train", "started": "t0"}',
            "pid 42 on h, train since t0",
        ),
        ("[1, 2]", "pid ? on ?, a run since ?"),  # JSON, but not an object
        ("", "pid ? on ?, a run since ?"),
        ('{"pid": 4', "pid ? on ?, a run since ?"),  # cut short while written
    ],
)
def test_a_held_lock_names_its_holder_as_far_as_its_file_says(tmp_path, content, holder):
    d = tmp_path / "run"
    d.mkdir()
    (d / LOCK_NAME).write_text(content)
    fd = os.open(d / LOCK_NAME, os.O_RDWR)  # another open file description: another holder
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        with pytest.raises(ValueError) as info, directory_lock(d, "second"):
            pass
    finally:
        os.close(fd)
    assert str(info.value) == (
        f"{d} is in use by another kalmanbc process ({holder}); wait for it to end or choose "
        "another directory"
    )


def test_check_writable_refuses_each_kind_of_destination_naming_it(tmp_path):
    f = tmp_path / "file.txt"
    f.write_text("")
    assert check_writable(tmp_path / "new" / "out.json", "--out") == tmp_path / "new" / "out.json"
    assert check_writable(tmp_path / "new", "--out", directory=True) == tmp_path / "new"
    assert [q.name for q in tmp_path.iterdir()] == ["file.txt"]  # no probe left, nothing made
    with pytest.raises(ValueError) as info:
        check_writable(tmp_path, "--out")
    assert str(info.value) == f"--out {tmp_path}: expected a file name, it is a directory"
    with pytest.raises(ValueError) as info:
        check_writable(f, "--run", directory=True)
    assert str(info.value) == f"--run {f}: expected a directory, it is a file"
    with pytest.raises(ValueError) as info:
        check_writable(f / "sub" / "out.json", "--out")
    assert str(info.value) == f"--out {f / 'sub' / 'out.json'}: {f} is a file, not a folder"
    # A folder that takes no new file, even for root: the probe is made in it, not elsewhere.
    if Path("/proc/self").is_dir():
        with pytest.raises(ValueError, match=r"^--out /proc/x\.json: cannot write in /proc: \w"):
            check_writable("/proc/x.json", "--out")


def test_safe_load_error_word_for_word():
    """The loaders' refusals: what the file holds, never the advice to load it unsafely, and
    otherwise the error's type and first line."""

    class UnpicklingError(Exception):
        pass

    cases = [
        (
            Exception(
                "Weights only load failed ... Unsupported GLOBAL builtins.print was not an "
                "allowed global by default"
            ),
            "refused: it holds a pickled Python object (builtins.print), not only tensors and "
            "plain data; loading it could run code, and kalmanbc files never hold one",
        ),
        *(
            (
                exc,
                "refused: it holds pickled data other than tensors and plain values, which "
                "kalmanbc files never hold",
            )
            for exc in (
                RuntimeError("Weights only load failed"),
                RuntimeError("pass weights_only=False to load it"),
                UnpicklingError("invalid load key, 'x'."),
            )
        ),
        (
            ValueError("Object arrays cannot be loaded when allow_pickle=False"),
            "refused: it holds pickled Python objects (object arrays), which kalmanbc files "
            "never hold; loading them could run code",
        ),
        (EOFError("Ran out of input\nmore detail"), "EOFError: Ran out of input"),
        (OSError(""), "OSError"),
        (ValueError("  \n "), "ValueError"),
    ]
    for exc, text in cases:
        assert safe_load_error(exc) == text, exc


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


def test_the_payload_digest_is_fixed_by_its_format_and_tells_lists_from_tuples():
    """A file saved by an earlier version must still verify, so the digest of a payload with
    every kind of entry is a fixed value; a list and a tuple of the same items differ."""
    payload = {"t": torch.arange(3, dtype=torch.float32).reshape(1, 3), "l": [1, 2.5, "s"],
               "u": (None, True), "d": torch.float64, "dev": torch.device("cpu")}  # fmt: skip
    assert payload_sha256(payload) == (
        "2ed0685157003136c52fc0c41202ae21fc77f6442c2807c9bd1e537c9ee55ddf"
    )
    assert payload_sha256([1, 2]) != payload_sha256((1, 2))
    assert payload_sha256(torch.float32) != payload_sha256(torch.float64)
    with pytest.raises(TypeError) as info:
        payload_sha256({"s": {1, 2}})
    assert str(info.value) == "cannot digest an object of type set in a torch file"


def test_load_torch_names_each_fault_word_for_word(tmp_path):
    missing = tmp_path / "none.pt"
    with pytest.raises(FileNotFoundError) as info:
        load_torch(missing, "checkpoint")
    assert str(info.value) == f"{missing}: no such checkpoint file"
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ValueError) as info:
        load_torch(junk, "checkpoint")
    assert str(info.value) == (
        f"{junk}: not a readable checkpoint file (truncated, damaged or not a torch file: "
        "BadZipFile: File is not a zip file)"
    )
    listed = tmp_path / "list.pt"
    torch.save([1, 2], listed)
    with pytest.raises(ValueError) as info:
        load_torch(listed, "checkpoint")
    assert str(info.value) == f"{listed}: not a checkpoint file (it holds a list)"
    unsafe = tmp_path / "unsafe.pt"
    torch.save({"p": Path("x")}, unsafe)  # a pickled class: refused, never imported
    with pytest.raises(ValueError) as info:
        load_torch(unsafe, "checkpoint")
    assert str(info.value).startswith(f"{unsafe}: not a readable checkpoint file: ")
    assert str(info.value).endswith(safe_load_error(_load_error(unsafe)))
    odd = tmp_path / "set.pt"  # loadable, but nothing save_torch writes
    torch.save({"s": {1, 2}, "payload_sha256": "0" * 64}, odd)
    with pytest.raises(ValueError) as info:
        load_torch(odd, "checkpoint")
    assert str(info.value) == (
        f"{odd}: not a checkpoint file (cannot digest an object of type set in a torch file)"
    )
    stale = tmp_path / "stale.pt"
    torch.save({"w": torch.zeros(2), "payload_sha256": "abcdef0123456789" * 4}, stale)
    actual = payload_sha256({"w": torch.zeros(2)})
    with pytest.raises(ValueError) as info:
        load_torch(stale, "checkpoint")
    assert str(info.value) == (
        f"{stale}: damaged checkpoint file (the payload's sha256 {actual[:12]}... differs from "
        "the stored abcdef012345...)"
    )


def _load_error(path: Path) -> BaseException:
    try:
        torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        return exc
    raise AssertionError(f"{path} loaded")


def test_check_input_file_names_a_loop_and_a_file_that_is_not_regular(tmp_path):
    a = _symlink_loop(tmp_path)
    with pytest.raises(ValueError) as info:
        check_input_file(a, "dataset")
    assert str(info.value) == f"{a}: a loop of symbolic links, not a dataset file"
    with pytest.raises(ValueError) as info:
        check_input_file(tmp_path, "dataset")
    assert str(info.value) == f"{tmp_path}: expected a dataset file, it is a directory"
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(ValueError) as info:
        check_input_file(fifo, "dataset")
    assert str(info.value) == f"{fifo}: expected a dataset file, it is not a regular file"


def test_only_this_files_stale_temporaries_are_removed(tmp_path, monkeypatch):
    """Another file's temporary and a non-temporary that looks like one stay; a name that fits
    no pattern does not stop the scan; a pid-less temporary goes only once it is older than the
    limit; one removed meanwhile by another process does not stop the others' removal."""
    dead = _dead_pid()
    p = tmp_path / "f.json"
    keep = [tmp_path / f".g.json.{dead}-abcd1234.tmp", tmp_path / f".f.json.{dead}-abcd1234.bak"]
    odd = [tmp_path / f".f.json.odd{i:02d}.tmp" for i in range(12)]
    first = tmp_path / f".f.json.{dead}-aaaa1111.tmp"
    last = tmp_path / f".f.json.{dead}-zzzz9999.tmp"
    for f in [first, *keep, *odd, last]:
        f.write_text("")
    assert sorted(remove_stale_temporaries(p)) == sorted([first, last])
    assert all(f.exists() for f in keep + odd)

    now = 2_000_000_000
    limit = int(_STALE_TMP_AGE_S)
    aged = tmp_path / ".f.json.abcd1234.tmp"
    aged.write_text("")
    monkeypatch.setattr(time, "time", lambda: float(now))
    os.utime(aged, ns=((now - limit) * 10**9,) * 2)
    assert remove_stale_temporaries(p) == [] and aged.exists()  # exactly at the limit: kept
    os.utime(aged, ns=((now - limit - 1) * 10**9,) * 2)
    assert remove_stale_temporaries(p) == [aged]

    stale = [tmp_path / f".f.json.{dead}-bbbb{i:04d}.tmp" for i in range(2)]
    for f in stale:
        f.write_text("")
    real_unlink, calls = os.unlink, []

    def unlink_gone_first(path, *args, **kwargs):
        calls.append(path)
        if len(calls) == 1:  # another process removed the first one meanwhile
            real_unlink(path)
            raise FileNotFoundError(2, "No such file or directory", path)
        return real_unlink(path, *args, **kwargs)

    monkeypatch.setattr(os, "unlink", unlink_gone_first)
    assert len(remove_stale_temporaries(p)) == 1 and not any(f.exists() for f in stale)


def _dead_pid() -> int:
    child = subprocess.Popen(["true"])
    child.wait()
    return child.pid


def test_save_png_writes_the_figure_at_its_dpi_in_place_of_the_old_file(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = tmp_path / "f.png"
    path.write_text("old")
    fig = plt.figure(figsize=(2, 1))
    sizes = []
    try:
        for dpi in (50, None):  # None: the default, 100
            save_png(fig, path, **({} if dpi is None else {"dpi": dpi}))
            data = path.read_bytes()
            assert data[:8] == b"\x89PNG\r\n\x1a\n"
            sizes.append((int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")))
    finally:
        plt.close(fig)
    assert sizes == [(100, 50), (200, 100)]  # 2 x 1 inches at 50 and 100 dots per inch
    assert [p.name for p in tmp_path.iterdir()] == ["f.png"]  # no temporary file left


def test_the_writability_probe_is_a_hidden_temporary_named_for_kalmanbc(tmp_path, monkeypatch):
    """Were the process to die between creating and removing it, the probe left behind would be
    a hidden ``.kalmanbc-probe-*.tmp``, recognisable as ours."""
    seen, real_close = [], os.close

    def close_and_look(fd: int) -> None:
        seen.extend(os.listdir(tmp_path))
        real_close(fd)

    monkeypatch.setattr(os, "close", close_and_look)
    check_writable(tmp_path / "out.json", "--out")
    monkeypatch.undo()
    assert len(seen) == 1 and re.fullmatch(r"\.kalmanbc-probe-[A-Za-z0-9_]+\.tmp", seen[0])
    assert os.listdir(tmp_path) == []


def test_resolved_passes_up_an_error_that_is_not_a_loop(tmp_path, monkeypatch):
    """A relative path under a removed working directory is no loop: its error passes up."""
    gone = tmp_path / "gone"
    gone.mkdir()
    monkeypatch.chdir(gone)
    gone.rmdir()
    with pytest.raises(FileNotFoundError):
        resolved("data.npz", "dataset")
