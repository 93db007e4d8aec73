"""Reading triangle meshes from disk into the world frame (Y up, metres)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import trimesh

from nbp.errors import NbpError
from nbp.pose import from_z_up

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
    if path.stat().st_size == 0:
        raise NbpError(f"cannot read mesh {path}: the file is empty")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for broken files
        raise NbpError(f"cannot read mesh {path}: {_read_error(exc)}") from None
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
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise NbpError(f"{name} has faces that reference missing vertices")
    if not np.all(np.isfinite(vertices)):
        # Scans often carry junk vertices that no triangle uses: only the used ones must be finite.
        used = np.unique(faces)
        if not np.all(np.isfinite(vertices[used])):
            raise NbpError(f"{name} has triangles with NaN or infinite vertex coordinates")
        faces = np.searchsorted(used, faces)
        vertices = vertices[used]
    if up == "z":
        vertices = from_z_up(vertices)
    vertices = vertices * scale
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    # Degenerate triangles add nothing to rendering or sampling.
    area = mesh.area_faces
    if not np.any(area > 0):
        raise NbpError(f"{name} has only zero-area triangles")
    keep = area > 0
    # A triangle given twice (same corners, either winding) is one surface: counted twice it would
    # weigh double in the ground truth.
    _, corner = np.unique(mesh.vertices.round(9) + 0.0, axis=0, return_inverse=True)  # + 0.0: no -0.0
    _, first = np.unique(np.sort(corner.reshape(-1)[mesh.faces], axis=1), axis=0, return_index=True)
    unique = np.zeros(len(faces), dtype=bool)
    unique[first] = True
    keep &= unique
    if not np.all(keep):
        mesh.update_faces(keep)
        mesh.remove_unreferenced_vertices()
    return mesh


def _read_error(exc: Exception) -> str:
    """What a reader's exception says about the file, in one line."""
    if isinstance(exc, KeyError):  # trimesh's glTF reader: a buffer or accessor it cannot find
        return f"a part the file refers to is missing ({exc.args[0] if exc.args else exc})"
    if isinstance(exc, FileNotFoundError):
        return f"a file it refers to is missing ({exc.filename or exc})"
    if isinstance(exc, IndexError):
        return f"the file is malformed or truncated (a face or accessor points past its data: {exc})"
    text = str(exc).splitlines()[0] if str(exc) else ""
    return text or type(exc).__name__


def mesh_digest(mesh: trimesh.Trimesh) -> str:
    """SHA-256 of the mesh arrays: the cache key of everything derived from the geometry."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()
