"""What the bench scripts share: the fixed benchmark scene and how a script runs as a command."""

from __future__ import annotations

import sys

import trimesh

from nbp.errors import NbpError
from nbp.scenes.generator.level import generate_map


def run_main(main) -> None:
    """Run a bench script's ``main()`` as a command: a user's mistake (:class:`NbpError`) is one
    ``error:`` line and exit status 2, not a traceback; ``main``'s own return value is the status."""
    try:
        status = main()
    except NbpError as exc:
        print(f"error: {exc}", file=sys.stderr)
        status = 2
    sys.exit(status)


def add_scene_options(ap) -> None:
    """The bench scene's options (``--level``, ``--seed``, ``--min-triangles``) on an argparse parser."""
    from nbp.scenes.generator.params import LEVELS

    ap.add_argument("--level", default="normal",
                    help=f"generator level of the scene ({', '.join(LEVELS)}) [default: normal]")
    ap.add_argument("--seed", type=int, default=3, help="generator seed of the scene [default: 3]")
    ap.add_argument("--min-triangles", type=int, default=100_000,
                    help="subdivide the mesh until it has at least this many triangles [default: 100000]")


def check_scene_options(ap, args) -> None:
    """One-line usage errors (``ap.error``) for bad :func:`add_scene_options` values."""
    from nbp.scenes.generator.params import LEVELS

    if args.level not in LEVELS:
        ap.error(f"--level: unknown level {args.level!r} (choose from {', '.join(LEVELS)})")
    if args.seed < 0:
        ap.error(f"--seed must be >= 0, got {args.seed}")


def bench_mesh(level: str = "normal", seed: int = 3, min_triangles: int = 100_000):
    """A generated map, subdivided (same geometry, finer tessellation) up to ``min_triangles``.
    Returns ``(trimesh.Trimesh, meta)``."""
    m = generate_map(level, seed, {})
    mesh = trimesh.Trimesh(m.vertices, m.faces, process=False)
    while len(mesh.faces) < min_triangles:
        mesh = mesh.subdivide()
    return mesh, m.meta


def box_rooms_mesh(min_triangles: int = 30_000, seed: int = 0):
    """A reference scene like the one of the facts sheet's renderer table: 40 m x 40 m, a 6 x 6
    grid of box rooms (3 m walls with doorways), floor, ceiling and 60 crates, subdivided up to
    ``min_triangles``. Ray casting on it tells how fast a machine is against that table.
    Returns ``(trimesh.Trimesh, [(x, z), ...] free camera positions)``."""
    import numpy as np

    size, n, wall, height = 40.0, 6, 0.2, 3.0
    room = size / n
    box = trimesh.creation.box
    parts = [box([size, 0.1, size]).apply_translation([size / 2, -0.05, size / 2]),
             box([size, 0.1, size]).apply_translation([size / 2, height + 0.05, size / 2])]
    for i in range(n + 1):  # walls along z at x = i * room and along x at z = i * room, each with a doorway
        for j in range(n):
            a, b = j * room, (j + 1) * room
            for lo, hi in ((a, a + room / 2 - 0.6), (a + room / 2 + 0.6, b)):
                if i in (0, n):  # outer walls have no doorway
                    lo, hi = (a, b) if lo == a else (hi, hi)
                if hi - lo <= 0:
                    continue
                parts.append(box([wall, height, hi - lo]).apply_translation([i * room, height / 2, (lo + hi) / 2]))
                parts.append(box([hi - lo, height, wall]).apply_translation([(lo + hi) / 2, height / 2, i * room]))
    rng = np.random.default_rng(seed)
    centres = [((i + 0.5) * room, (j + 0.5) * room) for i in range(n) for j in range(n)]
    for _ in range(60):
        i, j = rng.integers(n, size=2)
        x, z = i * room + rng.uniform(0.8, 2.0), j * room + rng.uniform(0.8, 2.0)
        parts.append(box([0.6, 1.0, 0.6]).apply_translation([x, 0.5, z]))
    mesh = trimesh.util.concatenate(parts)
    while len(mesh.faces) < min_triangles:
        mesh = mesh.subdivide()
    return mesh, centres
