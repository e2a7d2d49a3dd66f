"""Helpers of the fault suite: running kalmanbc, judging its error output, damaging files."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

# What an error message must never say: a traceback, or the loaders' advice to load unsafely.
FORBIDDEN = ("Traceback", "weights_only=False", "`weights_only` set to `False`", "allow_pickle")


@dataclass
class Outcome:
    rc: int
    out: str
    err: str


def env_one_thread(**extra: str) -> dict[str, str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", **extra}
    env.pop("KALMANBC_DEBUG", None)
    return env


def kalmanbc(*args: str, timeout: float = 120, prefix: tuple[str, ...] = (), **kw) -> Outcome:
    """``kalmanbc ARGS`` in a fresh process (``python -m kalmanbc``)."""
    p = subprocess.run(
        [*prefix, sys.executable, "-m", "kalmanbc", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=kw.pop("env", env_one_thread()),
        **kw,
    )
    return Outcome(p.returncode, p.stdout, p.stderr)


def assert_one_line_error(o: Outcome, *names: object) -> str:
    """A non-zero exit, one line on stderr that names each of ``names``, nothing unsafe."""
    assert o.rc != 0, f"exit 0; stdout {o.out[-300:]!r}"
    for bad in FORBIDDEN:
        assert bad not in o.err and bad not in o.out, o.err
    lines = [line for line in o.err.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}: {o.err[-800:]}"
    for n in names:
        assert str(n) in lines[0], f"{n} not named in: {lines[0]}"
    return lines[0]


def flip_byte(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def tensor_data_offset(path: Path) -> int:
    """The offset of the middle of the largest stored tensor in a torch zip file."""
    import zipfile

    with zipfile.ZipFile(path) as z:
        info = max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    # The data follow the local header, whose extra field can differ from the central
    # directory's: read its lengths there.
    with open(path, "rb") as f:
        f.seek(info.header_offset + 26)
        n_name, n_extra = int.from_bytes(f.read(2), "little"), int.from_bytes(f.read(2), "little")
    header_len = 30 + n_name + n_extra
    return info.header_offset + header_len + info.file_size // 2


def wait_for(predicate, child: subprocess.Popen, what: str, timeout: float = 90.0) -> None:
    """Poll ``predicate`` every 2 ms until it holds; fail if ``child`` ends first."""
    import time

    deadline = time.monotonic() + timeout
    while not predicate():
        assert child.poll() is None, f"the process ended before {what}"
        assert time.monotonic() < deadline, f"no {what} within {timeout} s"
        time.sleep(0.002)


def kill9(child: subprocess.Popen) -> None:
    import signal

    os.kill(child.pid, signal.SIGKILL)
    child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL


def _default_sigint() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


def popen_kalmanbc(*args: object) -> subprocess.Popen:
    """``python -m kalmanbc ARGS`` with SIGINT at its default disposition: a shell runs a
    background job (``.ci/run &``, nohup) with SIGINT ignored, the child would inherit that,
    and Python then installs no KeyboardInterrupt handler, so a Ctrl-C test would see the
    command run to its end."""
    return subprocess.Popen(
        [sys.executable, "-m", "kalmanbc", *map(str, args)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=env_one_thread(),
        preexec_fn=_default_sigint,
    )


def same_weights(a: dict, b: dict) -> bool:
    import torch

    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# A process that holds the lock of the directory argv[1] until it is killed.
HOLD_LOCK = (
    "import sys, time\n"
    "from kalmanbc.files import directory_lock\n"
    "with directory_lock(sys.argv[1], 'a test'):\n"
    "    print('locked', flush=True)\n"
    "    time.sleep(120)\n"
)
