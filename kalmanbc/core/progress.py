"""Progress of long work: a tqdm bar on a terminal, plain periodic lines elsewhere.

:func:`progress_bar` returns a tqdm bar when stderr is a terminal; under nohup, CI or a scheduler
(stderr redirected to a file or a pipe) it returns a :class:`PlainProgress`, whose lines look like

    kalmanbc: train: 3/12 tasks, elapsed 0:01:05, ETA 0:03:15

A top-level bar (``leave=True``) writes a line when it starts and when it closes; while any bar
is open, one line every :data:`INTERVAL_S` seconds (environment variable
``KALMANBC_PROGRESS_INTERVAL``) shows every open bar, outermost first, joined by ``|`` (a
training shows its epochs and the current epoch's batches). The ETA extrapolates the rate of
this session's updates: ``(total - n) * elapsed / (n - initial)``. ``enabled=False`` (the CLI's
``--quiet``) writes nothing.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from typing import IO, Any

__all__ = [
    "INTERVAL_S",
    "PlainProgress",
    "format_seconds",
    "progress_bar",
]

#: Seconds between plain progress lines (unless KALMANBC_PROGRESS_INTERVAL says otherwise).
INTERVAL_S = 30.0


def _interval() -> float:
    text = os.environ.get("KALMANBC_PROGRESS_INTERVAL")
    if text is None:
        return INTERVAL_S
    try:
        value = float(text)
    except ValueError:
        return INTERVAL_S
    return value if value > 0 else INTERVAL_S


def format_seconds(seconds: float) -> str:
    """``3725.2`` -> ``"1:02:05"`` (hours unbounded)."""
    s = max(0, round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


_PLURALS = {"batch": "batches"}


class _Ticker:
    """The one thread that writes the periodic line while any plain bar is open."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.bars: list[PlainProgress] = []
        self.stop: threading.Event | None = None

    def add(self, bar: PlainProgress) -> None:
        with self.lock:
            self.bars.append(bar)
            if self.stop is None:
                self.stop = threading.Event()
                thread = threading.Thread(
                    target=self._run, args=(self.stop,), name="kalmanbc-progress", daemon=True
                )
                thread.start()

    def remove(self, bar: PlainProgress) -> None:
        with self.lock:
            if bar in self.bars:
                self.bars.remove(bar)
            if not self.bars and self.stop is not None:
                self.stop.set()  # that thread ends; the next bar starts a new one
                self.stop = None

    def _run(self, stop: threading.Event) -> None:
        while not stop.wait(_interval()):
            with self.lock:
                bars = list(self.bars)
            if bars:
                bars[0].write(" | ".join(b.status() for b in bars))


_TICKER = _Ticker()


class PlainProgress:
    """tqdm's ``update``/``set_postfix``/``close`` (and context manager) as plain lines."""

    def __init__(
        self,
        total: int | None,
        desc: str,
        unit: str = "it",
        initial: int = 0,
        leave: bool = True,
        file: IO[str] | None = None,
    ) -> None:
        self.total, self.desc, self.unit, self.leave = total, desc, unit, leave
        self.n = self.initial = int(initial)
        self.postfix = ""
        self.file = file
        self.t0 = time.perf_counter()
        self.closed = False
        if leave:
            self.write(self.status())
        _TICKER.add(self)

    def write(self, line: str) -> None:
        f = self.file if self.file is not None else sys.stderr
        print(f"kalmanbc: {line}", file=f, flush=True)

    def status(self) -> str:
        elapsed = time.perf_counter() - self.t0
        units = _PLURALS.get(self.unit, f"{self.unit}s")
        count = f"{self.n}/{self.total}" if self.total is not None else f"{self.n}"
        text = f"{self.desc}: {count} {units}, elapsed {format_seconds(elapsed)}"
        done = self.n - self.initial
        if self.total is not None and self.n < self.total:
            eta = (self.total - self.n) * elapsed / done if done > 0 else None
            text += f", ETA {'?' if eta is None else format_seconds(eta)}"
        return text + (f" ({self.postfix})" if self.postfix else "")

    def update(self, n: int = 1) -> None:
        self.n += n

    def set_postfix(self, refresh: bool = False, **kwargs: Any) -> None:
        self.postfix = ", ".join(f"{k}={v}" for k, v in kwargs.items())

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        _TICKER.remove(self)
        if self.leave:
            self.write(self.status() + ", done")

    def __enter__(self) -> PlainProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _NoProgress:
    """What ``enabled=False`` returns: the same methods, doing nothing."""

    n = 0

    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, refresh: bool = False, **kwargs: Any) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self) -> _NoProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        pass


def progress_bar(
    total: int | None,
    desc: str,
    unit: str = "it",
    enabled: bool = True,
    initial: int = 0,
    leave: bool = True,
) -> Any:
    """A tqdm bar (stderr a terminal), a :class:`PlainProgress` (stderr not a terminal) or
    nothing (``enabled=False``); all three take ``update(n)``, ``set_postfix(**kw)``,
    ``close()`` and ``with``."""
    if not enabled:
        return _NoProgress()
    isatty = getattr(sys.stderr, "isatty", None)
    if callable(isatty) and isatty():
        from tqdm.auto import tqdm

        return tqdm(total=total, desc=desc, unit=unit, initial=initial, leave=leave)
    return PlainProgress(total, desc, unit=unit, initial=initial, leave=leave)
