"""Compare the ray-casting backends on one scene and the same poses, in one run.

    .venv/bin/python bench/render_backends.py [--level normal --seed 3 --min-triangles 100000]

Prints median ms per 456x256 frame (pose in, z-depth array out) per backend and their largest
depth difference.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
from common import add_scene_options, bench_mesh, check_scene_options  # noqa: E402

from nbp.config import CameraConfig  # noqa: E402
from nbp.pose import camera_to_world  # noqa: E402
from nbp.render.raycast import RayCaster, available_backends  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_options(ap)
    ap.add_argument("--frames", type=int, default=60, help="timed frames (random poses) per backend [default: 60]")
    args = ap.parse_args()
    check_scene_options(ap, args)
    if args.frames < 1:
        ap.error(f"--frames must be >= 1, got {args.frames}")
    if not available_backends():
        ap.error("no ray-casting backend is installed (mitsuba or embreex)")
    mesh, meta = bench_mesh(args.level, args.seed, args.min_triangles)
    cam = CameraConfig()
    rng = np.random.default_rng(0)
    lo, hi = mesh.bounds
    start = meta["start"]
    poses = [camera_to_world(np.array([rng.uniform(lo[0] + 2, hi[0] - 2), start[1] + 1.65,
                                       rng.uniform(lo[2] + 2, hi[2] - 2)]), rng.uniform(0, 2 * np.pi))
             for _ in range(args.frames)]
    print(f"{args.level} seed {args.seed}: {len(mesh.faces):,} triangles, {cam.width}x{cam.height}, "
          f"{args.frames} poses")
    depths = {}
    for backend in available_backends():
        t0 = time.perf_counter()
        rc = RayCaster(mesh.vertices, mesh.faces, backend)
        build = time.perf_counter() - t0
        for p in poses[:5]:
            rc.render(p, cam)
        times, out = [], []
        for p in poses:
            t0 = time.perf_counter()
            out.append(rc.render(p, cam))
            times.append(time.perf_counter() - t0)
        depths[backend] = np.stack(out)
        print(f"  {backend:<8} build {build * 1e3:7.1f} ms   frame median {np.median(times) * 1e3:6.2f} ms  "
              f"(min {np.min(times) * 1e3:.2f}, max {np.max(times) * 1e3:.2f})")
    if len(depths) == 2:
        a, b = depths.values()
        both = np.isfinite(a) & np.isfinite(b)
        diff = np.abs(a[both] - b[both])
        print(f"  depth difference: median {np.median(diff) * 1e3:.4f} mm, over 1 cm on "
              f"{np.mean(diff > 0.01) * 100:.4f}% of pixels (grazing rays at edges), largest {diff.max() * 1e3:.1f} mm; "
              f"hit/miss disagreement on {np.mean(np.isfinite(a) != np.isfinite(b)) * 100:.4f}% of pixels")


if __name__ == "__main__":
    from common import run_main

    run_main(main)
