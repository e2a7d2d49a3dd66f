"""Independent tasks in parallel: a process pool on this machine, or a Ray cluster.

:func:`run_tasks` runs ``fn(spec)`` for every spec and yields ``(spec, result, error)`` as each
task ends, whatever the backend, so a caller records each result at once and a failed task
leaves the others running (``error`` is the exception, ``result`` then ``None``):

``process``
    ``workers`` spawned processes (``concurrent.futures``), each with one torch thread; with
    ``workers=1`` the tasks run one after the other in this process.
``ray``
    Ray tasks of one CPU each, at most ``workers`` in flight. Ray is the optional extra
    ``kalmanbc[ray]``. Without ``address`` (and without ``RAY_ADDRESS`` in the environment) a
    local Ray instance with ``workers`` CPUs starts and stops with the call; ``address``
    (``"auto"`` for the cluster ``ray start --head`` started on this machine, or
    ``"ray://host:10001"``) connects to a running cluster, whose nodes need kalmanbc installed
    and the task's files (datasets, output folders) at the same paths. A Ray session the caller
    has already started (``ray.init``) is used as it is.

``fn`` must be a module-level function of plain data (it pickles by reference to the workers).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any

from kalmanbc.core.checks import check_choice, check_positive_int
from kalmanbc.core.workers import init_worker

__all__ = [
    "BACKENDS",
    "MissingExtraError",
    "Outcome",
    "Spec",
    "check_backend",
    "import_ray",
    "ray_session",
    "run_tasks",
]

BACKENDS = ("process", "ray")

Spec = Mapping[str, Any]
Outcome = tuple[Spec, Any, BaseException | None]


class MissingExtraError(ImportError):
    """An optional dependency (a setup.cfg extra) is not installed."""


def import_ray() -> Any:
    """``ray``, or a :class:`MissingExtraError` that says how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise MissingExtraError(
            "--backend ray needs Ray, the optional extra 'ray': pip install 'kalmanbc[ray]' "
            f"(ray>=2.9); it is not installed ({exc})"
        ) from None
    return ray


def check_backend(backend: str, workers: int, address: str | None = None) -> None:
    """ValueError for a bad backend, worker count or address; MissingExtraError without Ray."""
    check_choice("backend", backend, BACKENDS)
    check_positive_int("workers", workers)
    if address is not None and backend != "ray":
        raise ValueError(f"address: only for backend 'ray', got backend {backend!r}")
    if backend == "ray":
        import_ray()


@contextlib.contextmanager
def ray_session(address: str | None = None, num_cpus: int | None = None) -> Iterator[Any]:
    """The caller's Ray session if one is open, else one started (local, ``num_cpus`` CPUs) or
    joined (``address`` or ``RAY_ADDRESS``) for the block and shut down after it."""
    ray = import_ray()
    if ray.is_initialized():
        yield ray
        return
    remote = address is not None or bool(os.environ.get("RAY_ADDRESS"))
    import logging

    ray.init(
        address=address,
        num_cpus=None if remote else num_cpus,
        include_dashboard=False,
        logging_level=logging.WARNING,
    )
    try:
        yield ray
    finally:
        ray.shutdown()


def _ray_call(fn: Callable[[Spec], Any], spec: Spec) -> Any:
    init_worker()
    return fn(spec)


def _call(fn: Callable[[Any], Any], arg: Any) -> tuple[Any, BaseException | None]:
    """``(fn(arg), None)``, or ``(None, error)``: the caller records it, the other tasks go on."""
    try:
        return fn(arg), None
    except Exception as exc:
        return None, _cause(exc)


def _cause(exc: BaseException) -> BaseException:
    """The task's own exception inside Ray's wrapper (RayTaskError.cause)."""
    cause = getattr(exc, "cause", None)
    return cause if isinstance(cause, BaseException) else exc


def run_tasks(
    fn: Callable[[Spec], Any],
    specs: Sequence[Spec],
    workers: int = 1,
    backend: str = "process",
    address: str | None = None,
) -> Iterator[Outcome]:
    """Run ``fn`` on every spec (module docstring); yield ``(spec, result, error)`` as each
    task ends. Specs run in the order given when workers are free (put the longest first)."""
    check_backend(backend, workers, address)
    if not specs:
        return
    if backend == "process" and workers == 1:
        init_worker()
        for spec in specs:
            yield spec, *_call(fn, spec)
    elif backend == "process":
        # spawn, not fork: a forked child of a process that already runs torch threads can hang.
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(
            min(workers, len(specs)), mp_context=ctx, initializer=init_worker
        ) as pool:
            futures = {pool.submit(fn, s): s for s in specs}
            pending = set(futures)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    exc = fut.exception()
                    yield futures[fut], None if exc else fut.result(), exc
    else:
        with ray_session(address, num_cpus=workers) as ray:
            remote = ray.remote(num_cpus=1, max_retries=0)(_ray_call)
            queue = list(specs)
            running: dict[Any, Spec] = {}
            while queue or running:
                while queue and len(running) < workers:
                    spec = queue.pop(0)
                    running[remote.remote(fn, spec)] = spec
                ready, _ = ray.wait(list(running), num_returns=1)
                for ref in ready:
                    yield running.pop(ref), *_call(ray.get, ref)
