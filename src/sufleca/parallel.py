"""One way to run independent per-item tasks: in this process, in local worker processes, or on Ray.

``run_tasks(task, items, init, init_args, workers, ray)`` calls ``init(*init_args)`` once per worker
(load the model, open a GL context) and then ``task(item)`` for every item, yielding
``(item, result, error)`` as tasks finish (in completion order; callers that need an order sort).
A ``SuflecaError`` raised by a task is caught in the worker and comes back as ``error`` (its
one-line message) so that one bad item does not stop the others; anything else propagates.

- ``workers == 1`` and no Ray: in this process, in item order.
- ``workers > 1``: ``workers`` spawned processes (``concurrent.futures.ProcessPoolExecutor``).
- ``ray`` given (``""`` = start a local Ray instance, else a cluster address such as
  ``ray://head:10001`` or ``auto``): ``workers`` Ray actors, each running ``init`` once; tasks are
  handed to whichever actor is free (``ray.util.ActorPool``). Ray is an optional dependency
  (``pip install sufleca[cluster]``); without it the error says so in one line.

Workers die with their parent: each local worker watches the process that started it and exits at
once when it is gone (killed, even by SIGKILL), and a parent that stops early (an error, Ctrl-C,
SIGTERM) terminates the workers it started before it returns. Ray actors are owned by the driver
and end with it (Ray's own fate sharing).

``task`` and ``init`` must be module-level functions (they are pickled by reference) and items and
results must pickle. The results never depend on which of the three ran them.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import multiprocessing
import os
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

from .errors import InputError, SuflecaError


def add_ray_argument(p: argparse.ArgumentParser) -> None:
    """The ``--ray [ADDRESS]`` option of the commands that run per-item tasks (no address: a local
    Ray instance; the value reaches ``run_tasks(ray=...)``, ``None`` when the option is absent)."""
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run the tasks on Ray: a cluster address (e.g. ray://head:10001 or auto), or none "
                        "for a local instance with --workers CPUs (needs pip install 'sufleca[cluster]')")


def one_thread_per_worker() -> None:
    """For a worker among several on one machine: one torch thread and one llvmpipe (software GL)
    rasteriser thread, or the workers fight over the cores. Call before the model and the renderer
    are made."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    os.environ["LP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)


PARENT_POLL_S = 0.5  # how often a worker checks that its parent still runs


def watch_parent(interval_s: float = PARENT_POLL_S) -> None:
    """In a worker process: a daemon thread that ends the process (``os._exit``) as soon as the
    process that started it is gone (its parent id changes when the parent dies, however it dies).
    Call once, first thing in a worker's initializer."""
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(interval_s)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="sufleca-watch-parent", daemon=True).start()


def _init_local_worker(init: Callable[..., None] | None, init_args: Sequence[Any]) -> None:
    watch_parent()
    if init is not None:
        init(*init_args)


def stop_processes(processes: Iterable[multiprocessing.process.BaseProcess], grace_s: float = 2.0) -> None:
    """Terminate (SIGTERM), then after ``grace_s`` kill (SIGKILL), the given child processes."""
    procs = [p for p in processes if p.is_alive()]
    for p in procs:
        p.terminate()
    deadline = time.monotonic() + grace_s
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(1.0)


def _guarded(task: Callable[[Any], Any], item: Any) -> tuple[Any, str | None]:
    try:
        return task(item), None
    except SuflecaError as exc:
        return None, str(exc)


def _call_guarded(task: Callable[[Any], Any], item: Any) -> tuple[Any, Any, str | None]:
    res, err = _guarded(task, item)
    return item, res, err


def ray_module() -> Any:
    """The ``ray`` module, or ``InputError`` in one line when it is not installed."""
    try:
        import ray
    except ImportError:
        raise InputError("--ray: Ray is not installed (pip install 'sufleca[cluster]' or pip install ray)") from None
    return ray


def start_ray(address: str, workers: int) -> Any:
    """Connect to the Ray cluster at ``address`` or, for ``""``, start a local instance with
    ``workers`` CPUs (no dashboard); reuses a connection already made. Returns the ``ray`` module."""
    ray = ray_module()
    if ray.is_initialized():
        return ray
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                              "configure_logging": False}
    try:
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=workers, **kwargs)
    except Exception as exc:  # noqa: BLE001 (Ray raises ConnectionError, RuntimeError, ValueError, ...)
        where = f"the Ray cluster at {address!r}" if address else "a local Ray instance"
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"--ray: cannot start {where}: {msg}") from None
    return ray


class _RayWorker:
    """The body of one Ray actor: ``init`` once at creation, then tasks."""

    def __init__(self, init: Callable[..., None] | None, init_args: Sequence[Any]) -> None:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        if init is not None:
            init(*init_args)

    def run(self, task: Callable[[Any], Any], item: Any) -> tuple[Any, Any, str | None]:
        return _call_guarded(task, item)


def run_tasks(task: Callable[[Any], Any], items: Iterable[Any], init: Callable[..., None] | None = None,
              init_args: Sequence[Any] = (), workers: int = 1,
              ray: str | None = None) -> Iterator[tuple[Any, Any, str | None]]:
    """Run ``task`` on every item (see the module docstring); yields ``(item, result, error)``."""
    if workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    items = list(items)
    if ray is not None:
        yield from _run_ray(task, items, init, init_args, workers, ray)
    elif workers == 1:
        if init is not None:
            init(*init_args)
        for item in items:
            yield _call_guarded(task, item)
    elif items:
        yield from _run_local(task, items, init, init_args, workers)


def _run_local(task: Callable[[Any], Any], items: list[Any], init: Callable[..., None] | None,
               init_args: Sequence[Any], workers: int) -> Iterator[tuple[Any, Any, str | None]]:
    ctx = multiprocessing.get_context("spawn")
    before = set(multiprocessing.active_children())
    ex = concurrent.futures.ProcessPoolExecutor(max_workers=min(workers, len(items)), mp_context=ctx,
                                                initializer=_init_local_worker, initargs=(init, tuple(init_args)))
    finished = False
    try:
        futures = [ex.submit(_call_guarded, task, item) for item in items]
        for fut in concurrent.futures.as_completed(futures):
            yield fut.result()
        finished = True
    finally:
        if finished:
            ex.shutdown(wait=True)
        else:  # the caller stopped early (an error, Ctrl-C, SIGTERM): nothing more runs, no worker stays
            ex.shutdown(wait=False, cancel_futures=True)
            stop_processes(set(multiprocessing.active_children()) - before)


def _run_ray(task: Callable[[Any], Any], items: list[Any], init: Callable[..., None] | None,
             init_args: Sequence[Any], workers: int, address: str) -> Iterator[tuple[Any, Any, str | None]]:
    if not items:
        return
    ray = start_ray(address, workers)
    from ray.util import ActorPool

    actor_cls = ray.remote(num_cpus=1)(_RayWorker)
    actors = [actor_cls.remote(init, tuple(init_args)) for _ in range(min(workers, len(items)))]
    try:
        pool = ActorPool(actors)
        yield from pool.map_unordered(lambda actor, item: actor.run.remote(task, item), items)
    finally:
        for a in actors:
            ray.kill(a)
