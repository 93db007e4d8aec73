"""Finding scenes: the scene paths under a folder, a dataset or a mesh file, and their names.

One rule for every command and the Gym env: a scene is a mesh file or a folder with a ``mesh.*``
file; a dataset is ``<level>/<split>/<map>/mesh.*``.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

from nbp.errors import NbpError, NbpWarning
from nbp.scenes.mesh import MESH_SUFFIXES


def discover_scenes(root: str | Path, split: str | None = None) -> list[Path]:
    """Scene paths under ``root``: a mesh file, a scene folder, or a folder of scene folders
    (a dataset: ``<level>/<split>/<map>/mesh.obj``; ``split`` keeps only that split).

    Symbolic links are followed, but a folder reached twice (a link loop, two links to one
    folder) is one scene, under its first name in sorted order. Mesh files lying beside scene
    folders are no scenes of their own: they are named in a warning."""
    root = Path(root)
    if not root.exists():
        raise NbpError(f"scenes not found: {root}")
    if root.is_file():
        return [root]
    if any((root / f"mesh{s}").exists() for s in MESH_SUFFIXES):
        return [root]
    found, loose, seen, again = [], [], set(), 0
    for d, dirs, files in os.walk(root, followlinks=True):
        real = os.path.realpath(d)
        if real in seen:
            dirs[:] = []
            again += 1
            continue
        seen.add(real)
        # hidden folders are caches (.nbpcache) and the temporaries of a generation or import in progress;
        # sorted: the first name of a folder linked twice does not depend on the file system's order
        dirs[:] = sorted(x for x in dirs if not x.startswith("."))
        meshes = sorted(f for f in files if Path(f).suffix.lower() in MESH_SUFFIXES and not f.startswith("."))
        if any(f.startswith("mesh.") for f in meshes):
            found.append(Path(d))
        else:
            loose.extend(Path(d) / f for f in meshes)
    found.sort()
    loose = [p for p in loose if not any(f in p.parents for f in found)]  # a scene's own parts
    if split is not None and root.name != split:  # a split's own folder is that split
        found = [p for p in found if split in p.relative_to(root).parts]
        loose = [p for p in loose if split in p.relative_to(root).parts]
    if again:
        warnings.warn(f"{root}: {again} folder(s) reached again through symbolic links (a link loop, or two links "
                      "to one folder) are counted once", NbpWarning, stacklevel=2)
    if not found:
        loose = sorted(p for p in root.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
        if loose:
            return loose
        raise NbpError(f"no scenes under {root}" + (f" for split {split!r}" if split else ""))
    if loose:
        warnings.warn(f"{root}: {len(loose)} mesh file(s) beside the scene folders are left out (e.g. "
                      f"{loose[0].relative_to(root)}): in a folder of scene folders, a scene is a folder with a "
                      "mesh.* file; move each mesh into a folder of its own", NbpWarning, stacklevel=2)
    return found


def scene_key(path: Path, root: Path) -> str:
    """A readable unique name for a scene below ``root``."""
    try:
        rel = path.relative_to(root)
    except ValueError:
        rel = Path(path.name)
    name = "__".join(rel.with_suffix("").parts) if rel.parts else path.stem
    return name or path.stem
