"""Simulator speed on a generated scene (default: the Normal map of seed 3, 100k+ triangles) at 456x256.

Prints the scene's extent (from its mesh bounds) and the machine's load average, then raw ray-casting
frames/s, full-step frames/s (render + back-projection + coverage update + reconstruction), the time
of each part, the ratio full step / raw ray casting, and the wall time of a 100-step FBE episode
(401 frames) with its decisions. All figures come from one run on the same poses, so that the ratio
holds on a noisy machine.

    .venv/bin/python bench/sim_speed.py [--backend auto|mitsuba|embree] [--level normal --seed 3]
        [--min-triangles 100000] [--epsilon 0.5]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
from common import add_scene_options, bench_mesh, box_rooms_mesh, check_scene_options  # noqa: E402

from nbp.config import sim_preset  # noqa: E402
from nbp.eval.episode import run_episode  # noqa: E402
from nbp.policies.fbe import FrontierPolicy  # noqa: E402
from nbp.scenes.scene import build_scene  # noqa: E402
from nbp.sim.env import ExplorationEnv  # noqa: E402
from nbp.render.raycast import RayCaster, available_backends  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", default="auto",
                    help="ray-casting backend: auto (mitsuba if installed, else embree), mitsuba or embree "
                         "[default: auto]")
    add_scene_options(ap)
    ap.add_argument("--epsilon", type=float, default=0.5, help="coverage radius in metres [default: 0.5]")
    args = ap.parse_args()
    backends = available_backends()
    if not backends:
        ap.error("no ray-casting backend is installed (mitsuba or embreex)")
    if args.backend not in ("auto", *backends):
        ap.error(f"--backend: {args.backend!r} is not available (choose from auto, {', '.join(backends)})")
    check_scene_options(ap, args)
    if not args.epsilon > 0:
        ap.error(f"--epsilon must be > 0, got {args.epsilon}")

    mesh, meta = bench_mesh(args.level, args.seed, args.min_triangles)
    sim = sim_preset("aimdoom", backend=args.backend)
    sim = sim.replace(coverage=dataclasses.replace(sim.coverage, epsilon=args.epsilon))
    t0 = time.perf_counter()
    scene = build_scene(mesh, sim.agent, sim.coverage, meta=meta, name=f"{args.level}_{args.seed}")
    t_build = time.perf_counter() - t0
    lo, hi = mesh.bounds
    print(f"scene {scene.name}: {hi[0] - lo[0]:.1f} m x {hi[2] - lo[2]:.1f} m (x by z, mesh bounds), "
          f"{len(mesh.faces):,} triangles, "
          f"{len(scene.gt_points):,} GT points (eps {args.epsilon} m); scene build {t_build:.1f} s")
    env = ExplorationEnv(scene, sim)
    print(f"backend {env.raycaster.backend}, camera {sim.camera.width}x{sim.camera.height}")
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    start = scene.start_poses(1, 0)[0]
    run_episode(env, FrontierPolicy(), start, seed=0)  # warm-up: JIT compilation, caches
    for k in env.timings:
        env.timings[k] = 0.0
    env.n_frames = env.n_points = 0
    t0 = time.perf_counter()
    result = run_episode(env, FrontierPolicy(), start, seed=0)
    kept = len(env.reconstruction)
    t_episode = time.perf_counter() - t0
    n = env.n_frames
    parts = {k: v / n * 1e3 for k, v in env.timings.items()}
    full = sum(parts.values())
    # Raw ray casting on the same poses.
    poses = []
    env.reset(start=start)
    for x, z, h in result.trajectory:
        poses.append(np.array([x, scene.camera_y, z, h]))
    from nbp.pose import camera_to_world

    mats = [camera_to_world(p[:3], 2 * np.pi * p[3] / 8) for p in poses]
    rc: RayCaster = env.raycaster
    for mtx in mats[:5]:
        rc.render(mtx, sim.camera)
    t0 = time.perf_counter()
    reps = 0
    while reps < 400:
        for mtx in mats:
            rc.render(mtx, sim.camera)
            reps += 1
    raw = (time.perf_counter() - t0) / reps * 1e3
    print(f"raw ray casting:      {raw:6.2f} ms/frame  ({1e3 / raw:6.0f} frames/s)")
    print(f"full step per frame:  {full:6.2f} ms/frame  ({1e3 / full:6.0f} frames/s)")
    for k, v in parts.items():
        print(f"  {k:<16}{v:6.2f} ms")
    print(f"ratio full / raw:     {full / raw:6.2f}")
    print(f"points per frame:     {env.n_points / n:8.0f} back-projected, {kept / n:8.0f} opened a voxel "
          f"(the ones coverage tests)")
    print(f"FBE 100-step episode: {t_episode:6.2f} s for {n} frames (coverage {result.final_coverage:.3f}); "
          f"decisions {t_episode - full * n / 1e3:.2f} s")
    # The machine against the facts sheet's renderer table (Mitsuba 2.0 ms a frame at 62k triangles there).
    ref, centres = box_rooms_mesh()
    rc_ref = RayCaster(ref.vertices, ref.faces, backend=args.backend)
    rng = np.random.default_rng(0)
    ref_mats = [camera_to_world(np.array([x, 1.65, z]), rng.uniform(0, 2 * np.pi)) for x, z in centres for _ in range(6)]
    for mtx in ref_mats[:5]:
        rc_ref.render(mtx, sim.camera)
    t0 = time.perf_counter()
    for mtx in ref_mats:
        rc_ref.render(mtx, sim.camera)
    ref_ms = (time.perf_counter() - t0) / len(ref_mats) * 1e3
    print(f"reference box rooms:  {ref_ms:6.2f} ms/frame raw ray casting ({len(ref.faces):,} triangles; "
          f"the facts sheet measured 2.0 ms with Mitsuba)")


if __name__ == "__main__":
    from common import run_main

    run_main(main)
