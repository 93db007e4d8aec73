"""A scene: the mesh plus what is derived from it once and cached (ground-truth surface points,
bounds, free space of the moving plane), and its start poses.

A scene on disk is a mesh file, optionally with ``meta.json`` beside it. Keys of ``meta.json``
that are read here: ``start`` (``[x, floor_y, z]`` in metres: the reference start; the moving plane
is ``camera_height`` above ``floor_y``), ``start_poses`` (a list of ``[x, z, heading]``), ``up`` and
``scale``. Everything else in it is kept in :attr:`Scene.meta`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
import warnings

import numpy as np
import trimesh

from nbp.config import AgentConfig, CoverageConfig
from nbp.errors import NbpError, NbpWarning
from nbp.pose import Pose
from nbp.render.raycast import RayCaster
from nbp.grid import GridFrame
from nbp.scenes.freespace import FreeSpace, compute_free_space
from nbp.scenes.mesh import MESH_SUFFIXES, load_mesh, mesh_digest
from nbp.scenes.navigation import LatticeReach, lattice_reach
from nbp.scenes.visibility import visible_ground_truth, walkable_floor

CACHE_VERSION = 1


@dataclass
class Scene:
    """A loaded scene. Arrays: ``gt_points`` ``(N, 3)`` float32 metres; ``bounds`` ``(2, 3)``."""

    name: str
    mesh: trimesh.Trimesh
    gt_points: np.ndarray
    free: FreeSpace
    floor_y: float
    camera_y: float
    recorded_starts: list[tuple[float, float, int]] = field(default_factory=list)
    reference_start: tuple[float, float] | None = None
    meta: dict = field(default_factory=dict)
    path: Path | None = None
    # the agent settings the free space and camera height were derived for (AgentConfig field -> value)
    agent_shape: dict = field(default_factory=dict)
    # points sampled on the whole mesh when ``gt_points`` keeps only the visible ones (coverage.gt_visible), else None
    gt_sampled: int | None = None
    # lattice_reach's latest results (at most LATTICE_REACHES_KEPT), latest last, and the move steps
    # whose low share was warned about
    _lattice_reaches: list = field(default_factory=list, repr=False, compare=False)
    _lattice_warned: set = field(default_factory=set, repr=False, compare=False)

    @property
    def gt_visible_share(self) -> float | None:
        """The share of the mesh's sampled ground-truth points that ``gt_points`` keeps (those the
        reachable free space sees), or None when the ground truth is the whole mesh's."""
        return None if self.gt_sampled is None else len(self.gt_points) / max(self.gt_sampled, 1)

    def describe_ground_truth(self) -> str:
        """One line on the ground truth, e.g. for ``nbp explore``: its points and what they cover."""
        if self.gt_sampled is None:
            return f"ground truth: {len(self.gt_points):,} points on the whole mesh"
        return (f"ground truth: {len(self.gt_points):,} points, the {100 * self.gt_visible_share:.1f} % of the "
                f"mesh's {self.gt_sampled:,} that the reachable free space sees (coverage.gt_visible)")

    def check_agent(self, agent: AgentConfig) -> None:
        """Raise ``NbpError`` when ``agent``'s body or camera height differ from those the scene
        was loaded for: its free space and camera plane would be another agent's."""
        differ = [f"{k} {v:g} (config: {getattr(agent, k):g})" for k, v in self.agent_shape.items()
                  if abs(getattr(agent, k) - v) > 1e-9]
        if differ:
            raise NbpError(f"scene {self.name} was loaded for another agent ({', '.join(differ)} m): load it with "
                           "the config's agent, load_scene(path, config.agent, config.coverage)")

    @property
    def bounds(self) -> np.ndarray:
        return np.asarray(self.mesh.bounds, dtype=np.float64)

    def start_poses(self, n: int, seed: int, n_headings: int = 8, move_step: float = 1.5,
                    recorded: bool = True) -> list[Pose]:
        """``n`` start poses: the recorded ones first, then ones sampled on reachable cells with
        ``seed``. Every sampled start has at least one allowed move. A recorded start on the free
        space without one (a closet, a teleporter box of a Doom map) is skipped and a sampled one
        takes its place; one off the free space is kept, and refused when an episode starts there
        (a mistake in the scene's data, not a property of the map). Same seed, same poses.
        ``recorded=False``: sampled ones only."""
        poses = []
        for x, z, h in (self.recorded_starts if recorded else []):
            xz = np.array([x, z])
            if len(poses) < n and (self.has_room(xz, move_step) or not self.free.is_free(xz[None])[0]):
                poses.append(Pose(x, self.camera_y, z, int(h) % n_headings, n_headings))
        rng = np.random.default_rng(seed)
        cells = np.argwhere(self.free.reachable)
        if len(cells) == 0:
            raise NbpError(f"scene {self.name} has no reachable free space")
        order = rng.permutation(len(cells))
        # A move whose end is off the free space is never free: one vectorised look at the four ends of
        # every cell spares the segment checks of most cells when moves are long (or longer than the scene).
        world = self.free.frame.to_world(cells)
        steps = np.array([[move_step, 0], [-move_step, 0], [0, move_step], [0, -move_step]])
        some_end_free = self.free.is_free(world[:, None, :] + steps[None]).any(axis=1)
        for i in order:
            if len(poses) >= n:
                break
            xz = self.free.frame.to_world(cells[i])
            if some_end_free[i] and self.has_room(xz, move_step):
                poses.append(Pose(float(xz[0]), self.camera_y, float(xz[1]), int(rng.integers(n_headings)), n_headings))
        if not poses:
            raise NbpError(f"scene {self.name}: no start pose with room to move found")
        if len(poses) < n:
            raise NbpError(f"scene {self.name}: only {len(poses)} start poses with room to move, {n} asked for")
        return poses

    def lattice_reach(self, anchor_xz: np.ndarray, move_step: float = 1.5) -> LatticeReach:
        """What the lattice of spacing ``move_step`` metres through world ``anchor_xz`` ``(2,)`` reaches
        of the reachable floor (:func:`nbp.scenes.navigation.lattice_reach`), computed once for each
        lattice and part of it: an anchor that is a reached node of an earlier result gets that one."""
        for reach in reversed(self._lattice_reaches):
            if reach.holds(anchor_xz, move_step):
                return reach
        reach = lattice_reach(self.free, (float(anchor_xz[0]), float(anchor_xz[1])), move_step)
        self._lattice_reaches.append(reach)
        # starts sampled off one another's lattice (a Gym env's resets) each make one: keep the latest
        del self._lattice_reaches[:-LATTICE_REACHES_KEPT]
        return reach

    def known_lattice_reach(self, anchor_xz: np.ndarray) -> LatticeReach | None:
        """The latest :meth:`lattice_reach` result that holds world ``anchor_xz`` ``(2,)`` as a reached
        node, of any move step (an episode's, for its picture), or None."""
        return next((r for r in reversed(self._lattice_reaches) if r.holds(anchor_xz, r.step)), None)

    def check_lattice_reach(self, anchor_xz: np.ndarray, agent: AgentConfig) -> float | None:
        """Warn (``NbpWarning``, one line, once per scene and move step) when the lattice through
        world ``anchor_xz`` ``(2,)`` (an episode's start) reaches less than ``agent.lattice_reach_warn``
        of the reachable floor: doorways and passages that no lattice line crosses are walls to the
        agent. Returns the share, or None when the check is off (``lattice_reach_warn`` 0)."""
        if agent.lattice_reach_warn <= 0:
            return None
        reach = self.lattice_reach(anchor_xz, agent.move_step)
        if reach.share < agent.lattice_reach_warn and agent.move_step not in self._lattice_warned:
            self._lattice_warned.add(agent.move_step)
            remedy = f"a smaller move step passes them (--set agent.move_step={agent.move_step / 2:g})"
            recorded = [xz for xz in (np.array(s[:2]) for s in self.recorded_starts) if self.free.is_free(xz[None])[0]]
            other = self.lattice_reach(recorded[0], agent.move_step) if recorded else None
            if other is not None and other.share > reach.share:  # a generated map's doors lie on its starts' lattice
                remedy += (f", and the lattice of the scene's recorded start ({recorded[0][0]:.2f}, "
                           f"{recorded[0][1]:.2f}) reaches {100 * other.share:.0f} %")
            warnings.warn(
                f"scene {self.name}: the {agent.move_step:g} m lattice through the start ({anchor_xz[0]:.2f}, "
                f"{anchor_xz[1]:.2f}) reaches {100 * reach.share:.0f} % of the reachable floor (below "
                f"agent.lattice_reach_warn = {agent.lattice_reach_warn:g}): doorways or passages that no lattice "
                f"line crosses are walls to the agent; {remedy}", NbpWarning, stacklevel=3)
        return reach.share

    def has_room(self, xz: np.ndarray, move_step: float = 1.5) -> bool:
        """Whether the body at world ``xz`` ``(2,)`` can make at least one move of ``move_step`` metres."""
        steps = np.array([[move_step, 0], [-move_step, 0], [0, move_step], [0, -move_step]])
        return any(self.free.segment_free(xz, xz + d) for d in steps)


def find_mesh(path: Path) -> Path:
    """A scene path may be the mesh itself or a folder holding one mesh (``mesh.*`` first)."""
    if path.is_dir():
        for suffix in MESH_SUFFIXES:
            if (path / f"mesh{suffix}").exists():
                return path / f"mesh{suffix}"
        found = sorted(p for p in path.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
        if not found:
            raise NbpError(f"no mesh file ({', '.join(MESH_SUFFIXES)}) in folder {path}")
        return found[0]
    if not path.exists():
        raise NbpError(f"scene not found: {path}")
    return path


def _numbers(value, n: int) -> bool:
    """Whether ``value`` is a list of ``n`` finite numbers."""
    return (isinstance(value, (list, tuple)) and len(value) == n
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in value))


def read_meta(mesh_path: Path) -> dict:
    """``meta.json`` beside the mesh (``{}`` without one), with the keys read here checked."""
    meta_path = mesh_path.parent / "meta.json"
    if not meta_path.exists():
        return {}
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise NbpError(f"cannot read {meta_path}: {exc}") from None
    if not isinstance(meta, dict):
        raise NbpError(f"{meta_path} must hold a JSON object, got a {type(meta).__name__}")

    def bad(key: str, what: str):
        return NbpError(f"{meta_path}: {key!r} must be {what}, got {meta[key]!r}")

    if "scale" in meta and not (_numbers([meta["scale"]], 1) and meta["scale"] > 0):
        raise bad("scale", "a positive number")
    if "up" in meta and meta["up"] not in ("y", "z"):
        raise bad("up", "'y' or 'z'")
    if meta.get("start") is not None and not _numbers(meta["start"], 3):
        raise bad("start", "[x, floor_y, z] in metres")
    if "start_poses" in meta and not (isinstance(meta["start_poses"], list)
                                      and all(_numbers(s, 3) for s in meta["start_poses"])):
        raise bad("start_poses", "a list of [x, z, heading]")
    return meta


def load_scene(path: str | Path, agent: AgentConfig | None = None, coverage: CoverageConfig | None = None,
               up: str | None = None, scale: float | None = None, use_cache: bool = True) -> Scene:
    """Load a scene from a mesh file or scene folder; derived data is cached next to the mesh."""
    agent = agent or AgentConfig()
    coverage = coverage or CoverageConfig()
    mesh_path, meta, mesh = read_scene_mesh(path, up, scale)
    return build_scene(mesh, agent, coverage, meta=meta, name=mesh_path.parent.name if mesh_path.stem == "mesh"
                       else mesh_path.stem, cache_dir=_cache_dir(mesh_path) if use_cache else None, path=mesh_path)


def read_scene_mesh(path: str | Path, up: str | None = None,
                    scale: float | None = None) -> tuple[Path, dict, trimesh.Trimesh]:
    """``(mesh file, meta.json, mesh)`` of a mesh file or scene folder, with the up axis and scale
    of its meta.json unless given; warns when a mesh read Y up looks Z up."""
    mesh_path = find_mesh(Path(path))
    meta = read_meta(mesh_path)
    mesh = load_mesh(mesh_path, up=up or meta.get("up", "y"),
                     scale=float(meta.get("scale", 1.0)) if scale is None else scale)
    if up is None and "up" not in meta:
        _warn_if_z_up(mesh, mesh_path)
    return mesh_path, meta, mesh


def _warn_if_z_up(mesh: trimesh.Trimesh, path: Path) -> None:
    """Warn when a mesh read Y up looks Z up: in a building, floors and ceilings (normals along the
    up axis) outweigh the walls facing any one horizontal direction, so far more surface facing
    +-Z than +-Y means Z is up. Generated and Doom levels have 0.5-0.9 times the area, a Z-up room
    read Y up about 2. A long corridor or a room scanned without its ceiling can reach 1.5-1.9
    the right way up: only a mesh more than ``Z_UP_MIN_HEIGHT`` tall along Y (a storey is less;
    a building's plan read as its height is more) is warned about."""
    normals, areas = mesh.face_normals, mesh.area_faces
    facing_y = areas[np.abs(normals[:, 1]) > 0.9].sum()
    facing_z = areas[np.abs(normals[:, 2]) > 0.9].sum()
    if facing_z > Z_UP_HINT * facing_y and mesh.extents[1] > Z_UP_MIN_HEIGHT:
        warnings.warn(f"{path}: {facing_z / max(facing_y, 1e-12):.1f} times more surface faces +-Z than +-Y: "
                      "a Z-up mesh read as Y up? (--up z, or \"up\": \"z\" in meta.json)", NbpWarning, stacklevel=3)


#: :func:`_warn_if_z_up` warns above this ratio of +-Z-facing to +-Y-facing surface area, for a
#: mesh taller than ``Z_UP_MIN_HEIGHT`` metres along Y.
Z_UP_HINT = 1.4
Z_UP_MIN_HEIGHT = 4.0


def build_scene(mesh: trimesh.Trimesh, agent: AgentConfig, coverage: CoverageConfig, meta: dict | None = None,
                name: str = "scene", cache_dir: Path | None = None, path: Path | None = None) -> Scene:
    """Derive ground truth and free space for an in-memory mesh (cached in ``cache_dir`` if given).

    The floor is ``meta``'s ``start`` floor, else the mesh's walkable floor (:func:`floor_height`);
    the ground truth is the mesh's surface samples, only those the reachable free space sees when
    :func:`gt_visible_on` (``coverage.gt_visible``)."""
    meta = dict(meta or {})
    start = meta.get("start")
    if start is not None and not _numbers(start, 3):
        raise NbpError(f"scene {name}: meta 'start' must be [x, floor_y, z]")
    check_size(mesh, coverage, name)
    caster = _LazyCaster(mesh)
    if start is not None:
        floor_y = float(start[1])
        start_xz = np.array([start[0], start[2]], dtype=np.float64)
    else:
        floor_y = floor_height(mesh, agent.camera_height + agent.body_above, caster.get())
        start_xz = None
    camera_y = floor_y + agent.camera_height
    visible = gt_visible_on(coverage, meta)
    settings = {
        "v": CACHE_VERSION, "mesh": mesh_digest(mesh), "gt_spacing": coverage.gt_spacing,
        "gt_max_points": coverage.gt_max_points, "gt_seed": coverage.gt_seed, "camera_y": camera_y,
        "start": None if start_xz is None else start_xz.tolist(), "radius": agent.body_radius,
        "below": agent.body_below, "above": agent.body_above, "cell": agent.grid_cell,
    }
    if visible:  # only then: the entries of whole-mesh ground truth keep the keys they had before the filter
        settings["gt_visible"] = [coverage.gt_visible_spacing, coverage.gt_visible_nearest,
                                  coverage.gt_visible_random, coverage.gt_visible_tol]
    key = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:24]
    cached = _read_cache(cache_dir, key) if cache_dir else None
    if cached is None:
        gt_points = sample_surface_points(mesh, coverage.gt_spacing, coverage.gt_max_points, coverage.gt_seed)
        try:
            free = compute_free_space(mesh, camera_y, agent.body_radius, agent.body_below, agent.body_above,
                                      agent.grid_cell, start_xz)
        except NbpError as exc:
            if start_xz is not None:
                raise
            raise NbpError(f"{exc} (floor taken at y = {floor_y:.2f} m, the mesh's walkable floor; a 'start' "
                           "[x, floor_y, z] in meta.json sets it)") from None
        gt_sampled = None
        if visible:
            gt_sampled = len(gt_points)
            gt_points = visible_ground_truth(gt_points, free, coverage, caster.get())
        if cache_dir:
            _write_cache(cache_dir, key, gt_points, free, gt_sampled)
    else:
        gt_points, free, gt_sampled = cached
    recorded = [_snap_start(free, (float(s[0]), float(s[1])), int(s[2])) for s in meta.get("start_poses", [])]
    return Scene(name=name, mesh=mesh, gt_points=gt_points, free=free, floor_y=floor_y, camera_y=camera_y,
                 recorded_starts=recorded, reference_start=None if start_xz is None else tuple(start_xz),
                 meta=meta, path=path, agent_shape={k: float(getattr(agent, k)) for k in AGENT_SHAPE},
                 gt_sampled=gt_sampled)


class _LazyCaster:
    """A :class:`RayCaster` of ``mesh``, built on first use (a cached scene with a recorded start
    casts no ray)."""

    def __init__(self, mesh: trimesh.Trimesh):
        self._mesh, self._caster = mesh, None

    def get(self) -> RayCaster:
        if self._caster is None:
            self._caster = RayCaster(self._mesh.vertices, self._mesh.faces)
        return self._caster


def is_generated_or_imported(meta: dict) -> bool:
    """Whether ``meta`` (a scene's meta.json) is that of a map nbp made: generated (``source``
    ``"nbp-generator-v..."``), built in (``"builtin:..."``) or imported from a WAD
    (``source`` ``{"wad": ...}``)."""
    source = meta.get("source")
    if isinstance(source, str):
        return source.startswith(("nbp-generator", "builtin:"))
    return isinstance(source, dict) and "wad" in source


def gt_visible_on(coverage: CoverageConfig, meta: dict) -> bool:
    """Whether the ground truth keeps only the visible surface: ``coverage.gt_visible`` "on", or
    "auto" for a scene that is not a generated, built-in or imported map (:func:`is_generated_or_imported`:
    those keep the numbers they were published with; their outer faces are few and far from the agent)."""
    if coverage.gt_visible == "auto":
        return not is_generated_or_imported(meta)
    return coverage.gt_visible == "on"


#: The AgentConfig fields a scene's free space and camera plane are derived from.
AGENT_SHAPE = ("camera_height", "body_radius", "body_below", "body_above", "grid_cell")


#: A recorded start that is not free in this scene's free space moves to the nearest free cell within this
#: distance (metres). Starts are recorded on the generator's coarser check grid, so a start exactly one body
#: radius from a wall can fall a cell inside the margin at a finer ``grid_cell``.
START_SNAP = 0.15


def _snap_start(free: FreeSpace, xz: tuple[float, float], heading: int) -> tuple[float, float, int]:
    """A recorded start, moved onto the free space if it misses it by at most ``START_SNAP``;
    a start farther off is kept and refused with a clear error when an episode starts there."""
    snapped = free.nearest_free(np.asarray(xz), START_SNAP)
    if snapped is None:
        return (xz[0], xz[1], heading)
    return (float(snapped[0]), float(snapped[1]), heading)


#: The floor of a mesh without a recorded start and without a horizontal surface with headroom: the
#: lowest height below which at least this share of the surface area lies (each triangle counted at
#: its lowest corner), so that a speck of scan noise under the floor does not put the agent below the scene.
FLOOR_AREA_SHARE = 1e-4

#: Lattice reach results a scene keeps (each holds a bool image of its free-space grid).
LATTICE_REACHES_KEPT = 8

#: More ground-truth points than this is a mistake (a mesh in millimetres read as metres), not a scene.
MAX_GT_POINTS = 50_000_000


def floor_height(mesh: trimesh.Trimesh, headroom: float = 1.95, caster: RayCaster | None = None) -> float:
    """The floor height (metres, world y) of a mesh without a recorded start: the walkable floor,
    the lowest large horizontal surface with ``headroom`` metres free above it (the top of a floor
    slab, not its underside; :func:`nbp.scenes.visibility.walkable_floor`, ray cast with ``caster``,
    by default one built here); for a mesh without one, the lowest height (``FLOOR_AREA_SHARE``)."""
    if caster is None:
        caster = RayCaster(mesh.vertices, mesh.faces)
    walkable = walkable_floor(caster, mesh.vertices, mesh.faces, headroom)
    if walkable is not None:
        return walkable
    low = mesh.vertices[:, 1][mesh.faces].min(axis=1)
    order = np.argsort(low, kind="stable")
    area = np.cumsum(mesh.area_faces[order])
    i = int(np.searchsorted(area, FLOOR_AREA_SHARE * area[-1]))
    return float(low[order[min(i, len(order) - 1)]])


def check_size(mesh: trimesh.Trimesh, coverage: CoverageConfig, name: str) -> None:
    """Refuse, before any work, a mesh whose size or place the simulator cannot handle."""
    from nbp.mapping.reconstruction import coordinate_limit

    reach = float(np.abs(mesh.bounds).max())
    limit = coordinate_limit(coverage.recon_voxel)
    across = float(np.ptp(mesh.bounds, axis=0).max())
    if across / 2 > limit:  # even centred it would not fit: its size (or units) is the problem, not its place
        raise NbpError(f"scene {name}: the mesh is {across:.3g} m across, more than the {2 * limit:.0f} m the "
                       f"reconstruction indexes at coverage.recon_voxel = {coverage.recon_voxel} m: is it in "
                       "millimetres or centimetres (--scale 0.001 or 0.01)? Otherwise raise coverage.recon_voxel")
    if reach > limit:
        raise NbpError(f"scene {name}: the mesh reaches {reach:.0f} m from the origin, beyond the +-{limit:.0f} m "
                       f"the reconstruction indexes at coverage.recon_voxel = {coverage.recon_voxel} m: move it "
                       "near the origin first (e.g. trimesh's mesh.apply_translation(-mesh.bounds.mean(axis=0)))")
    count = mesh.area / coverage.gt_spacing / coverage.gt_spacing  # not spacing**2: 1e300 squared overflows
    if coverage.gt_max_points is not None:
        count = min(count, coverage.gt_max_points)
    if count > MAX_GT_POINTS:
        raise NbpError(f"scene {name}: {mesh.area:.3g} m^2 of surface ({np.ptp(mesh.bounds, axis=0).max():.3g} m "
                       f"across) needs {count:.2g} ground-truth points at coverage.gt_spacing = "
                       f"{coverage.gt_spacing} m (at most {MAX_GT_POINTS:.0e}): is the mesh in millimetres or "
                       "centimetres (--scale 0.001 or 0.01)? Otherwise set coverage.gt_max_points")


def sample_surface_points(mesh: trimesh.Trimesh, spacing: float, max_points: int | None, seed: int) -> np.ndarray:
    """Area-weighted surface samples, one per ``spacing``^2 of area: ``(N, 3)`` float32."""
    count = max(1, int(round(mesh.area / spacing / spacing)))
    if max_points is not None:
        count = min(count, int(max_points))
    points, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.ascontiguousarray(points, dtype=np.float32)


def _user_cache_dir() -> Path:
    """The cache folder of the user (``$NBP_CACHE``, else ``~/.cache/nbp``): for scenes whose own
    folder cannot hold a cache. Entries are keyed by the mesh's content, so scenes share it safely."""
    return Path(os.environ.get("NBP_CACHE", Path.home() / ".cache" / "nbp"))


def _cache_dir(mesh_path: Path) -> Path | None:
    """Where a scene's derived data is cached: ``.nbpcache`` beside the mesh, else the user's cache
    folder, else nowhere (``None``: it is computed each time; the cache is only a saving)."""
    here = mesh_path.parent / ".nbpcache"
    for folder in (here, _user_cache_dir()):
        try:
            folder.mkdir(parents=folder != here, exist_ok=True)
            if os.access(folder, os.W_OK):
                return folder
        except OSError:
            pass
    return None


def _cache_folders(cache_dir: Path) -> list[Path]:
    """``cache_dir`` and the user's cache folder (where a write to ``cache_dir`` falls back to)."""
    home = _user_cache_dir()
    return [cache_dir] if Path(cache_dir) == home else [Path(cache_dir), home]


def _read_cache(cache_dir: Path, key: str):
    """``(gt_points, free space, gt_sampled)`` of a cache entry, or None."""
    for folder in _cache_folders(cache_dir):
        f = folder / f"{key}.npz"
        if not f.exists():
            continue
        try:
            with np.load(f) as d:
                frame = GridFrame(float(d["x0"]), float(d["z0"]), float(d["cell"]),
                                  tuple(int(s) for s in d["reachable"].shape))
                free = FreeSpace(frame=frame, plane_y=float(d["plane_y"]), geometry_free=d["geometry_free"],
                                 reachable=d["reachable"], obstacles=d["obstacles"])
                return d["gt_points"], free, (int(d["gt_sampled"]) if "gt_sampled" in d else None)
        except Exception:  # a damaged cache is simply rebuilt
            continue
    return None


def _write_cache(cache_dir: Path, key: str, gt_points: np.ndarray, free: FreeSpace,
                 gt_sampled: int | None = None) -> None:
    """Cache a scene's derived data in ``cache_dir``; where that fails (a full disk, a folder made
    read-only), in the user's cache folder; where that fails too, nowhere, with a warning: a cache
    that cannot be written never stops the work, and leaves no temporary file behind."""
    failed = []
    for folder in _cache_folders(cache_dir):
        tmp = folder / f"{key}.{os.getpid()}.tmp.npz"
        try:
            folder.mkdir(parents=True, exist_ok=True)
            extra = {} if gt_sampled is None else {"gt_sampled": gt_sampled}
            np.savez_compressed(tmp, gt_points=gt_points, x0=free.frame.x0, z0=free.frame.z0, cell=free.frame.cell,
                                plane_y=free.plane_y, geometry_free=free.geometry_free, reachable=free.reachable,
                                obstacles=free.obstacles, **extra)
            os.replace(tmp, folder / f"{key}.npz")
            return
        except OSError as exc:
            failed.append(f"{folder}: {exc.strerror or exc}")
        finally:  # also when interrupted: no half-written file is left
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)
    warnings.warn(f"the scene cache could not be written ({'; '.join(failed)}): the scene's ground truth and free "
                  "space are computed again each time it is loaded", NbpWarning, stacklevel=3)
