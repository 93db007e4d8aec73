"""Small built-in scenes made of boxes, for tests and as a dependency-free demo scene."""

from __future__ import annotations

import numpy as np
import trimesh


def _box(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float) -> trimesh.Trimesh:
    b = trimesh.creation.box(extents=[x1 - x0, y1 - y0, z1 - z0])
    b.apply_translation([(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2])
    return b


def _wall_x(z: float, x0: float, x1: float, gaps: list[tuple[float, float]], h: float, t: float) -> list:
    """A wall along X at ``z`` from ``x0`` to ``x1`` with door gaps ``(a, b)`` in X."""
    pieces, cur = [], x0
    for a, b in sorted(gaps):
        if a > cur:
            pieces.append(_box(cur, a, 0, h, z - t / 2, z + t / 2))
        pieces.append(_box(a, b, 2.2, h, z - t / 2, z + t / 2))  # lintel
        cur = b
    if cur < x1:
        pieces.append(_box(cur, x1, 0, h, z - t / 2, z + t / 2))
    return pieces


def _wall_z(x: float, z0: float, z1: float, gaps: list[tuple[float, float]], h: float, t: float) -> list:
    pieces, cur = [], z0
    for a, b in sorted(gaps):
        if a > cur:
            pieces.append(_box(x - t / 2, x + t / 2, 0, h, cur, a))
        pieces.append(_box(x - t / 2, x + t / 2, 2.2, h, a, b))
        cur = b
    if cur < z1:
        pieces.append(_box(x - t / 2, x + t / 2, 0, h, cur, z1))
    return pieces


def rooms_mesh(size: str = "small") -> tuple[trimesh.Trimesh, dict]:
    """A closed floor plan of box rooms joined by doorways, with a few pillars and crates.

    Doorways are 2.4 m wide so that a 1.5 m pose lattice passes them whatever its offset.

    ``small``: 3 rooms in 12 m x 9 m (tests). ``demo``: 6 rooms in 24 m x 16 m.
    Returns the mesh (Y up, metres, floor at y = 0) and its ``meta`` (reference start).
    """
    h, t = 3.0, 0.2
    if size == "small":
        W, D = 12.0, 9.0
        parts = [_box(-t, W + t, -t, 0, -t, D + t), _box(-t, W + t, h, h + t, -t, D + t)]
        parts += _wall_x(0, 0, W, [], h, t) + _wall_x(D, 0, W, [], h, t)
        parts += _wall_z(0, 0, D, [], h, t) + _wall_z(W, 0, D, [], h, t)
        parts += _wall_z(6.0, 0, D, [(1.2, 3.6)], h, t)  # splits left and right halves
        parts += _wall_x(4.5, 6.0, W, [(8.0, 10.4)], h, t)  # splits the right half
        parts.append(_box(2.5, 3.1, 0, h, 5.5, 6.1))  # pillar
        parts.append(_box(9.8, 10.8, 0, 0.8, 6.5, 7.5))  # crate
        start = [1.5, 0.0, 1.5]
    elif size == "demo":
        W, D = 24.0, 16.0
        parts = [_box(-t, W + t, -t, 0, -t, D + t), _box(-t, W + t, h, h + t, -t, D + t)]
        parts += _wall_x(0, 0, W, [], h, t) + _wall_x(D, 0, W, [], h, t)
        parts += _wall_z(0, 0, D, [], h, t) + _wall_z(W, 0, D, [], h, t)
        parts += _wall_z(8.0, 0, D, [(1.6, 4.0), (10.6, 13.0)], h, t)
        parts += _wall_z(16.0, 0, D, [(5.0, 7.4)], h, t)
        parts += _wall_x(7.0, 0, 8.0, [(3.6, 6.0)], h, t)
        parts += _wall_x(9.0, 16.0, W, [(18.6, 21.0)], h, t)
        parts += _wall_x(6.0, 8.0, 16.0, [], h, t)
        for cx, cz in [(11.0, 10.0), (13.0, 10.0), (11.0, 13.0), (13.0, 13.0)]:  # pillared hall
            parts.append(_box(cx - 0.3, cx + 0.3, 0, h, cz - 0.3, cz + 0.3))
        parts.append(_box(2.0, 3.2, 0, 1.0, 11.0, 12.2))
        parts.append(_box(20.0, 21.0, 0, 0.9, 3.0, 4.0))
        parts.append(_box(18.5, 19.5, 0, 1.2, 12.5, 13.5))
        start = [2.0, 0.0, 2.0]
    else:
        raise ValueError(f"unknown built-in scene {size!r}")
    mesh = trimesh.util.concatenate(parts)
    vertices = np.asarray(mesh.vertices)
    faces = np.asarray(mesh.faces)
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=False), {"start": start, "source": f"builtin:{size}"}
