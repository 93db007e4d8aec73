"""Episodes per second of `nbp evaluate` with the local process pool and with Ray (issue 27).

    .venv/bin/python bench/executor_overhead.py [--maps 2] [--starts 3] [--steps 20] [--policies random,fbe]
                                                [--sim-preset tiny] [--workers 2] [--ray-address ADDRESS]

First the executors' own cost: ``--items`` trivial items through each (the workers' start, then
milliseconds an item: a round trip to a worker). Then it generates ``--maps`` Simple maps (seeds
100, 101, ...) into a temporary folder and evaluates the same episodes (maps x starts x policies)
into a fresh results folder with each executor: the local pool
at ``--workers`` processes, Ray at 1 worker and at ``--workers`` workers, and Ray at ``--workers``
with the scenes sent through the object store (``send="always"``: what a machine without the
driver's folders does). Each figure is the wall time of one ``evaluate`` call, worker start-up
included (a pool spawns, an actor imports nbp: seconds either way), and the episodes per second it
gives; Ray's overhead is its wall time over the local pool's at the same number of workers. Every
run's episodes are checked to be the local pool's (all but their wall-clock ``seconds`` and the
fingerprint of the source their process started with).

One scene load per worker and scene is in every figure (derived data cached on disk after the
first). The Ray instance is started once, before the timings (its start is printed apart); with
``--ray-address`` the runs go to that cluster instead.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _episodes(out: Path) -> dict:
    found = {}
    for f in sorted((out / "episodes").rglob("*.json")):
        d = json.loads(f.read_text())
        d.pop("seconds")
        d.pop("nbp_source")
        found[str(f.relative_to(out))] = d
    return found


def _noop(x):
    return x


def _dispatch(executor, workers: int, n: int) -> tuple[float, float]:
    """Seconds to the first result of ``n`` trivial items (the workers' start) and per item after it."""
    from nbp.workers import ordered_map

    t0 = time.perf_counter()
    first = None
    for _ in ordered_map(_noop, range(n), workers, executor=executor):
        first = first or time.perf_counter() - t0
    return first, (time.perf_counter() - t0 - first) / (n - 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", type=int, default=2, help="generated Simple maps [default: 2]")
    ap.add_argument("--starts", type=int, default=3, help="start poses per map [default: 3]")
    ap.add_argument("--steps", type=int, default=20, help="steps per episode [default: 20]")
    ap.add_argument("--policies", default="random,fbe", help="comma-separated policies [default: random,fbe]")
    ap.add_argument("--sim-preset", default="tiny", help="simulator preset [default: tiny: 64x36 frames, so "
                    "that the executors' own costs show; aimdoom for the real episodes]")
    ap.add_argument("--workers", type=int, default=2, help="workers of the local pool and of the larger Ray run "
                    "[default: 2]")
    ap.add_argument("--items", type=int, default=500, help="trivial items of the dispatch timing [default: 500]")
    ap.add_argument("--ray-address", default=None, help="a running Ray cluster [default: a local instance of "
                    "--workers CPUs]")
    args = ap.parse_args()
    if args.items < 2:
        ap.error(f"--items must be >= 2, got {args.items}")
    for name in ("maps", "starts", "steps", "workers"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    policies = [p.strip() for p in args.policies.split(",") if p.strip()]

    from nbp.config import SimOptions
    from nbp.eval.benchmark import discover_scenes, evaluate
    from nbp.scenes.generator.dataset import generate_dataset, plan_dataset
    from nbp.workers import Executor
    from nbp.workers_ray import connect, start_local

    tmp = Path(tempfile.mkdtemp(prefix="nbp-executor-bench-"))
    try:
        data = tmp / "data"
        generate_dataset(plan_dataset("simple", args.maps, 100, data, split=0.0), workers=1, progress=False)
        scenes = discover_scenes(data / "simple")
        sim = SimOptions(preset=args.sim_preset, steps=args.steps).config()
        n = len(scenes) * args.starts * len(policies)
        t0 = time.perf_counter()
        if args.ray_address:
            connect(args.ray_address)
        else:
            os.environ["NBP_RAY_FILES"] = str(tmp / "ray-files")
            start_local(num_cpus=args.workers)
        ray_start = time.perf_counter() - t0
        # derived data (ground truth, free space) once, outside the timings: every run then reads its cache
        evaluate(scenes, data / "simple", policies[:1], 1, 0, tmp / "warm", sim, workers=1, progress=False)
        print(f"Ray connected in {ray_start:.1f} s; {n} episodes a run ({len(scenes)} maps x "
              f"{args.starts} starts x {len(policies)} policies, {args.steps} steps, {args.sim_preset} preset)")
        print(f"{'dispatch':18s} {'workers':>7s} {'start s':>7s} {'ms/item':>10s}  ({args.items} trivial items)")
        for name, ex, w in (("local pool", Executor("local"), args.workers), ("ray", Executor("ray"), 1),
                            ("ray", Executor("ray"), args.workers)):
            start, per_item = _dispatch(ex, w, args.items)
            print(f"{name:18s} {w:7d} {start:7.1f} {per_item * 1000:10.2f}", flush=True)
        runs = [("local pool", Executor("local"), args.workers), ("ray", Executor("ray"), 1),
                ("ray", Executor("ray"), args.workers), ("ray, scenes sent", Executor("ray", send="always"),
                                                         args.workers)]
        reference, local_wall = None, {}
        print(f"{'executor':18s} {'workers':>7s} {'wall s':>7s} {'episodes/s':>10s} {'vs local':>8s}  same episodes")
        for i, (name, ex, w) in enumerate(runs):
            out = tmp / f"run{i}"
            t0 = time.perf_counter()
            evaluate(scenes, data / "simple", policies, args.starts, 0, out, sim, workers=w, progress=False,
                     executor=ex)
            wall = time.perf_counter() - t0
            got = _episodes(out)
            reference = reference if reference is not None else got
            if ex.is_local:
                local_wall[w] = wall
            ratio = f"{wall / local_wall[w]:.2f}x" if w in local_wall and not ex.is_local else ""
            print(f"{name:18s} {w:7d} {wall:7.1f} {n / wall:10.2f} {ratio:>8s}  {got == reference}", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    from common import run_main

    run_main(main)
