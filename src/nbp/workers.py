"""Hygiene shared by every worker pool (benchmark episodes, training collection, map generation)."""

from __future__ import annotations

import os
import signal
import threading
import time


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


def ordered_map(fn, items, workers: int, initializer=None, initargs: tuple = (), what: str = "task"):
    """Yield ``fn(item)`` for ``items`` in their order, computed in ``workers`` spawned processes
    (each set up by :func:`init_worker_process`, then ``initializer(*initargs)``).

    In order, so that what the caller commits does not depend on which worker finished first (a
    seeded run gives the same files on any machine). A worker that dies (the out-of-memory killer,
    a ``kill``) is an ``NbpError``, not a run that waits for its result for ever. Leaving early
    (an error, Ctrl-C) stops the workers at once; their unfinished items are simply not yielded."""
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
