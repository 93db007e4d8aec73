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
    worker notices it is orphaned within ``poll_seconds`` and exits instead of finishing its queue
    beside a resumed run."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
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
