"""Reading triangle meshes from disk into the world frame (Y up, metres)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import trimesh

from nbp.errors import NbpError

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")


def load_mesh(path: str | Path, up: str = "y", scale: float = 1.0) -> trimesh.Trimesh:
    """Load any mesh trimesh reads as one triangle soup in the world frame.

    ``up`` names the file's gravity axis (``y`` or ``z``); a Z-up file is turned into Y up with
    (x, y, z) -> (x, z, -y). ``scale`` multiplies coordinates into metres.
    Raises :class:`NbpError` for a missing, unreadable, empty or non-finite mesh.
    """
    path = Path(path)
    if not path.exists():
        raise NbpError(f"mesh file not found: {path}")
    if path.is_dir():
        raise NbpError(f"expected a mesh file, got a folder: {path}")
    if up not in ("y", "z"):
        raise NbpError(f"--up must be 'y' or 'z', got {up!r}")
    if not np.isfinite(scale) or scale <= 0:
        raise NbpError(f"--scale must be a positive number, got {scale}")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for broken files
        raise NbpError(f"cannot read mesh {path}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise NbpError(f"mesh {path} has no triangles")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces, dtype=np.int64)
    return mesh_from_arrays(vertices, faces, up=up, scale=scale, name=str(path))


def mesh_from_arrays(vertices: np.ndarray, faces: np.ndarray, up: str = "y", scale: float = 1.0,
                     name: str = "mesh") -> trimesh.Trimesh:
    """Validate ``(V, 3)`` vertices and ``(F, 3)`` faces and return a world-frame mesh."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise NbpError(f"{name}: vertices must be (V, 3) and faces (F, 3)")
    if len(faces) == 0:
        raise NbpError(f"{name} has no triangles")
    if not np.all(np.isfinite(vertices)):
        raise NbpError(f"{name} has NaN or infinite vertex coordinates")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise NbpError(f"{name} has faces that reference missing vertices")
    if up == "z":
        vertices = np.stack([vertices[:, 0], vertices[:, 2], -vertices[:, 1]], axis=1)
    vertices = vertices * scale
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    # Degenerate triangles add nothing to rendering or sampling.
    area = mesh.area_faces
    if not np.any(area > 0):
        raise NbpError(f"{name} has only zero-area triangles")
    if np.any(area <= 0):
        mesh.update_faces(area > 0)
        mesh.remove_unreferenced_vertices()
    return mesh


def mesh_digest(mesh: trimesh.Trimesh) -> str:
    """SHA-256 of the mesh arrays: the cache key of everything derived from the geometry."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()
