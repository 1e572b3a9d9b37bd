"""One way to run independent per-item tasks: in this process, in local worker processes, or on Ray.

``run_tasks(task, items, init=..., init_args=..., workers=..., ray=..., ordered=...)`` calls
``state = init(*init_args)`` once per worker (load the model, open a GL context: the worker's
state, any object) and then ``task(state, item)`` for every item, yielding ``(item, result, error)``:
as tasks finish, or with ``ordered=True`` in item order (for callers whose output follows the
items: a dataset, a crop set). Without ``init`` the state is ``None``; ``stateless(fn)`` makes a
task of a plain one-argument function. A ``SuflecaError`` raised by a task is caught in the worker
and comes back as ``error`` (its one-line message) so that one bad item does not stop the others;
anything else propagates.

- ``workers == 1`` and no Ray: in this process, in item order; a state with a ``close()`` method
  is closed when the run ends.
- ``workers > 1``: ``workers`` spawned processes (``concurrent.futures.ProcessPoolExecutor``); each
  keeps its state in this module's one slot (``_STATE``).
- ``ray`` given (``""`` = start a local Ray instance, else a cluster address such as
  ``ray://head:10001`` or ``auto``): ``workers`` Ray actors, each running ``init`` once and keeping
  the state; tasks are handed to whichever actor is free (``ray.util.ActorPool``). Ray is an
  optional dependency (``pip install sufleca[cluster]``); without it the error says so in one line.

``in_worker()`` tells an ``init`` whether it runs in a worker among several (a spawned process or a
Ray actor), where it should take one thread (``one_thread_per_worker``).

Workers die with their parent: each local worker watches the process that started it and exits at
once when it is gone (killed, even by SIGKILL), and a parent that stops early (an error, Ctrl-C,
SIGTERM, or a caller that stops reading) terminates the workers it started before it returns. Ray
actors are owned by the driver and end with it (Ray's own fate sharing).

``task`` and ``init`` must be module-level functions (they are pickled by reference) and items and
results must pickle. The results never depend on which of the three ran them.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import multiprocessing
import os
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

from .errors import InputError, SuflecaError

Task = Callable[[Any, Any], Any]  # task(state, item) -> result
Result = tuple[Any, Any, "str | None"]  # (item, result, one-line error)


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


def watch_parent(interval_s: float = PARENT_POLL_S, parent: int | None = None) -> None:
    """In a worker process: a daemon thread that ends the process (``os._exit``) as soon as the
    process that started it is gone (its parent id changes when the parent dies, however it dies).
    ``parent``: the id of the process that started the worker (passed by it, so that a parent
    gone before this call is seen too); default the current parent. Call once, first thing in a
    worker's initializer."""
    parent = os.getppid() if parent is None else int(parent)
    if os.getppid() != parent:
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(interval_s)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="sufleca-watch-parent", daemon=True).start()


# The state ``init`` returned, in a spawned worker process (this process's one worker state).
_STATE: Any = None
_IN_WORKER = False


def in_worker() -> bool:
    """True in a worker process or Ray actor started by ``run_tasks``, False in the caller's process."""
    return _IN_WORKER


@dataclasses.dataclass(frozen=True)
class _Stateless:
    fn: Callable[[Any], Any]

    def __call__(self, state: Any, item: Any) -> Any:
        return self.fn(item)


def stateless(fn: Callable[[Any], Any]) -> Task:
    """A ``run_tasks`` task of a plain function of the item: ``stateless(fn)(state, item) = fn(item)``
    (``fn`` module-level, pickled by reference)."""
    return _Stateless(fn)


def _make_state(init: Callable[..., Any] | None, init_args: Sequence[Any]) -> Any:
    return None if init is None else init(*init_args)


def _init_local_worker(parent: int, init: Callable[..., Any] | None, init_args: Sequence[Any]) -> None:
    global _STATE, _IN_WORKER
    watch_parent(parent=parent)
    _IN_WORKER = True
    _STATE = _make_state(init, init_args)


def _local_task(task: Task, item: Any) -> Result:
    return _call_guarded(task, _STATE, item)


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


def _call_guarded(task: Task, state: Any, item: Any) -> Result:
    try:
        return item, task(state, item), None
    except SuflecaError as exc:
        return item, None, str(exc)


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
    """The body of one Ray actor: ``init`` once at creation (its state kept), then tasks."""

    def __init__(self, init: Callable[..., Any] | None, init_args: Sequence[Any]) -> None:
        global _IN_WORKER
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        _IN_WORKER = True
        self.state = _make_state(init, init_args)

    def run(self, task: Task, item: Any) -> Result:
        return _call_guarded(task, self.state, item)


def run_tasks(task: Task, items: Iterable[Any], *, init: Callable[..., Any] | None = None,
              init_args: Sequence[Any] = (), workers: int = 1, ray: str | None = None,
              ordered: bool = False) -> Iterator[Result]:
    """Run ``task(state, item)`` on every item (see the module docstring); yields
    ``(item, result, error)``, in item order with ``ordered`` (always so in this process)."""
    if workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    items = list(items)
    if ray is not None:
        yield from _run_ray(task, items, init, init_args, workers, ray, ordered)
    elif workers == 1:
        yield from _run_here(task, items, init, init_args)
    elif items:
        yield from _run_local(task, items, init, init_args, workers, ordered)


def _run_here(task: Task, items: list[Any], init: Callable[..., Any] | None,
              init_args: Sequence[Any]) -> Iterator[Result]:
    state = _make_state(init, init_args)
    try:
        for item in items:
            yield _call_guarded(task, state, item)
    finally:
        close = getattr(state, "close", None)
        if callable(close):
            close()


def _run_local(task: Task, items: list[Any], init: Callable[..., Any] | None, init_args: Sequence[Any],
               workers: int, ordered: bool) -> Iterator[Result]:
    ctx = multiprocessing.get_context("spawn")
    before = set(multiprocessing.active_children())
    ex = concurrent.futures.ProcessPoolExecutor(max_workers=min(workers, len(items)), mp_context=ctx,
                                                initializer=_init_local_worker,
                                                initargs=(os.getpid(), init, tuple(init_args)))
    finished = False
    try:
        futures = [ex.submit(_local_task, task, item) for item in items]
        for fut in futures if ordered else concurrent.futures.as_completed(futures):
            yield fut.result()
        finished = True
    finally:
        if finished:
            ex.shutdown(wait=True)
        else:  # the caller stopped early (an error, Ctrl-C, SIGTERM): nothing more runs, no worker stays
            ex.shutdown(wait=False, cancel_futures=True)
            stop_processes(set(multiprocessing.active_children()) - before)


def _run_ray(task: Task, items: list[Any], init: Callable[..., Any] | None, init_args: Sequence[Any],
             workers: int, address: str, ordered: bool) -> Iterator[Result]:
    if not items:
        return
    ray = start_ray(address, workers)
    from ray.util import ActorPool

    actor_cls = ray.remote(num_cpus=1)(_RayWorker)
    actors = [actor_cls.remote(init, tuple(init_args)) for _ in range(min(workers, len(items)))]
    try:
        pool = ActorPool(actors)
        run = pool.map if ordered else pool.map_unordered
        yield from run(lambda actor, item: actor.run.remote(task, item), items)
    finally:
        for a in actors:
            ray.kill(a)
