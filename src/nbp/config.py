"""Every number of the system, as one dataclass per part, plus named presets.

Units are metres and degrees unless a name says otherwise. World frame: Y up, the agent moves in
the XZ plane (see docs/conventions.md). A run folder always gets the full resolved config as JSON.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from dataclasses import dataclass, field
from typing import Any

from nbp.errors import NbpError


#: Limits of settings beyond which the simulator's arrays would not fit in memory or an episode
#: would not end in a day: a mistyped value is refused in one line, not met as an exception later.
MAX_IMAGE_SIDE = 8192
MAX_IMAGE_PIXELS = 4096 * 4096
MAX_HEADINGS = 360
MAX_INTERP_FRAMES = 100
MAX_STEPS = 1_000_000


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole depth camera. Exactly one of ``vfov_deg`` / ``hfov_deg`` is set."""

    width: int = 456
    height: int = 256
    vfov_deg: float | None = 60.0
    hfov_deg: float | None = None
    max_range: float = 100.0  # hits beyond this count as "no depth" (NaN)

    def __post_init__(self):
        if (self.vfov_deg is None) == (self.hfov_deg is None):
            raise NbpError("camera: set exactly one of vfov_deg and hfov_deg")
        if self.width <= 0 or self.height <= 0:
            raise NbpError(f"camera: image size must be positive, got {self.width}x{self.height}")
        if max(self.width, self.height) > MAX_IMAGE_SIDE or self.width * self.height > MAX_IMAGE_PIXELS:
            raise NbpError(f"camera: an image of {self.width}x{self.height} is too large (at most {MAX_IMAGE_SIDE} "
                           f"pixels a side and {MAX_IMAGE_PIXELS} in all)")
        fov = self.vfov_deg if self.vfov_deg is not None else self.hfov_deg
        if not 1.0 <= fov < 179.0:
            raise NbpError(f"camera: field of view must be in [1, 179) degrees, got {fov}")
        if not 0 < self.max_range < math.inf:
            raise NbpError(f"camera: max_range must be positive and finite, got {self.max_range}")


@dataclass(frozen=True)
class AgentConfig:
    """The agent's body and its motion on the pose lattice.

    The camera flies at ``camera_height`` above the floor under the start pose, at a constant Y
    (the "moving plane"). Its body is a vertical cylinder of ``body_radius`` spanning
    ``[y - body_below, y + body_above]``; a cell of the free-space grid is free when that
    cylinder centred there meets no geometry.
    """

    camera_height: float = 1.65
    move_step: float = 1.5  # lattice spacing; a move goes to one of the 4 neighbouring cells
    n_headings: int = 8  # headings 360/n degrees apart
    interp_frames: int = 3  # frames rendered between two consecutive poses
    body_radius: float = 0.3
    body_below: float = 0.6
    body_above: float = 0.3
    grid_cell: float = 0.05  # resolution of the free-space grid
    # Warn when the lattice through the start reaches less than this share of the reachable floor (0 = never;
    # nbp.scenes.navigation.lattice_reach). It shapes no episode, so a config.json leaves it out at its default.
    lattice_reach_warn: float = field(default=0.8, metadata={"diagnostic": True})

    def __post_init__(self):
        for name in ("camera_height", "move_step", "body_radius", "grid_cell"):
            if not 0 < getattr(self, name) < math.inf:  # also refuses NaN
                raise NbpError(f"agent: {name} must be positive and finite, got {getattr(self, name)}")
        for name in ("body_below", "body_above"):
            if not 0 <= getattr(self, name) < math.inf:
                raise NbpError(f"agent: {name} must be a finite number >= 0, got {getattr(self, name)}")
        if not 1 <= self.n_headings <= MAX_HEADINGS or not 0 <= self.interp_frames <= MAX_INTERP_FRAMES:
            raise NbpError(f"agent: n_headings must be in [1, {MAX_HEADINGS}] and interp_frames in "
                           f"[0, {MAX_INTERP_FRAMES}], got {self.n_headings} and {self.interp_frames}")
        if not self.move_step >= self.grid_cell:
            raise NbpError(f"agent: move_step ({self.move_step} m) must be at least grid_cell ({self.grid_cell} m): "
                           "the free-space grid cannot tell a shorter move from standing still")
        if not self.body_below < self.camera_height:
            raise NbpError(f"agent: body_below ({self.body_below} m under the camera) must be less than "
                           f"camera_height ({self.camera_height} m): the body would reach below the floor")
        if not 0 <= self.lattice_reach_warn <= 1:
            raise NbpError(f"agent: lattice_reach_warn must be a share in [0, 1], got {self.lattice_reach_warn}")


#: The settings of ``coverage.gt_visible``.
GT_VISIBLE = ("auto", "on", "off")


@dataclass(frozen=True)
class CoverageConfig:
    """Surface coverage: a ground-truth point is covered when a reconstructed point lies within
    ``epsilon``. Ground truth is sampled area-weighted at one point per ``gt_spacing``^2, and with
    ``gt_visible`` on kept only where the reachable free space sees it (docs/metrics.md)."""

    epsilon: float = 0.5
    gt_spacing: float = 0.05
    gt_max_points: int | None = None  # cap (uniform subsample), None = no cap
    gt_seed: int = 0
    recon_voxel: float = 0.05  # reconstruction keeps one point per voxel of this size; coverage counts those points
    pixel_stride: int = 1  # use every n-th pixel of each frame (1 = all)
    completeness: bool = False  # also report the MP3D pair Comp.(%) / Comp.(cm) per episode (costs a k-d tree query)
    # Ground truth restricted to what the reachable free space sees (nbp.scenes.visibility): "on", "off", or
    # "auto" (on, except for generated and imported WAD maps, recognised by their meta.json's "source").
    gt_visible: str = "auto"
    gt_visible_spacing: float = 0.5  # metres between the viewpoints on the reachable moving plane
    gt_visible_nearest: int = 8  # rays a point from its nearest viewpoints
    gt_visible_random: int = 24  # then at most this many from random viewpoints, for points not yet seen
    gt_visible_tol: float = 0.02  # metres: a ray stopped at most this much before the point still sees it

    def __post_init__(self):
        if not all(0 < v < math.inf for v in (self.epsilon, self.gt_spacing, self.recon_voxel)):  # also refuses NaN
            raise NbpError("coverage: epsilon, gt_spacing and recon_voxel must be positive and finite, got "
                           f"{self.epsilon}, {self.gt_spacing} and {self.recon_voxel}")
        if not 1 <= self.pixel_stride <= MAX_IMAGE_SIDE:
            raise NbpError(f"coverage: pixel_stride must be in [1, {MAX_IMAGE_SIDE}], got {self.pixel_stride}")
        if self.gt_seed < 0:
            raise NbpError(f"coverage: gt_seed must be >= 0, got {self.gt_seed}")
        if self.gt_max_points is not None and self.gt_max_points < 1:
            raise NbpError(f"coverage: gt_max_points must be >= 1 or null, got {self.gt_max_points}")
        if self.gt_visible not in GT_VISIBLE:
            raise NbpError(f"coverage: gt_visible must be one of {', '.join(GT_VISIBLE)}, got {self.gt_visible!r}")
        if not all(0 < v < math.inf for v in (self.gt_visible_spacing, self.gt_visible_tol)):
            raise NbpError("coverage: gt_visible_spacing and gt_visible_tol must be positive and finite, got "
                           f"{self.gt_visible_spacing} and {self.gt_visible_tol}")
        if not (0 <= self.gt_visible_nearest <= 1000 and 0 <= self.gt_visible_random <= 1000
                and self.gt_visible_nearest + self.gt_visible_random >= 1):
            raise NbpError("coverage: gt_visible_nearest and gt_visible_random must be in [0, 1000], at least one "
                           f"of them positive, got {self.gt_visible_nearest} and {self.gt_visible_random}")


@dataclass(frozen=True)
class SimConfig:
    """Everything the simulator needs: camera, agent, coverage, episode length, ray backend."""

    name: str = "aimdoom"
    camera: CameraConfig = field(default_factory=CameraConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    coverage: CoverageConfig = field(default_factory=CoverageConfig)
    max_steps: int = 100
    backend: str = "auto"  # "auto", "mitsuba" or "embree"
    face_ids: bool = False  # also give each frame the (H, W) int32 ids of the triangles hit

    def __post_init__(self):
        if not 0 < self.max_steps <= MAX_STEPS:
            raise NbpError(f"max_steps must be in [1, {MAX_STEPS}], got {self.max_steps}")
        if self.backend not in ("auto", "mitsuba", "embree"):
            raise NbpError(f"unknown ray-casting backend {self.backend!r} (auto, mitsuba, embree)")

    def replace(self, **changes: Any) -> "SimConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """The config as nested dicts (a run folder's ``config.json``), without the settings that only
        decide a warning (field metadata ``diagnostic``) where they hold their default: they shape no
        episode, so a folder or training run written before one existed still has the same config."""
        d = dataclasses.asdict(self)
        for name, section in d.items():
            if isinstance(section, dict):
                for f in dataclasses.fields(getattr(self, name)):
                    if f.metadata.get("diagnostic") and section[f.name] == f.default:
                        del section[f.name]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "SimConfig":
        d = dict(d)
        return cls(
            name=d.get("name", "custom"),
            camera=CameraConfig(**d.get("camera", {})),
            agent=AgentConfig(**d.get("agent", {})),
            coverage=CoverageConfig(**d.get("coverage", {})),
            max_steps=d.get("max_steps", 100),
            backend=d.get("backend", "auto"),
            face_ids=bool(d.get("face_ids", False)),
        )


#: Step budgets of the paper per AiMDoom level.
STEP_BUDGETS = {"simple": 100, "normal": 200, "hard": 400, "insane": 500}


def sets_key(items: list[str], key: str) -> bool:
    """Whether the ``key=value`` override strings ``items`` (:func:`parse_overrides`) set ``key``."""
    return any(item.split("=", 1)[0].strip() == key for item in items or [])


def level_budget(sim: "SimConfig", levels: set, explicit: bool = False) -> "SimConfig":
    """``sim`` with the step budget of the scenes' level when they all share one of
    :data:`STEP_BUDGETS` and no budget was given ``explicit``-ly (a budget setting wins)."""
    if not explicit and len(levels) == 1 and next(iter(levels)) in STEP_BUDGETS:
        return sim.replace(max_steps=STEP_BUDGETS[next(iter(levels))])
    return sim


@dataclass(frozen=True)
class SimOptions:
    """The simulator settings a command is given (``nbp explore`` / ``nbp evaluate``: ``--sim-preset``,
    ``--level``, ``--set``, ``--backend``, ``--steps``, ``--epsilon``); ``None`` / empty: not given.

    The step budget, weakest first: the preset's, the scenes' level (:meth:`for_levels`),
    ``level``, ``sets``' ``max_steps``, ``steps``."""

    preset: str = "aimdoom"
    level: str | None = None
    sets: tuple[str, ...] = ()
    backend: str | None = None
    steps: int | None = None
    epsilon: float | None = None

    def config(self) -> "SimConfig":
        """The resolved config (before the scenes' level is known); one-line errors."""
        cfg = sim_preset(self.preset)
        if self.level:
            if self.level not in STEP_BUDGETS:
                raise NbpError(f"unknown level {self.level!r} (choose from {', '.join(STEP_BUDGETS)})")
            cfg = cfg.replace(max_steps=STEP_BUDGETS[self.level])
        if self.sets:
            cfg = parse_overrides(cfg, list(self.sets))
        if self.backend:
            cfg = cfg.replace(backend=self.backend)
        if self.steps is not None:
            if self.steps <= 0:
                raise NbpError(f"--steps must be positive, got {self.steps}")
            cfg = cfg.replace(max_steps=self.steps)
        if self.epsilon is not None:
            if self.epsilon <= 0:
                raise NbpError(f"--epsilon must be positive, got {self.epsilon}")
            cfg = cfg.replace(coverage=dataclasses.replace(cfg.coverage, epsilon=self.epsilon))
        return cfg

    def for_levels(self, sim: "SimConfig", levels: set) -> "SimConfig":
        """``sim`` with the budget of the scenes' ``levels`` when they share one and no budget was
        given (:func:`level_budget`)."""
        explicit = self.steps is not None or self.level is not None or sets_key(list(self.sets), "max_steps")
        return level_budget(sim, levels, explicit)


def _aimdoom() -> SimConfig:
    return SimConfig(name="aimdoom")


def _mp3d() -> SimConfig:
    # MP3D protocol: 256x256, hFOV 90, camera at 1.25 m, 5 cm completeness threshold.
    return SimConfig(
        name="mp3d",
        camera=CameraConfig(width=256, height=256, vfov_deg=None, hfov_deg=90.0),
        agent=AgentConfig(camera_height=1.25),
        # 2 cm voxels: a raw depth point is at most 3.5 cm from the point kept for its voxel,
        # small against the 5 cm threshold (coverage is measured on the kept points).
        coverage=CoverageConfig(epsilon=0.05, gt_spacing=0.05, recon_voxel=0.02, completeness=True),
        max_steps=1000,
    )


def _tiny() -> SimConfig:
    # For tests: a small image so that end-to-end runs take seconds.
    return SimConfig(
        name="tiny",
        camera=CameraConfig(width=64, height=36, vfov_deg=60.0),
        agent=AgentConfig(grid_cell=0.1),
        coverage=CoverageConfig(gt_spacing=0.2),
        max_steps=20,
    )


SIM_PRESETS = {"aimdoom": _aimdoom, "mp3d": _mp3d, "tiny": _tiny}


def sim_preset(name: str, **overrides: Any) -> SimConfig:
    """A named simulator preset (``aimdoom``, ``mp3d``, ``tiny``), with top-level overrides."""
    if name not in SIM_PRESETS:
        raise NbpError(f"unknown simulator preset {name!r} (choose from {', '.join(SIM_PRESETS)})")
    cfg = SIM_PRESETS[name]()
    return cfg.replace(**overrides) if overrides else cfg


def parse_overrides(cfg: SimConfig, items: list[str]) -> SimConfig:
    """Apply ``section.key=value`` strings (e.g. ``camera.width=128``, ``max_steps=50``)."""
    d = dataclasses.asdict(cfg)  # every setting, those to_dict leaves out at their default too
    for item in items:
        if "=" not in item:
            raise NbpError(f"override {item!r} is not of the form key=value")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        target = d
        for p in parts[:-1]:
            if not isinstance(target.get(p), dict):
                raise NbpError(_unknown_setting(key, d))
            target = target[p]
        if parts[-1] not in target or isinstance(target[parts[-1]], dict):
            raise NbpError(_unknown_setting(key, d))
        try:
            value = json.loads(raw)
        except ValueError:  # not JSON (a plain string), or an integer of more digits than Python reads
            value = raw
        sections = {"camera": CameraConfig, "agent": AgentConfig, "coverage": CoverageConfig}
        section = sections.get(parts[0], SimConfig) if len(parts) > 1 else SimConfig
        target[parts[-1]] = typed_field(section, parts[-1], value, key.strip())
    try:
        return SimConfig.from_dict(d)
    except TypeError as exc:
        raise NbpError(f"bad override: {exc}") from None


def _unknown_setting(key: str, d: dict) -> str:
    """The error for a setting not in the config ``d``: the nearest names, or all of them."""
    import difflib

    names = [f"{k}.{sub}" if isinstance(v, dict) else k for k, v in d.items()
             for sub in (v if isinstance(v, dict) else [None])]
    close = difflib.get_close_matches(key.strip(), names, n=3, cutoff=0.6)
    if close:
        return f"unknown setting {key!r} (did you mean {', '.join(close)}?)"
    return f"unknown setting {key!r} (settings: {', '.join(names)})"


def typed_field(cls, name: str, value, key: str):
    """``value`` as the type of field ``name`` of dataclass ``cls`` declares, or a one-line error."""
    hint = typing.get_type_hints(cls)[name]
    kinds = set(typing.get_args(hint) or (hint,))
    optional = type(None) in kinds
    if value is None and optional:
        return None
    null = " or null" if optional else ""
    is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
    got = repr(value) if len(repr(value)) <= 40 else repr(value)[:37] + "..."
    if bool in kinds:
        if isinstance(value, bool):
            return value
        raise NbpError(f"{key} must be true or false, got {got}")
    if int in kinds:
        whole = isinstance(value, int) and is_number or isinstance(value, float) and value.is_integer()  # not inf, NaN
        if whole and abs(value) < 2**63:  # beyond, no array or seed takes it
            return int(value)
        raise NbpError(f"{key} must be an integer{' of at most 64 bits' if whole else ''}{null}, got {got}")
    if float in kinds:
        if not is_number:
            raise NbpError(f"{key} must be a number{null}, got {got}")
        try:
            number = float(value)
        except OverflowError:  # an integer beyond any float
            number = math.inf
        if not math.isfinite(number):  # Infinity and NaN are JSON to Python, never a length or an angle
            raise NbpError(f"{key} must be a finite number{null}, got {got}")
        return number
    if str in kinds and not isinstance(value, str):
        raise NbpError(f"{key} must be a string, got {got}")
    return value
