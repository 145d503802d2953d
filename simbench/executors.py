"""Executors: run one function over many independent tasks, locally or on a Ray cluster.

Dataset generation (one task per shard) and closed-loop rollouts (one task per episode) are
embarrassingly parallel. Both hand their tasks to an `Executor` from the `EXECUTORS`
registry, so the two ways of running differ only in how a task reaches a worker:

- ``local``: one worker runs the tasks inline, in this process; more run them in a pool of
  spawned processes, each watching its parent so that a killed run leaves no orphan.
- ``ray``: Ray tasks of one CPU each, at most `workers` in flight, on the cluster at
  ``--ray-address`` / ``$RAY_ADDRESS`` or else on a local Ray instance of `workers` CPUs
  started for the run (an already initialised Ray is used as it is). Ray is an optional extra,
  imported only here and only when chosen.

Whatever the executor, every task runs through `_call`: the initializer once per process, one
BLAS/torch thread (worker processes also get ``*_NUM_THREADS=1`` in their environment before
they import anything), then ``fn(item)``. Tasks take their randomness from their item (seeds
derived from the task index), so results do not depend on the executor or on `workers`.
Results come back in submission order (`Executor.map_ordered`) or as each task finishes, with
its index (`Executor.as_completed`). A `SimbenchError` raised in a task reaches the caller
as itself; a worker that dies, or a cluster that cannot be reached, is an `ExecutorError`.
The warnings a task in another process raises come back with its result and are raised again
here, where Python's filters show each message once: a run prints a warning once, not once
per worker process (each call of a process pool starts new ones).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import multiprocessing
import os
import socket
import sys
import threading
import time
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from typing import Any, TypeVar

from simbench.config import check_range
from simbench.errors import ConfigError, MissingDependencyError, SimbenchError
from simbench.registry import Registry

T = TypeVar("T")
R = TypeVar("R")

THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
RAY_INSTALL_HINT = "install the extra: pip install -e '.[ray]'"


class ExecutorError(SimbenchError):
    """A worker process or Ray worker died, or the Ray cluster cannot be reached."""


class Executor(ABC):
    """Runs ``fn(item)`` for every item of a sequence on `workers` workers.

    fn, initializer: module-level functions (they travel to the workers by name); items,
        initargs and results picklable, initargs also hashable. initializer(*initargs) runs
        once in every process that runs tasks, before its first task (e.g. importing plugin
        modules).
    address: a Ray cluster address; only the ``ray`` executor takes one.
    """

    def __init__(
        self,
        workers: int,
        *,
        initializer: Callable[..., None] | None = None,
        initargs: tuple[Any, ...] = (),
        address: str | None = None,
    ) -> None:
        check_range("workers", workers, 1, 1024)
        self.workers = workers
        self.initializer = initializer
        self.initargs = tuple(initargs)
        self.address = address

    @abstractmethod
    def as_completed(self, fn: Callable[[T], R], items: Sequence[T]) -> Iterator[tuple[int, R]]:
        """(index in `items`, result) of every task, each as soon as it is done. Stopping the
        iteration (or an error) cancels the tasks still pending."""

    def map_ordered(self, fn: Callable[[T], R], items: Sequence[T]) -> Iterator[R]:
        """The result of every task, in the order of `items`."""
        ready: dict[int, R] = {}
        upto = 0
        for i, result in self.as_completed(fn, items):
            ready[i] = result
            while upto in ready:
                yield ready.pop(upto)
                upto += 1


EXECUTORS: Registry[type[Executor]] = Registry("executor")


def make_executor(
    name: str,
    workers: int,
    *,
    initializer: Callable[..., None] | None = None,
    initargs: tuple[Any, ...] = (),
    address: str | None = None,
) -> Executor:
    """The executor registered as `name` ("local" or "ray"). Raises `RegistryError` for an
    unknown name, `MissingDependencyError` for ``ray`` without Ray installed, and
    `ConfigError` for an address given to the local executor."""
    return EXECUTORS.get(name)(workers, initializer=initializer, initargs=initargs, address=address)


def add_executor_args(parser: argparse.ArgumentParser) -> None:
    """``--executor`` and ``--ray-address``, for the commands that run tasks."""
    parser.add_argument(
        "--executor",
        choices=EXECUTORS.names(),
        default="local",
        help="local: inline or a process pool; ray: Ray tasks, results identical "
        "(default %(default)s)",
    )
    parser.add_argument(
        "--ray-address",
        metavar="ADDRESS",
        help="Ray cluster to connect to: auto (started by `ray start` on this machine) or "
        "HEAD_IP:6379 (default $RAY_ADDRESS, else a local Ray instance of --workers CPUs)",
    )


# --- what runs in a worker ------------------------------------------------------------------
_INITIALIZED: set[tuple[Any, ...]] = set()  # (initializer, initargs) already run here


def _call(
    fn: Callable[[T], R],
    item: T,
    initializer: Callable[..., None] | None,
    initargs: tuple[Any, ...],
) -> R:
    """One task, in whatever process runs it."""
    if initializer is not None and (initializer, initargs) not in _INITIALIZED:
        initializer(*initargs)
        _INITIALIZED.add((initializer, initargs))
    torch = sys.modules.get("torch")
    if torch is not None:  # the env vars cover a torch imported later
        torch.set_num_threads(1)
    return fn(item)


# (category as "module:qualname", message) of the warnings a task raised.
WarningRecord = tuple[str, str]


def _call_reporting(
    fn: Callable[[T], R],
    item: T,
    initializer: Callable[..., None] | None,
    initargs: tuple[Any, ...],
) -> tuple[R, tuple[WarningRecord, ...]]:
    """`_call` in a worker process: its result, and the distinct warnings it raised (by
    category name: a category need not unpickle in the parent), for `_raise_again`."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = _call(fn, item, initializer, initargs)
    found = ((f"{w.category.__module__}:{w.category.__qualname__}", str(w.message)) for w in caught)
    return result, tuple(dict.fromkeys(found))


def _raise_again(outcome: tuple[R, tuple[WarningRecord, ...]]) -> R:
    """The result of a `_call_reporting` task, after raising its warnings in this process
    (where the filters' registry shows a message once)."""
    result, records = outcome
    for category_name, message in records:
        warnings.warn(message, _category(category_name), stacklevel=1)
    return result


def _category(name: str) -> type[Warning]:
    module, _, qualname = name.partition(":")
    try:
        found: Any = importlib.import_module(module)
        for part in qualname.split("."):
            found = getattr(found, part)
    except (ImportError, AttributeError):
        return UserWarning
    return found if isinstance(found, type) and issubclass(found, Warning) else UserWarning


def _watch_parent(parent_pid: int) -> None:
    """Pool initializer: exit when the parent is gone (it would otherwise wait forever)."""

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


@contextmanager
def _thread_env() -> Iterator[None]:
    """`THREAD_ENV` in this process's environment, which spawned workers inherit."""
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update(THREAD_ENV)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# --- executors ------------------------------------------------------------------------------
@EXECUTORS.register("local")
class LocalExecutor(Executor):
    """Inline for one worker, else a pool of spawned processes (one task at a time each)."""

    def __init__(self, workers: int, **kwargs: Any) -> None:
        super().__init__(workers, **kwargs)
        if self.address is not None:
            raise ConfigError("--ray-address needs --executor ray")

    def as_completed(self, fn: Callable[[T], R], items: Sequence[T]) -> Iterator[tuple[int, R]]:
        if not items:
            return
        if self.workers == 1:
            yield from self._inline(fn, items)
            return
        with _thread_env():
            pool = ProcessPoolExecutor(
                max_workers=min(self.workers, len(items)),
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_watch_parent,
                initargs=(os.getpid(),),
            )
            try:
                index = {
                    pool.submit(_call_reporting, fn, item, self.initializer, self.initargs): i
                    for i, item in enumerate(items)
                }
                pending = set(index)
                while pending:
                    finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                    # The successes of a batch first, so the caller keeps them before an error.
                    for future in sorted(finished, key=lambda f: f.exception() is not None):
                        yield index[future], _raise_again(future.result())
            except BrokenProcessPool as exc:
                raise ExecutorError(f"a worker process died ({exc})") from None
            finally:
                pool.shutdown(wait=True, cancel_futures=True)

    def _inline(self, fn: Callable[[T], R], items: Sequence[T]) -> Iterator[tuple[int, R]]:
        torch = sys.modules.get("torch")
        threads = torch.get_num_threads() if torch is not None else None
        try:
            for i, item in enumerate(items):
                yield i, _call(fn, item, self.initializer, self.initargs)
        finally:
            if torch is not None:
                torch.set_num_threads(threads)


@EXECUTORS.register("ray")
class RayExecutor(Executor):
    """Ray tasks of one CPU each, at most `workers` in flight."""

    def __init__(self, workers: int, **kwargs: Any) -> None:
        super().__init__(workers, **kwargs)
        try:
            import ray
        except ImportError:
            raise MissingDependencyError(f"--executor ray needs Ray; {RAY_INSTALL_HINT}") from None
        self._ray = ray
        self.address = self.address or os.environ.get("RAY_ADDRESS") or None
        if self.address is not None and not ray.is_initialized():
            _check_reachable(self.address)  # here: before the caller touches any file

    def as_completed(self, fn: Callable[[T], R], items: Sequence[T]) -> Iterator[tuple[int, R]]:
        if not items:
            return
        ray = self._ray
        started = self._connect(len(items))
        task = ray.remote(_call_reporting).options(
            num_cpus=1, runtime_env={"env_vars": dict(THREAD_ENV)}
        )
        in_flight: dict[Any, int] = {}
        submitted = 0
        try:
            while in_flight or submitted < len(items):
                while submitted < len(items) and len(in_flight) < self.workers:
                    ref = task.remote(fn, items[submitted], self.initializer, self.initargs)
                    in_flight[ref] = submitted
                    submitted += 1
                (ref,), _ = ray.wait(list(in_flight), num_returns=1)
                yield in_flight.pop(ref), _raise_again(self._get(ref))
        finally:
            for ref in in_flight:
                ray.cancel(ref)
            if started:
                ray.shutdown()

    def _connect(self, tasks: int) -> bool:
        """Connect to the cluster, or start a local one; True if this call started Ray."""
        ray = self._ray
        if ray.is_initialized():
            return False
        address = self.address
        try:
            if address is None:
                ray.init(
                    address="local",
                    num_cpus=min(self.workers, tasks),
                    include_dashboard=False,
                    logging_level=logging.WARNING,
                )
            else:
                ray.init(address=address, logging_level=logging.WARNING)
        except (ConnectionError, TimeoutError, ValueError, RuntimeError) as exc:
            where = f"the Ray cluster at {address}" if address else "a local Ray instance"
            raise ExecutorError(f"cannot start or reach {where}: {_first_line(exc)}") from None
        return True

    def _get(self, ref: Any) -> Any:
        ray = self._ray
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as exc:
            if isinstance(exc.cause, SimbenchError):  # the user's mistake, as one line
                raise exc.cause from None
            raise  # an internal error: keep the remote traceback
        except ray.exceptions.RayError as exc:  # the worker or its node died, an object lost
            raise ExecutorError(f"a Ray worker failed ({_first_line(exc)})") from None


def _check_reachable(address: str) -> None:
    """Fail fast on a ``[ray://]host:port`` nobody listens on (Ray itself retries for
    minutes); ``auto`` and other forms are left to Ray."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout=5.0).close()
    except OSError as exc:
        raise ExecutorError(
            f"cannot reach the Ray cluster at {address} ({exc.strerror or exc}); "
            "check --ray-address / $RAY_ADDRESS"
        ) from None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


__all__ = [
    "EXECUTORS",
    "THREAD_ENV",
    "Executor",
    "ExecutorError",
    "LocalExecutor",
    "RayExecutor",
    "add_executor_args",
    "make_executor",
]
