"""Top-down picture of a map: floor heights as shading, walls, doors, windows, starts."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nbp.errors import NbpError


def floor_heights(scene) -> np.ndarray:
    """``(nz, nx)`` float32 height (metres) of the first surface below the moving plane at each
    free-space cell centre; NaN where there is none or the cell is inside geometry."""
    from nbp.render.raycast import RayCaster

    f = scene.free.frame
    cells = np.argwhere(~scene.free.obstacles)
    xz = f.to_world(cells)
    origins = np.stack([xz[:, 0], np.full(len(xz), scene.camera_y), xz[:, 1]], 1).astype(np.float32)
    dirs = np.tile(np.array([0.0, -1.0, 0.0], dtype=np.float32), (len(xz), 1))
    caster = RayCaster(np.asarray(scene.mesh.vertices), np.asarray(scene.mesh.faces))
    t, _ = caster.intersect(origins, dirs)
    out = np.full(f.shape, np.nan, dtype=np.float32)
    out[cells[:, 0], cells[:, 1]] = np.where(np.isfinite(t), scene.camera_y - t, np.nan)
    return out


def show_map(path: str | Path, out: str | Path, dpi: int = 120, up: str | None = None,
             scale: float | None = None) -> Path:
    """Write a PNG of the scene ``path`` (a folder or a mesh file, read with ``up`` and ``scale``
    over its meta.json's, as :func:`nbp.scenes.scene.load_scene` does) to ``out``; returns ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from nbp.config import CoverageConfig
    from nbp.scenes.generator.level import CHECK_AGENT
    from nbp.scenes.scene import load_scene

    path = Path(path)
    out = Path(out)
    if out.suffix.lower() not in (".png", ".jpg", ".jpeg", ".pdf", ".svg"):
        raise NbpError(f"--out must be an image file (.png, .jpg, .pdf, .svg), got {out}")
    scene = load_scene(path, CHECK_AGENT, CoverageConfig(gt_spacing=1.0, gt_max_points=1000), up=up, scale=scale)
    free = scene.free
    h = floor_heights(scene)
    h[~free.reachable & ~np.isfinite(h)] = np.nan
    # Inside the building only: cells that are reachable or under a floor within the map.
    ext = free.frame.extent()
    nz, nx = free.frame.shape
    fig, ax = plt.subplots(figsize=(max(4.0, 10 * nx / max(nx, nz)), max(4.0, 10 * nz / max(nx, nz))))
    shown = np.where(np.isfinite(h), h - scene.floor_y, np.nan)
    im = ax.imshow(shown, origin="lower", extent=ext, cmap="terrain", interpolation="nearest",
                   vmin=np.nanmin(shown) if np.isfinite(shown).any() else -1,
                   vmax=max(1.0, np.nanmax(shown)) if np.isfinite(shown).any() else 1)
    walls = np.ma.masked_where(~free.obstacles, np.ones(free.frame.shape))
    ax.imshow(walls, origin="lower", extent=ext, cmap="gray_r", vmin=0, vmax=1.2, interpolation="nearest")
    colours = {"door": "tab:orange", "window": "tab:cyan", "open": "tab:purple"}
    for x0, z0, x1, z1, kind in scene.meta.get("openings_xz", []):
        ax.add_patch(Rectangle((x0, z0), x1 - x0, z1 - z0, color=colours.get(kind, "red"), lw=0))
    for kind, c in colours.items():
        ax.plot([], [], "s", color=c, label=kind)
    if scene.reference_start is not None:
        ax.plot(*scene.reference_start, "r*", ms=12, label="reference start")
    for i, (x, z, _) in enumerate(scene.recorded_starts):
        ax.plot(x, z, "o", mfc="none", mec="red", ms=6, label="recorded start poses" if i == 0 else None)
    fig.colorbar(im, ax=ax, fraction=0.03, label="floor height above the start floor (m)")
    meta = scene.meta
    title = f"{path.name}"
    if "floor_space" in meta:
        title += f": {meta['floor_space']:.0f} m2, navigation complexity {meta.get('navigation_complexity', 0):.1f}"
    ax.set_title(title)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.invert_yaxis()  # Z downwards, as in every top-down picture (docs/conventions.md)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=3, fontsize=7, frameon=False)  # off the map
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return out
