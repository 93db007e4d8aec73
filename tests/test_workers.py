import os
import signal
import subprocess
import sys
import time

PARENT = """
import multiprocessing as mp, os, sys, time
from nbp.workers import init_worker_process

def pid(_):
    return os.getpid()

if __name__ == "__main__":
    pool = mp.get_context("spawn").Pool(1, initializer=init_worker_process, initargs=(0.2,))
    print(pool.apply(pid, (0,)), flush=True)
    pool.apply_async(time.sleep, (60,))
    time.sleep(60)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie is gone too
        return f.read().split(")")[-1].split()[0] != "Z"


def test_a_pool_worker_exits_when_its_parent_is_killed(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        worker = int(parent.stdout.readline())
        assert _alive(worker)
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        deadline = time.monotonic() + 10
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(worker), "the orphaned worker went on running"
    finally:
        parent.kill()


def _square_or_die(x):
    if x == 3:
        os.kill(os.getpid(), signal.SIGKILL)  # as the out-of-memory killer would
    return x * x


def test_ordered_map_keeps_the_order_and_a_dead_worker_is_an_error():
    import pytest

    from nbp.errors import NbpError
    from nbp.workers import ordered_map

    assert list(ordered_map(_square_or_die, [5, 1, 4, 2], 2)) == [25, 1, 16, 4]
    with pytest.raises(NbpError, match="worker process died during a test item"):
        list(ordered_map(_square_or_die, [1, 2, 3, 4, 5], 2, what="test item"))
