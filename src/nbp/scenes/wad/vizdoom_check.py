"""Cross-check of the imported geometry against the Doom engine: ViZDoom's depth buffer versus our
ray caster's z-depth at the same poses.

Conventions matched (see docs/wad-import.md):

- Pose: the player-1 start of a copy of the map whose THINGS lump is rewritten to each pose (an
  exact position and angle; the engine's own turning is not exact). The eye is at the player's
  feet plus ``VIEW_HEIGHT`` (41 units standing), read back from the engine.
- Field of view: 90 degrees across the width at a 4:3 resolution (320x240); the engine's pixels
  are 1.2 times taller than wide (Doom's 320x200 look stretched to 4:3), so ours renders 320x200
  square pixels with the same horizontal FOV and repeats rows to 240.
- Depth: ViZDoom's 8-bit buffer is linear in z-depth but in its own unit; we fit one affine map
  ``units = gain * level + offset`` over all poses together (two scalars for the whole run, so it
  cannot absorb a geometric error) and report it. Saturated pixels (255: too far) are skipped.
- Doors stay shut in the engine, so the map is converted with ``open_doors=False``; the sky is
  drawn at infinity by the engine, so the sky caps are left out (``sky_caps=False``) and sky
  pixels (no hit in our render) are not compared.

Sprites (lamps, barrels, items) are not geometry and show up as disagreement; monsters are
removed with ``-nomonsters``.
"""

from __future__ import annotations

import math
import os
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nbp.errors import NbpError
from nbp.scenes.wad.importer import convert_map
from nbp.scenes.wad.reader import WadFile, open_wad, texture_heights

WIDTH, HEIGHT = 320, 240
PIXEL_ASPECT = 1.2
HFOV_DEG = 90.0


@dataclass
class DepthComparison:
    """Agreement between ViZDoom and our depth, pooled over poses (Doom units unless stated)."""

    map: str
    poses: list[tuple[float, float, float]]  # Doom (x, y, angle degrees)
    gain: float  # Doom units per depth-buffer level
    offset: float  # Doom units
    agreement: float  # fraction of compared pixels with |difference| <= tolerance
    per_pose: list[float]
    median_abs_error: float  # Doom units
    compared_pixels: int
    tolerance: float
    vizdoom_version: str
    images: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list, repr=False)


class VizdoomUnavailable(NbpError):
    """ViZDoom is installed but its engine would not start here (no display libraries, ...)."""


def vizdoom_available() -> str | None:
    """None when vizdoom imports, else the reason."""
    try:
        import vizdoom  # noqa: F401
    except Exception as exc:  # ImportError, or a missing system library
        return str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return None


def _pwad_with_start(wad: WadFile, map_name: str, x: float, y: float, angle: float) -> bytes:
    """A PWAD holding one classic map with the player-1 start moved to (x, y, angle)."""
    entry = next((m for m in wad.maps if m.name == map_name), None)
    if entry is None or entry.fmt != "doom":
        raise NbpError(f"{map_name}: the ViZDoom check needs a classic Doom-format map")
    lumps = [(map_name, b"")]
    for name, lump in entry.lumps.items():
        data = bytearray(wad.read(lump))
        if name == "THINGS":
            for i in range(0, len(data) - 9, 10):
                if struct.unpack_from("<H", data, i + 6)[0] == 1:
                    struct.pack_into("<hhH", data, i, int(round(x)), int(round(y)), int(round(angle)) % 360)
                    break
        lumps.append((name, bytes(data)))
    body = b"".join(d for _, d in lumps)
    out = bytearray(b"PWAD" + struct.pack("<II", len(lumps), 12 + len(body)))
    out += body
    ofs = 12
    for name, d in lumps:
        out += struct.pack("<II8s", ofs, len(d), name.encode()[:8])
        ofs += len(d)
    return bytes(out)


def _vizdoom_depth(iwad: Path, pwad: Path, map_name: str):
    import vizdoom as vzd

    g = vzd.DoomGame()
    g.set_doom_game_path(str(iwad))
    g.set_doom_scenario_path(str(pwad))
    g.set_doom_map(map_name)
    # The engine writes its ini file; keep it out of the working directory.
    g.set_doom_config_path(str(pwad.parent / "_vizdoom.ini"))
    g.set_screen_resolution(vzd.ScreenResolution.RES_320X240)
    g.set_screen_format(vzd.ScreenFormat.GRAY8)
    g.set_depth_buffer_enabled(True)
    g.set_window_visible(False)
    g.set_sound_enabled(False)
    for what in ("hud", "weapon", "crosshair", "decals", "particles", "effects_sprites", "messages", "corpses",
                 "screen_flashes"):
        getattr(g, "set_render_" + what)(False)
    gv = vzd.GameVariable
    g.set_available_game_variables([gv.POSITION_X, gv.POSITION_Y, gv.POSITION_Z, gv.ANGLE, gv.VIEW_HEIGHT])
    g.set_available_buttons([vzd.Button.ATTACK])
    g.add_game_args("-nomonsters")
    g.set_mode(vzd.Mode.PLAYER)
    try:
        try:
            g.init()
        except Exception as exc:  # vizdoom raises its own exception types for a failed start
            raise VizdoomUnavailable(f"ViZDoom did not start: {str(exc).splitlines()[0] if str(exc) else exc!r}") from None
        g.new_episode()
        g.make_action([0.0], 2)  # let the first tics run (view height settles)
        s = g.get_state()
        return np.array(s.depth_buffer, dtype=np.float64), np.array(s.game_variables, dtype=np.float64)
    finally:
        g.close()


def compare_depth(iwad_path: str | Path, map_name: str, n_poses: int = 4, seed: int = 0,
                  tolerance: float = 16.0, units_per_metre: float = 32.0,
                  poses: list[tuple[float, float, float]] | None = None) -> DepthComparison:
    """Render ViZDoom's depth and ours at ``n_poses`` poses of ``map_name`` and compare them.

    Poses default to the player-1 start plus points of the largest sectors (tall enough to stand
    in, never door sectors), headings drawn with ``seed``. ``tolerance`` in Doom units (16 = half
    a metre at 32 units per metre; one depth level is about 7 units).
    """
    import vizdoom as vzd

    from nbp.config import CameraConfig
    from nbp.pose import camera_to_world
    from nbp.render.raycast import RayCaster

    iwad_path = Path(iwad_path)
    wad = open_wad(iwad_path)
    entry = next((m for m in wad.maps if m.name == map_name.upper()), None)
    if entry is None:
        raise NbpError(f"{iwad_path.name} has no map {map_name}")
    im = convert_map(wad, entry, units_per_metre, texture_heights([wad]), open_doors=False, sky_caps=False)
    if poses is None:
        poses = _default_poses(im, n_poses, seed)
    rc = RayCaster(im.vertices, im.faces)
    h_sq = int(round(HEIGHT / PIXEL_ASPECT))
    cam = CameraConfig(width=WIDTH, height=h_sq, vfov_deg=None, hfov_deg=HFOV_DEG, max_range=1e6)
    rows = np.minimum(((np.arange(HEIGHT) + 0.5) * h_sq / HEIGHT).astype(np.int64), h_sq - 1)
    pairs = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, (x, y, ang) in enumerate(poses):
            pwad = Path(tmp) / f"pose{k}.wad"
            pwad.write_bytes(_pwad_with_start(wad, entry.name, x, y, ang))
            vz, gvars = _vizdoom_depth(iwad_path, pwad, entry.name)
            px, py, pz, pang, vh = gvars
            pos = np.array([px, pz + vh, -py]) / units_per_metre
            ours = rc.render(camera_to_world(pos, math.radians(-pang)), cam)[rows] * units_per_metre
            pairs.append((vz, ours))
    levels = np.concatenate([v.ravel() for v, _ in pairs])
    ours_all = np.concatenate([o.ravel() for _, o in pairs])
    ok = np.isfinite(ours_all) & (levels > 0) & (levels < 255)
    if ok.sum() < 100:
        raise NbpError("too few comparable pixels between ViZDoom and our render")
    gain, offset = _robust_affine(levels[ok], ours_all[ok])
    per_pose = []
    for vz, ours in pairs:
        m = np.isfinite(ours) & (vz > 0) & (vz < 255)
        per_pose.append(float(np.mean(np.abs(gain * vz[m] + offset - ours[m]) <= tolerance)) if m.any() else 0.0)
    err = np.abs(gain * levels[ok] + offset - ours_all[ok])
    return DepthComparison(map=entry.name, poses=[tuple(map(float, p)) for p in poses], gain=float(gain),
                           offset=float(offset), agreement=float(np.mean(err <= tolerance)), per_pose=per_pose,
                           median_abs_error=float(np.median(err)), compared_pixels=int(ok.sum()),
                           tolerance=float(tolerance), vizdoom_version=str(getattr(vzd, "__version__", "?")),
                           images=pairs)


def _robust_affine(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """y = a x + b: started from the median ratio (robust to sprites and other outliers), then
    least squares on the points within max(3 median residuals, 16) of the current line."""
    a, b = float(np.median(y / np.maximum(x, 1e-9))), 0.0
    for _ in range(6):
        r = np.abs(a * x + b - y)
        keep = r <= max(3 * float(np.median(r)), 16.0)
        if keep.sum() < 2:
            break
        a, b = np.polyfit(x[keep], y[keep], 1)
    return float(a), float(b)


def _default_poses(im, n: int, seed: int) -> list[tuple[float, float, float]]:
    """The player-1 start, then the interior points of the largest sectors that a player fits in
    (at least 64 units of headroom, 32 units from every line), headings multiples of 45 degrees."""
    import shapely

    rng = np.random.default_rng(seed)
    sx, sy, sa = im.meta["doom_start"]
    out = [(sx, sy, sa)]
    md = im.mapdata
    cands = []
    for s, sh in im.shapes.items():
        if md.ceil[s] - md.floor[s] < 64:
            continue
        for poly in sh.polygons:
            inner = poly.buffer(-32)
            if not inner.is_empty and inner.area > 128 * 128:
                cands.append((poly.area, inner))
    cands.sort(key=lambda c: -c[0])
    for _, inner in cands[: max(0, n - 1)]:
        p = shapely.get_parts(inner)[0].representative_point()
        out.append((float(round(p.x)), float(round(p.y)), float(rng.integers(0, 8) * 45)))
    return out[:n]


def save_figure(result: DepthComparison, path: str | Path) -> None:
    """Side-by-side ViZDoom / ours / difference images for every pose (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(result.images)
    fig, axes = plt.subplots(n, 3, figsize=(12, 3 * n), squeeze=False)
    for k, (vz, ours) in enumerate(result.images):
        conv = result.gain * vz + result.offset
        conv[(vz <= 0) | (vz >= 255)] = np.nan
        vmax = np.nanpercentile(ours, 95)
        axes[k, 0].imshow(conv, vmin=0, vmax=vmax)
        axes[k, 0].set_title(f"ViZDoom, pose {k}")
        axes[k, 1].imshow(ours, vmin=0, vmax=vmax)
        axes[k, 1].set_title(f"nbp RayCaster ({100 * result.per_pose[k]:.1f}% agree)")
        axes[k, 2].imshow(conv - ours, vmin=-64, vmax=64, cmap="bwr")
        axes[k, 2].set_title("difference (units, +-64)")
        for a in axes[k]:
            a.set_axis_off()
    fig.tight_layout()
    os.makedirs(Path(path).parent, exist_ok=True)
    fig.savefig(path, dpi=60)
    plt.close(fig)
