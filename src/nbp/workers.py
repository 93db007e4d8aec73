"""Hygiene shared by every worker pool (benchmark episodes, training collection, map generation),
and where the pool runs: this machine's processes (``Executor("local")``) or a Ray cluster
(``Executor("ray")``, :mod:`nbp.workers_ray`)."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from dataclasses import dataclass

#: What ``--executor`` takes.
EXECUTORS = ("local", "ray")


@dataclass(frozen=True)
class Executor:
    """Where :func:`ordered_map` runs its items. ``kind`` "local": spawned processes of this machine;
    "ray": one Ray actor per worker, on the cluster at ``address`` ("auto": the one started on this
    machine with ``ray start``; ``HOST:PORT``; None: ``$RAY_ADDRESS``, else a local instance started
    for this process). ``send`` (ray): "auto" lets a worker use a shipped file at the driver's path
    where it holds the same bytes, "always" makes it use the copy sent through the object store
    (what a machine without the driver's folders does; tests). ``shared``: folders every worker must
    see at the driver's path (a command whose workers write into its run folder), checked as a
    worker starts. An executor decides where, never what: the items' results are the same."""

    kind: str = "local"
    address: str | None = None
    send: str = "auto"
    shared: tuple[str, ...] = ()

    def __post_init__(self):
        from nbp.errors import NbpError

        if self.kind not in EXECUTORS:
            raise NbpError(f"--executor must be one of {', '.join(EXECUTORS)}, got {self.kind!r}")
        if self.address is not None and self.kind != "ray":
            raise NbpError("--ray-address needs --executor ray")
        if self.send not in ("auto", "always"):
            raise NbpError(f"Executor.send must be 'auto' or 'always', got {self.send!r}")

    @property
    def is_local(self) -> bool:
        return self.kind == "local"

    def default_workers(self) -> int:
        """Workers when none are asked for: this machine's cores, or the Ray cluster's CPUs (connects)."""
        if self.is_local:
            return os.cpu_count() or 1
        from nbp.workers_ray import cluster_cpus, connect

        connect(self.address)
        return cluster_cpus()


LOCAL = Executor()
_current = [LOCAL]


def current_executor() -> Executor:
    """The executor :func:`ordered_map` uses when given none (:func:`use_executor`; else local)."""
    return _current[-1]


@contextlib.contextmanager
def use_executor(executor: Executor | None):
    """Run the pools started inside (a command's, e.g. ``nbp train``'s collection) on ``executor``;
    a Ray cluster is connected to here, so that an unreachable one stops a command before its work."""
    if executor is not None and not executor.is_local:
        from nbp.workers_ray import connect

        connect(executor.address)
    _current.append(executor or LOCAL)
    try:
        yield executor or LOCAL
    finally:
        _current.pop()


def init_worker_process(poll_seconds: float = 1.0) -> None:
    """Call first in a pool worker's initializer. Ctrl-C reaches the whole process group: the
    worker ignores it and the parent stops the pool (no half-written result, no traceback per
    worker). A parent killed outright (SIGKILL, a closed terminal) cannot stop its pool: the
    worker notices it is orphaned within ``poll_seconds`` (or at its next write to the parent) and
    exits instead of finishing its queue beside a resumed run."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from nbp.errors import show_warnings_as_lines

    show_warnings_as_lines()  # a scene's warning reads as in the parent
    # The result pipe of a parent killed outright is broken: a worker that finishes an item then
    # dies of SIGPIPE, silently, instead of printing a BrokenPipeError traceback (Python ignores
    # SIGPIPE by default). A live parent reads every pipe, so this changes nothing else.
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    # A worker stopped by the pool (SIGTERM) runs no clean-up: a multiprocessing lock it made (tqdm
    # makes one for its bars) would stay registered and be reported as a "leaked semaphore".
    from tqdm import tqdm

    tqdm.set_lock(threading.RLock())
    parent = os.getppid()

    def exit_with_parent() -> None:
        while True:
            time.sleep(poll_seconds)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=exit_with_parent, name="exit-with-parent", daemon=True).start()


def _pool_initializer(initializer, initargs) -> None:
    init_worker_process()
    if initializer is not None:
        initializer(*initargs)


def ordered_map(fn, items, workers: int, initializer=None, initargs: tuple = (), what: str = "task",
                executor: Executor | None = None, describe=None, files: dict[str, list[str]] | None = None):
    """Yield ``fn(item)`` for ``items`` in their order, computed in ``workers`` spawned processes
    (each set up by :func:`init_worker_process`, then ``initializer(*initargs)``), or in ``workers``
    Ray actors (``executor`` of kind "ray"; default :func:`current_executor`), each set up once by
    ``initializer(*initargs)``.

    In order, so that what the caller commits does not depend on which worker finished first (a
    seeded run gives the same files on any machine). A worker that dies (the out-of-memory killer,
    a ``kill``) is an ``NbpError``, not a run that waits for its result for ever (on Ray, after it
    was started again and its item retried :data:`nbp.workers_ray.RETRIES` times; ``describe(item)``
    names the item in that message). Leaving early (an error, Ctrl-C) stops the workers at once;
    their unfinished items are simply not yielded. ``files`` (Ray): paths the items name -> the files
    each needs, sent once through the object store; a worker reads them at :func:`nbp.workers_ray.worker_path`."""
    executor = executor or current_executor()
    if not executor.is_local:
        from nbp.workers_ray import ray_ordered_map

        yield from ray_ordered_map(fn, items, workers, initializer, initargs, what, executor, describe, files)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    from nbp.errors import NbpError

    pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_pool_initializer,
                               initargs=(initializer, initargs))
    try:
        for result in pool.map(fn, items):
            yield result
    except BrokenProcessPool:
        raise NbpError(f"a worker process died during a {what} (killed, or out of memory?); run the same command "
                       "again to resume") from None
    finally:
        # Python 3.11 has no terminate_workers() (3.14): stop the running items ourselves.
        for proc in list((getattr(pool, "_processes", None) or {}).values()):
            proc.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
