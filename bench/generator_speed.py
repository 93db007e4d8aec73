"""Time to generate one map per level on one core (issue 3: Insane < 30 s, Simple < 3 s).

    .venv/bin/python bench/generator_speed.py [--seeds 3] [--levels simple,normal,hard,insane]

Prints, per level, the mean and worst wall time of ``generate_map`` (layout, geometry, the
connectivity check on the free-space grid and the Table 1 statistics) and how much of it the
navigation complexity took. One untimed generation (the first level, its first seed) runs first, so
that one-time import and JIT compilation costs stay out of the figures.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

from nbp.scenes.generator import level as level_mod  # noqa: E402
from nbp.scenes.generator.level import generate_map  # noqa: E402
from nbp.scenes.generator.params import LEVELS  # noqa: E402

LIMITS = {"simple": 3.0, "insane": 30.0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3,
                    help="maps per level, seeds 100, 101, ... [default: 3]")
    ap.add_argument("--levels", default=",".join(LEVELS),
                    help=f"comma-separated levels to time [default: {','.join(LEVELS)}]")
    args = ap.parse_args()
    if args.seeds < 1:
        ap.error(f"--seeds must be >= 1, got {args.seeds}")
    levels = [lv.strip() for lv in args.levels.split(",") if lv.strip()]
    unknown = [lv for lv in levels if lv not in LEVELS]
    if not levels or unknown:
        ap.error(f"--levels: unknown level(s) {','.join(unknown) or repr(args.levels)} (choose from {', '.join(LEVELS)})")
    generate_map(levels[0], 100)  # warm-up, untimed: imports and JIT compilation
    nav_time = [0.0]
    original = level_mod.navigation_complexity

    def timed(*a, **k):
        t0 = time.perf_counter()
        try:
            return original(*a, **k)
        finally:
            nav_time[0] += time.perf_counter() - t0

    level_mod.navigation_complexity = timed
    print(f"{'level':8s} {'mean s':>7s} {'max s':>7s} {'nav s':>7s} {'triangles':>9s} {'floor m2':>9s}  limit")
    for lv in levels:
        times, tris, fs = [], [], []
        nav_time[0] = 0.0
        for s in range(args.seeds):
            t0 = time.perf_counter()
            m = generate_map(lv, 100 + s)
            times.append(time.perf_counter() - t0)
            tris.append(m.meta["triangles"])
            fs.append(m.meta["floor_space"])
        lim = LIMITS.get(lv)
        verdict = "" if lim is None else (f"< {lim:g} s ok" if max(times) < lim else f"OVER {lim:g} s")
        print(f"{lv:8s} {sum(times) / len(times):7.2f} {max(times):7.2f} {nav_time[0] / len(times):7.2f} "
              f"{sum(tris) / len(tris):9.0f} {sum(fs) / len(fs):9.0f}  {verdict}", flush=True)


if __name__ == "__main__":
    from common import run_main

    run_main(main)
