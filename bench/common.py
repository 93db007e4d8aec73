"""The fixed benchmark scene shared by the bench scripts."""

from __future__ import annotations

import trimesh

from nbp.scenes.generator.level import generate_map


def bench_mesh(level: str = "normal", seed: int = 3, min_triangles: int = 100_000):
    """A generated map, subdivided (same geometry, finer tessellation) up to ``min_triangles``.
    Returns ``(trimesh.Trimesh, meta)``."""
    m = generate_map(level, seed, {})
    mesh = trimesh.Trimesh(m.vertices, m.faces, process=False)
    while len(mesh.faces) < min_triangles:
        mesh = mesh.subdivide()
    return mesh, m.meta
