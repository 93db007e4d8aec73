"""``--executor ray``: the same episodes as the local executor, resume after a killed driver, a lost
worker retried, one-line errors. One Ray instance for the module (2 CPUs): its start costs seconds."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from nbp.cli import main
from nbp.errors import NbpError

ray = pytest.importorskip("ray")
# the workers cannot import this file: its functions travel by value
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

TINY = ["--sim-preset", "tiny", "--no-progress"]
# 4-step episodes take 0.03-0.16 s; the killed driver's run takes 30-step ones (0.3-0.8 s), so the
# window between its 2nd and its last episode is seconds long, not a fraction of one (a loaded machine
# that descheduled the test's polling for half a second let the driver finish all 8 before the kill)
KILLED_STEPS = 30


def _die_once(item):
    """Kills its worker the first time it meets 3 (a lost machine, the out-of-memory killer)."""
    x, marker = item
    marker = Path(marker)
    if x == 3 and not marker.exists():
        marker.write_text("died")
        os._exit(1)
    return x * x


def _die_always(x):
    if x == 3:
        os._exit(1)
    return x * x


def _refuse(x):
    raise NbpError(f"item {x} refused")


def test_without_ray_or_with_an_unreachable_address_one_line(monkeypatch):
    from nbp import workers_ray

    if ray.is_initialized():  # connect() would reuse it
        pytest.skip("a Ray instance is already running in this process")
    with pytest.raises(NbpError, match="cannot reach the Ray cluster at 127.0.0.1:1"):
        workers_ray.connect("127.0.0.1:1")
    with pytest.raises(NbpError, match="not HOST:PORT"):
        workers_ray.connect("nowhere")
    monkeypatch.setitem(sys.modules, "ray", None)  # as without the package
    with pytest.raises(NbpError, match="needs the ray package"):
        workers_ray.connect(None)
    with pytest.raises(NbpError, match="--ray-address needs --executor ray"):
        from nbp.workers import Executor

        Executor("local", "auto")


@pytest.fixture(scope="module")
def ray_address(tmp_path_factory):
    """A Ray instance of 2 CPUs for this module; its workers unpack sent files in a folder of the test."""
    from nbp.workers_ray import start_local

    files = tmp_path_factory.mktemp("ray-files")
    old = os.environ.get("NBP_RAY_FILES")
    os.environ["NBP_RAY_FILES"] = str(files)  # the workers inherit it
    try:
        ctx = start_local(num_cpus=2)
        yield ctx.address_info["address"]
    finally:
        ray.shutdown()
        if old is None:
            os.environ.pop("NBP_RAY_FILES", None)
        else:
            os.environ["NBP_RAY_FILES"] = old


@pytest.fixture(scope="module")
def two_scenes(tmp_path_factory):
    """Two tiny scene folders: the small built-in rooms, and the same plan 1.25 times as wide."""
    from nbp.scenes.builtin import rooms_mesh

    root = tmp_path_factory.mktemp("scenes")
    for name, s in (("a", 1.0), ("b", 1.25)):
        mesh, meta = rooms_mesh("small")
        mesh.apply_transform(np.diag([s, 1.0, s, 1.0]))
        meta["start"] = [meta["start"][0] * s, meta["start"][1], meta["start"][2] * s]
        meta.pop("start_poses", None)
        (root / name).mkdir()
        mesh.export(root / name / "mesh.obj")
        (root / name / "meta.json").write_text(json.dumps(meta))
    return root


@pytest.fixture(scope="module")
def local_episodes(two_scenes, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "res"
    assert main(_args(two_scenes, out) + ["--workers", "1"]) == 0
    return _episodes(out)


@pytest.fixture(scope="module")
def local_long_episodes(two_scenes, tmp_path_factory):
    out = tmp_path_factory.mktemp("local-long") / "res"
    assert main(_args(two_scenes, out, KILLED_STEPS) + ["--workers", "1"]) == 0
    return _episodes(out)


def _args(scenes: Path, out: Path, steps: int = 4) -> list[str]:
    return ["evaluate", "--scenes", str(scenes), "--policies", "random,fbe", "--starts", "2", "--out", str(out),
            "--steps", str(steps)] + TINY


def _episodes(out: Path) -> dict:
    """Every episode file of a results folder, without its wall-clock ``seconds`` and the fingerprint
    of the source files its process started with (``nbp_source``: a checkout edited while the test
    runs gives later workers another one; what the episode is does not change)."""
    found = {}
    for f in sorted((out / "episodes").rglob("*.json")):
        d = json.loads(f.read_text())
        d.pop("seconds")
        d.pop("nbp_source")
        found[str(f.relative_to(out))] = d
    return found


def _same(got: dict, want: dict) -> None:
    assert sorted(got) == sorted(want)
    for name in want:
        assert got[name] == want[name], (name, [k for k in want[name] if got[name].get(k) != want[name][k]])


def test_ordered_map_on_ray_keeps_the_order_and_retries_a_lost_worker(ray_address, tmp_path, monkeypatch):
    from nbp import workers_ray
    from nbp.workers import Executor, ordered_map

    ex = Executor("ray")
    # In item order; a worker lost once is started again and its item run again: nothing lost or doubled.
    marker = str(tmp_path / "marker")
    assert list(ordered_map(_die_once, [(x, marker) for x in (5, 1, 3, 4, 2)], 2, executor=ex)) == [25, 1, 9, 16, 4]
    assert (tmp_path / "marker").exists()
    # An item that kills every worker it runs on: an error naming it, after the retries (1 here: each
    # costs a worker's start). One item queued at a time, so that no finished item's reply can be lost
    # with the process and make two candidates (see test_failed_with_leaves_out_what_came_back).
    monkeypatch.setattr(workers_ray, "RETRIES", 1)
    monkeypatch.setattr(workers_ray, "DEPTH", 1)
    with pytest.raises(NbpError, match=r"died during a test item \(item 3\), and again after 1 restart\(s\)"):
        list(ordered_map(_die_always, [1, 2, 3, 4], 1, executor=ex, what="test item",
                         describe=lambda x: f"item {x}"))
    # An NbpError of an item is that error, one line, not Ray's wrapping of it.
    with pytest.raises(NbpError, match=r"^item 1 refused$"):
        list(ordered_map(_refuse, [1, 2], 1, executor=ex))


def test_failed_with_leaves_out_what_came_back():
    from nbp.workers_ray import _failed_with

    class FakeRay:  # ray.get of a ref: its value, or the actor's death
        @staticmethod
        def get(ref, timeout=None):
            if ref.startswith("dead"):
                raise RuntimeError("the actor died")
            return 1

    a, b = object(), object()
    # item 4 failed; of the others the dead actor held, item 1 came back, item 2 died with it;
    # item 0 belongs to another actor
    running = {"ok-1": (1, a), "dead-2": (2, a), "dead-0": (0, b), "dead-5": (5, a)}
    assert _failed_with(FakeRay, 4, a, running) == [2, 4, 5]
    assert _failed_with(FakeRay, 3, b, {}) == [3]


def test_evaluate_on_ray_gives_the_local_episodes(ray_address, two_scenes, local_episodes, tmp_path):
    out = tmp_path / "res"
    assert main(_args(two_scenes, out) + ["--workers", "2", "--executor", "ray"]) == 0
    got = _episodes(out)
    assert len(got) == 8
    _same(got, local_episodes)
    assert json.loads((out / "episodes.json").read_text())  # the tables as with the local executor


@pytest.mark.slow
def test_a_killed_ray_driver_resumes_with_no_episode_lost_or_run_twice(ray_address, two_scenes, local_long_episodes,
                                                                       tmp_path):
    out = tmp_path / "res"
    cmd = [sys.executable, "-m", "nbp.cli", *_args(two_scenes, out, KILLED_STEPS), "--workers", "1",
           "--executor", "ray", "--ray-address", ray_address]
    driver = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and driver.poll() is None:
            if len(list((out / "episodes").rglob("*.json"))) >= 2:
                break
            time.sleep(0.05)
        assert driver.poll() is None, f"the driver ended before it was killed: {driver.stderr.read()[-2000:]}"
        driver.send_signal(signal.SIGKILL)
        driver.wait()
    finally:
        driver.kill()
    kept = {f: f.stat().st_mtime_ns for f in (out / "episodes").rglob("*.json")}
    assert 2 <= len(kept) < 8
    # The driver's actors die with it (Ray ends an owner's actors); the resumed run, here with the
    # scenes sent through the object store whatever the workers see, runs only what is missing.
    from nbp.eval.run import run_evaluate
    from nbp.config import SimOptions
    from nbp.workers import Executor, use_executor

    with use_executor(Executor("ray", send="always")):
        run_evaluate(two_scenes, out, ["random", "fbe"], SimOptions(preset="tiny", steps=KILLED_STEPS),
                     trajectories=2, workers=2, progress=False)
    assert {f: f.stat().st_mtime_ns for f in kept} == kept  # the finished ones untouched
    _same(_episodes(out), local_long_episodes)
    copies = sorted(p.name for p in Path(os.environ["NBP_RAY_FILES"]).glob("*/*") if p.is_dir())
    assert copies == ["a", "b"]  # each scene unpacked once on this machine, by content


def test_train_on_ray_needs_workers_and_evaluate_a_scope(tmp_path, two_scenes, capsys):
    base = ["train", "--scenes", str(two_scenes / "a"), "--model-preset", "tiny", "--sim-preset", "tiny",
            "--no-progress", "--iterations", "1", "--executor", "ray"]
    assert main(base + ["--out", str(tmp_path / "run")]) == 2  # tiny collects in the main process
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --executor ray needs --workers N") and "\n" not in err
    assert main(_args(two_scenes, tmp_path / "res") + ["--ray-address", "auto"]) == 2
    assert capsys.readouterr().err.strip() == "error: --ray-address needs --executor ray"
