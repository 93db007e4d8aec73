"""Speed of the coverage tracker and the voxel reconstruction on a synthetic indoor point set.

Scene: a grid of box rooms (20 cm walls, floor, ceiling) over about 40 m x 40 m, ground truth at
5 cm spacing on every inner surface (about 2.8 M points). Frames: 456 x 256 pinhole depth frames
(vFOV 60 deg, 116,736 points) ray-cast analytically inside the room holding the camera, along a
path with a step of 1 m and turning headings.

    nice .venv/bin/python bench/coverage_speed.py [--frames 50] [--threads 2] [--ref-frames 3]
        [--parallel auto|on|off] [--no-check] [--big]

Prints build time, tracker memory, ms/frame (median and mean over the frames, after a warm-up
episode), the ms/frame of scipy cKDTree query_ball_point on the GT for the first few frames, and
checks the tracker's per-frame sets against an exact reference on every frame.
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import time

import numpy as np

SPACING = 0.05


def rooms(nx: int, nz: int, room: float, height: float, wall: float):
    """Room boxes [(x0, x1, z0, z1)] of the interiors (walls of ``wall`` metres between them)."""
    out = []
    for i in range(nx):
        for k in range(nz):
            x0 = i * room + wall / 2
            z0 = k * room + wall / 2
            out.append((x0, x0 + room - wall, z0, z0 + room - wall))
    return out


def _grid(a0, a1, b0, b1, s=SPACING):
    a = np.arange(a0 + s / 2, a1, s)
    b = np.arange(b0 + s / 2, b1, s)
    A, B = np.meshgrid(a, b, indexing="ij")
    return A.ravel(), B.ravel()


def gt_points(boxes, height: float) -> np.ndarray:
    """5 cm grid of points on the floor, ceiling and four walls of every room interior."""
    parts = []
    for x0, x1, z0, z1 in boxes:
        a, b = _grid(x0, x1, z0, z1)
        for y in (0.0, height):
            parts.append(np.stack([a, np.full_like(a, y), b], 1))
        a, b = _grid(x0, x1, 0.0, height)
        for z in (z0, z1):
            parts.append(np.stack([a, b, np.full_like(a, z)], 1))
        a, b = _grid(z0, z1, 0.0, height)
        for x in (x0, x1):
            parts.append(np.stack([np.full_like(a, x), b, a], 1))
    return np.concatenate(parts).astype(np.float32)


def camera_rays(width=456, height=256, vfov_deg=60.0) -> np.ndarray:
    f = 0.5 * height / math.tan(math.radians(vfov_deg) / 2)
    v, u = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    x = (u.ravel() - width / 2) / f
    y = (v.ravel() - height / 2) / f
    return np.stack([x, y, np.ones_like(x)], 1)


def frame_points(box, height, pos, heading, rays) -> np.ndarray:
    """World points where the pixel rays from ``pos`` leave the room box (the walls it sees)."""
    fwd = np.array([math.cos(heading), 0.0, math.sin(heading)])
    down = np.array([0.0, -1.0, 0.0])
    right = np.cross(down, fwd)
    d = rays[:, :1] * right + rays[:, 1:2] * down + rays[:, 2:3] * fwd
    lo = np.array([box[0], 0.0, box[2]])
    hi = np.array([box[1], height, box[3]])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (hi - pos) / d, np.where(d < 0, (lo - pos) / d, np.inf))
    t = t.min(axis=1)
    return (pos + t[:, None] * d).astype(np.float32)


def trajectory(boxes, nx, nz, n, height):
    """n camera poses 1 m apart on a serpentine through the rooms, turning 45 deg a step."""
    poses = []
    room_of = {}
    for idx, b in enumerate(boxes):
        room_of[idx] = b
    path = []
    for k in range(nz):
        cols = range(nx) if k % 2 == 0 else range(nx - 1, -1, -1)
        for i in cols:
            path.append(i * nz + k)
    step = 0
    for r in path:
        x0, x1, z0, z1 = room_of[r]
        for j in range(int(x1 - x0) - 1):
            if len(poses) >= n:
                return poses
            x = x0 + 1.0 + j if (r // nz) % 2 == 0 else x1 - 1.0 - j
            z = 0.5 * (z0 + z1) + 0.8 * math.sin(j)
            poses.append((room_of[r], np.array([x, 1.65, z]), step * math.pi / 4))
            step += 1
    return poses


def exact_new(gt, pts, eps, covered_before):
    """Exact per-frame reference: nearest frame point per candidate GT point (cKDTree), with the
    float64 test of nbp.mapping.coverage for the borderline ones."""
    from scipy.spatial import cKDTree

    lo = pts.min(0) - eps * 1.01
    hi = pts.max(0) + eps * 1.01
    cand = np.nonzero(np.all((gt >= lo) & (gt <= hi), axis=1) & ~covered_before)[0]
    tree = cKDTree(pts.astype(np.float64))
    d, _ = tree.query(gt[cand].astype(np.float64), k=1, distance_upper_bound=eps * 1.001, workers=-1)
    sure = d < eps * (1 - 1e-7)
    border = np.nonzero((d >= eps * (1 - 1e-7)) & (d <= eps * 1.0001))[0]
    eps2 = eps * eps
    p64 = pts.astype(np.float64)
    for b in border:
        g = gt[cand[b]].astype(np.float64)
        near = tree.query_ball_point(g, eps * 1.001)
        e = g - p64[near]
        if np.any(e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1] + e[:, 2] * e[:, 2] <= eps2):
            sure[b] = True
    return cand[sure]


def run_tracker(gt, frames, eps, check: bool, ref_frames: int, parallel=None):
    from scipy.spatial import cKDTree

    from nbp.mapping.coverage import CoverageTracker

    t0 = time.perf_counter()
    tr = CoverageTracker(gt, eps, parallel=parallel)
    build = time.perf_counter() - t0
    for f in frames:  # warm-up episode (JIT load, page faults)
        tr.update(f)
    tr.reset()
    times, news = [], []
    for f in frames:
        t0 = time.perf_counter()
        ids = tr.update(f)
        times.append(time.perf_counter() - t0)
        news.append(ids)
    ms = np.array(times) * 1e3
    mode = "parallel" if tr._parallel else "serial"
    print(f"tracker eps={eps} ({mode}): build {build:.2f} s, {tr.nbytes / 2**20:.0f} MiB, "
          f"{np.median(ms):.2f} ms/frame median, {ms.mean():.2f} mean, {ms.max():.2f} max; "
          f"covered {tr.n_covered} of {len(gt)} ({100 * tr.fraction:.1f}%)")
    if check:
        cov = np.zeros(len(gt), bool)
        bad = 0
        for f, ids in zip(frames, news):
            ref = exact_new(gt, f, eps, cov)
            cov[ref] = True
            if len(ids) != len(ref) or not np.array_equal(np.sort(ids), np.sort(ref)):
                bad += 1
        print(f"  exactness: {len(frames) - bad}/{len(frames)} frames give the reference set")
    if ref_frames:
        tree = cKDTree(gt)
        t0 = time.perf_counter()
        if eps <= 0.1:
            for f in frames[:ref_frames]:
                lists = tree.query_ball_point(f, eps, workers=-1)
                np.unique(np.concatenate([np.asarray(x, np.int64) for x in lists]))
            what = "query_ball_point + union"
        else:  # hundreds of ids per point: lists do not fit; time the counting pass only
            for f in frames[:ref_frames]:
                tree.query_ball_point(f, eps, workers=-1, return_length=True)
            what = "query_ball_point(return_length=True), a lower bound"
        dt = (time.perf_counter() - t0) / ref_frames * 1e3
        print(f"  scipy cKDTree {what}: {dt:.0f} ms/frame ({ref_frames} frames)")


def run_recon(frames, voxel):
    from nbp.mapping.reconstruction import VoxelReconstruction

    rec = VoxelReconstruction(voxel)
    for f in frames:
        rec.add(f)
    rec.reset()
    times = []
    for f in frames:
        t0 = time.perf_counter()
        rec.add(f)
        times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1e3
    print(f"reconstruction voxel={voxel}: {np.median(ms):.2f} ms/frame median, {ms.mean():.2f} mean; "
          f"{len(rec.points)} voxels, {rec.nbytes / 2**20:.0f} MiB")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=50, help="depth frames along the path, 1 m apart [default: 50]")
    ap.add_argument("--threads", type=int, default=2, help="numba threads of the tracker [default: 2]")
    ap.add_argument("--ref-frames", type=int, default=3,
                    help="first frames also timed with scipy cKDTree, 0 to skip [default: 3]")
    ap.add_argument("--no-check", action="store_true",
                    help="skip the per-frame exactness check against the cKDTree reference")
    ap.add_argument("--parallel", choices=["auto", "on", "off"], default="auto",
                    help="numba-parallel tracker kernel: auto (the tracker decides from the load average), on "
                         "or off [default: auto]")
    ap.add_argument("--big", action="store_true", help="also a 100 m x 100 m x 10 m map (~11 M points)")
    args = ap.parse_args()
    import numba

    if args.frames < 1:
        ap.error(f"--frames must be >= 1, got {args.frames}")
    if not 1 <= args.threads <= numba.config.NUMBA_NUM_THREADS:
        ap.error(f"--threads must be between 1 and {numba.config.NUMBA_NUM_THREADS}, got {args.threads}")
    if not 0 <= args.ref_frames <= args.frames:
        ap.error(f"--ref-frames must be between 0 and --frames ({args.frames}), got {args.ref_frames}")
    numba.set_num_threads(args.threads)
    nx = nz = 7
    room, height = 40.0 / 7, 3.6
    boxes = rooms(nx, nz, room, height, 0.2)
    gt = gt_points(boxes, height)
    rays = camera_rays()
    poses = trajectory(boxes, nx, nz, args.frames, height)
    frames = [frame_points(b, height, p, h, rays) for b, p, h in poses]
    print(f"scene: {len(boxes)} rooms, {len(gt)} GT points, {len(frames)} frames of {len(frames[0])} "
          f"points, {args.threads} numba threads")
    par = {"auto": None, "on": True, "off": False}[args.parallel]
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    for eps in (0.05, 0.5):
        run_tracker(gt, frames, eps, not args.no_check, args.ref_frames, par)
    run_recon(frames, 0.05)
    if args.big:
        nxb = nzb = 15
        hb = 10.0
        boxes_b = rooms(nxb, nzb, 100.0 / 15, hb, 0.2)
        gtb = gt_points(boxes_b, hb)
        # sparser ground truth to reach ~11 M points over 100 m x 100 m x 10 m
        keep = np.random.default_rng(0).random(len(gtb)) < 11e6 / len(gtb)
        gtb = gtb[keep]
        posesb = trajectory(boxes_b, nxb, nzb, args.frames, hb)
        framesb = [frame_points(b, hb, p, h, rays) for b, p, h in posesb]
        print(f"big scene: {len(gtb)} GT points over 100 x 100 x 10 m")
        for eps in (0.05, 0.5):
            run_tracker(gtb, framesb, eps, False, 0, par)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS of the process: {rss:.0f} MiB")


if __name__ == "__main__":
    from common import run_main

    run_main(main)
