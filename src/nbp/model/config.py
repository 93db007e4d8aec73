"""Sizes and settings of the next-best-path model and of its training, with named presets.

Every resolution in :mod:`nbp.model`, :mod:`nbp.mapping.projection`, :mod:`nbp.policies.nbp` and
:mod:`nbp.train` comes from these two dataclasses; nothing there is hard-coded.

Presets:

- ``paper``: the sizes of the paper (section 5.1): input 256 x 256 over 40 m, channels
  64-128-256-512-1024 (bottleneck 16 x 16 x 1024), value map 64 x 64 x 8, obstacle map 256 x 256.
- ``cpu``: the recipe of the shipped models, sized for 2 CPU cores: input 128 x 128, channels
  8-16-32-64-128 with group norm, value map 32 x 32 x 8, obstacle map 128 x 128, trained on
  value labels from the oracle (every reachable window point and heading), one 32-sample pass an
  optimiser step at lr 5e-4; about 17 minutes an iteration on the Simple training maps
  (docs/nbp.md for the measured figures).
- ``macarons``: the ``cpu`` preset with self-supervised value labels counted on the agent's own
  reconstruction (``value_labels="self"``), the model of the ``macarons`` policy
  (docs/baselines.md).
- ``scone``: the ``cpu`` network whose value head predicts a surface-occupancy field instead
  (``surface_slices`` height slices over a 64 x 64 window map), supervised by the scene's
  ground-truth surface points (``value_labels="surface"``), the model of the ``scone`` policy
  (docs/baselines.md).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from nbp.errors import NbpError


@dataclass(frozen=True)
class ModelConfig:
    """The network and its input/output geometry.

    ``input_size``: H = W of the encoder input images (pixels). ``extent``: side of the square
    window centred on the agent that every map covers (metres). ``channels``: output channels of
    the input block followed by those of the 4 (in general ``len(channels) - 1``) down-sampling
    blocks. ``value_size`` / ``obstacle_size``: side of the value map / obstacle map (cells);
    each must be the bottleneck size times a power of two not above the encoder's depth (the
    decoders up-sample by 2 per block).
    """

    preset: str = "cpu"
    input_size: int = 128
    extent: float = 40.0
    n_slices: int = 4  # K height slices of point density; + 1 visit-count image
    slice_lo: float = -1.0  # slices span [floor + slice_lo, floor + slice_hi) metres, floor = camera y - camera height
    slice_hi: float = 4.0
    density_sub: int = 2  # > 0: count occupied sub-voxels (sub x sub per cell, density_dy high), 0: raw point counts
    density_dy: float = 0.25
    # The brief's example sizes (the model shipped until 2026-12-23, trained on the paper's path labels
    # with bf16 passes); the cpu preset sets its own (below).
    channels: tuple[int, ...] = (16, 32, 64, 128, 256)
    value_size: int = 32
    obstacle_size: int = 128
    n_headings: int = 8
    norm: str = "batch"  # "batch" or "group" normalisation in the convolution blocks
    input_transform: str = "log1p"  # applied to point counts / visit counts before the encoder
    value_scale: float = 100.0  # value-map labels are coverage gain (fraction) x this
    obstacle_threshold: float = 0.13  # predicted obstacle probability above which a cell blocks
    # Inference: goal score -= this where the goal's value-map cell already holds observed points (the
    # published code's rule). 10 label units (0.10 coverage) is above the values the model predicts,
    # so never-observed cells come first; chosen on the validation maps (docs/nbp.md) for models of the
    # paper's labels. Oracle labels already count what is covered: the cpu preset sets 0.
    observed_penalty: float = 10.0
    # 0: the value head is the coverage-gain map (one channel per heading). > 0: it is a surface-occupancy
    # field instead (the scone preset's, docs/baselines.md): this many equal height slices of
    # [floor + slice_lo, floor + slice_hi), each cell the probability x value_scale that the scene's surface
    # passes through that cell and slice (nbp.mapping.projection.surface_slice).
    surface_slices: int = 0

    def __post_init__(self):
        if self.input_size <= 0 or self.extent <= 0:
            raise NbpError("model: input_size and extent must be positive")
        if len(self.channels) < 2 or any(c <= 0 for c in self.channels):
            raise NbpError(f"model: channels must list at least 2 positive sizes, got {self.channels}")
        depth = len(self.channels) - 1
        if self.input_size % (2**depth):
            raise NbpError(f"model: input_size {self.input_size} is not divisible by 2^{depth} (the encoder depth)")
        for name in ("value_size", "obstacle_size"):
            k = self._ups(getattr(self, name))
            if k is None:
                raise NbpError(f"model: {name} {getattr(self, name)} must be {self.bottleneck_size} x 2^k "
                               f"with 0 <= k <= {depth} (bottleneck {self.bottleneck_size} for input {self.input_size})")
        if self.slice_hi <= self.slice_lo:
            raise NbpError("model: slice_hi must be above slice_lo")
        if self.n_slices < 1 or self.n_headings < 1:
            raise NbpError("model: n_slices and n_headings must be >= 1")
        if isinstance(self.surface_slices, bool) or not isinstance(self.surface_slices, int) or self.surface_slices < 0:
            raise NbpError(f"model: surface_slices must be an integer >= 0, got {self.surface_slices!r}")
        if self.norm not in ("batch", "group"):
            raise NbpError(f"model: norm must be 'batch' or 'group', got {self.norm!r}")
        if self.input_transform not in ("log1p", "none"):
            raise NbpError(f"model: input_transform must be 'log1p' or 'none', got {self.input_transform!r}")

    @property
    def in_channels(self) -> int:
        return self.n_slices + 1

    @property
    def value_channels(self) -> int:
        """Channels of the value head: one per heading, or one per height slice of a surface field."""
        return self.surface_slices or self.n_headings

    @property
    def bottleneck_size(self) -> int:
        return self.input_size // 2 ** (len(self.channels) - 1)

    def _ups(self, size: int) -> int | None:
        b = self.bottleneck_size
        for k in range(len(self.channels)):
            if b * 2**k == size:
                return k
        return None

    @property
    def value_ups(self) -> int:
        """Number of up-sampling blocks of the coverage-gain decoder."""
        return self._ups(self.value_size)

    @property
    def obstacle_ups(self) -> int:
        """Number of up-sampling blocks of the obstacle decoder."""
        return self._ups(self.obstacle_size)

    #: Settings used only when deciding, not by the network or its training.
    INFERENCE_ONLY = ("obstacle_threshold", "observed_penalty")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        d = dict(d)
        if "channels" in d:
            d["channels"] = tuple(d["channels"])
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise NbpError(f"model config: unknown keys {sorted(unknown)}")
        return cls(**d)


#: The label sources of the value head (``TrainConfig.value_labels``); ``surface`` is the only one of a
#: surface-occupancy head (``ModelConfig.surface_slices`` > 0), :func:`check_labels`.
VALUE_LABELS = ("paths", "oracle", "self", "surface")


def check_labels(mcfg: ModelConfig, tcfg: "TrainConfig") -> None:
    """A one-line error when the value head and its label source do not fit: a surface-occupancy
    head (``surface_slices`` > 0) learns only ``value_labels="surface"``, a coverage-gain head any other."""
    if (mcfg.surface_slices > 0) != (tcfg.value_labels == "surface"):
        raise NbpError(f"train: value_labels={tcfg.value_labels!r} does not fit a model with surface_slices="
                       f"{mcfg.surface_slices}: a surface-occupancy head (surface_slices > 0, the scone preset) "
                       "learns value_labels='surface', a coverage-gain head the others")


#: Training settings measured and removed, with the default at which a saved run config may hold them.
REMOVED_TRAIN_SETTINGS = {"collect_greedy": 0.0, "collect_rate_offset": 3.0, "obstacle_focus": 1.0,
                          "obstacle_focus_radius": 12.0, "augment": "none", "label_blocked_cells": False}


@dataclass(frozen=True)
class TrainConfig:
    """Online training (Algorithm 1 of the paper) and the collection policy (section 4.3).

    Batches: ``batch_size`` samples per forward pass, ``accum_steps`` passes per optimiser step
    (effective batch ``batch_size * accum_steps``; paper 56 x 8 = 448).
    """

    iterations: int = 15  # N
    easy_iterations: int = 1  # N_e: these drop samples from the first ``easy_skip_steps`` steps
    easy_skip_steps: int = 10
    trajectories_first: int = 2  # S_n during the first N_e iterations
    trajectories: int = 1  # S_n afterwards
    episode_steps: int = 100
    stop_coverage: float = 0.95  # a training trajectory stops early above this coverage
    epochs: int = 1  # E
    batch_size: int = 56
    accum_steps: int = 8
    lr: float = 1e-3
    # Learning rate of the loss's two uncertainty weights (Eq. 3's log sigmas; None = lr). At lr 1e-3
    # they move by about 0.05 in a 50-step iteration and stay near 1 for a whole CPU run, so the
    # value MSE (label units^2, tens to hundreds) drowns the obstacle BCE (~0.5) and the obstacle
    # head barely learns; a larger rate lets them reach their balance within an iteration.
    loss_weight_lr: float | None = None
    weight_decay: float = 0.01
    lr_factor: float = 0.1
    lr_patience: int = 2
    # Iterations without validation improvement before stopping. ReduceLROnPlateau lowers the lr
    # after lr_patience + 1 such iterations; stopping must come later than that, or the lowered
    # rate is never used (with 3 and 2 both fired on the same iteration): 5 leaves 2 iterations.
    early_stop_patience: int = 5
    min_lr: float = 1e-6
    val_samples: int = 1000
    replay_ratio: float = 1.0  # old samples per new sample in an iteration's training set
    max_train_samples: int | None = None  # cap on new samples per iteration (None = all)
    beta: float = 0.5  # Boltzmann temperature over the value map (label units)
    heading_random: float = 0.6  # share of path headings drawn uniformly instead of from the value map
    # Collection goals only among the points within this many moves on the true free space, the
    # points already stood on left out while another is left: the Boltzmann draw explores around
    # the choice of a greedy rule of that horizon (1: macarons' own rule, on-policy, so the samples
    # include the states where every neighbour was visited). None = the whole window (the paper).
    collect_moves: int | None = None
    # Value labels: "paths" (the paper's: along each executed path, every sub-path's coverage gain at
    # its end point and heading), "oracle" (every reachable lattice point of the window and every
    # heading labelled with the true gain of walking there, nbp.oracle.value, from view sets rendered on
    # the true mesh at every oracle_stride-th pixel), "self" (the macarons preset's: the pairs of
    # "paths", each gain counted on the agent's own reconstruction, the voxels its frames opened, over
    # self_label_voxels; no ground truth) or "surface" (the scone preset's, for a model with
    # surface_slices > 0: every cell and height slice of the window labelled 1 where the scene's
    # ground-truth surface points lie, else 0; the collection then walks to goals drawn uniformly).
    # With "oracle" the collection starts on the lattice through the scene's first start, so that one
    # scene's trajectories share its view sets.
    value_labels: str = "paths"
    oracle_stride: int = 4
    # value_labels="self": the new-voxel counts are divided by this fixed number (in place of N_GT, the
    # same for every scene) before x value_scale, so a label is a coverage gain of a nominal scene.
    # 400,000 voxels is about what the cpu preset's collection camera (228 x 128, every 5th pixel,
    # 5 cm voxels) opens while covering a whole Simple map: ~130 new voxels per m^2 of surface covered
    # (153 and 113 on the built-in small and demo rooms, 30 random steps) x ~3,200 m^2 of mesh surface
    # (2,880-3,570 on the first 8 Simple train maps); so the labels have the magnitude of the "paths"
    # ones and beta keeps its meaning. Larger maps give larger labels: the gain is absolute, as MACARONS's.
    self_label_voxels: float = 400_000.0
    # Weight of the heading-contrast term of the value loss (nbp.model.loss; 0 = the paper's loss):
    # with "oracle" labels it makes the value map rank a point's headings, which the plain MSE
    # leaves at chance. It has no effect with "paths" labels (one heading per labelled cell).
    heading_contrast: float = 0.0
    workers: int = 2  # collection processes (0 = in the main process)
    # Simulator settings for collection only ("section.key=value", see nbp.config.parse_overrides).
    sim_overrides: tuple[str, ...] = ()
    save_every: int = 20  # optimiser steps between resumable training checkpoints
    threads: int = 0  # torch threads of the training process (0 = torch's default)
    # Mixed precision of the training passes: "bf16" autocast, "off" (float32), or "auto" = bf16 on
    # CUDA and on CPUs with native bf16 matrix units (Intel AMX), float32 elsewhere (there bf16 is
    # emulated and slower). Validation, calibration and inference always run in float32.
    autocast: str = "auto"
    # Weights (and loss weights) to start from instead of random ones: a checkpoint of the same
    # model config, e.g. the shipped one, to fine-tune. None = train from scratch (the paper).
    init_checkpoint: str | None = None
    # Checkpoint choice by exploration: after each iteration its model explores these validation
    # scenes (paths; never the benchmark's test split) in inference mode from select_trajectories
    # start poses each (seed select_seed), and the iteration of highest mean final coverage becomes
    # best_explore.pt and final.pt. The validation loss does not rank checkpoints by how well they
    # explore (docs/nbp.md). Empty = off (final.pt is best.pt, lowest validation loss).
    select_scenes: tuple[str, ...] = ()
    select_policy: str = "nbp"  # the learned policy that explores them (nbp.policies.registry)
    select_trajectories: int = 1
    # Step budget of the selection episodes; None = episode_steps (a run that collects shorter
    # episodes than the level's budget, e.g. 200 of Hard's 400, then chooses on 200-step episodes).
    select_steps: int | None = None
    select_seed: int = 0
    seed: int = 0

    def __post_init__(self):
        if self.iterations < 1 or self.batch_size < 1 or self.accum_steps < 1 or self.epochs < 1:
            raise NbpError("train: iterations, batch_size, accum_steps and epochs must be >= 1")
        if not 0 <= self.heading_random <= 1:
            raise NbpError("train: heading_random must be in [0, 1]")
        if self.beta <= 0:
            raise NbpError("train: beta must be positive")
        if self.collect_moves is not None and (isinstance(self.collect_moves, bool) or self.collect_moves < 1):
            raise NbpError(f"train: collect_moves must be an integer >= 1 or None, got {self.collect_moves!r}")
        if self.autocast not in ("auto", "bf16", "off"):
            raise NbpError(f"train: autocast must be 'auto', 'bf16' or 'off', got {self.autocast!r}")
        if self.select_trajectories < 1 or self.select_seed < 0:
            raise NbpError("train: select_trajectories must be >= 1 and select_seed >= 0")
        if not (self.heading_contrast >= 0 and math.isfinite(self.heading_contrast)):
            raise NbpError(f"train: heading_contrast must be finite and >= 0, got {self.heading_contrast}")
        from nbp.policies.registry import learned_policy_names

        if self.select_policy not in learned_policy_names():
            raise NbpError(f"train: select_policy must be one of {', '.join(learned_policy_names())}, "
                           f"got {self.select_policy!r}")
        if self.value_labels not in VALUE_LABELS:
            raise NbpError(f"train: value_labels must be one of {', '.join(VALUE_LABELS)}, got {self.value_labels!r}")
        if isinstance(self.self_label_voxels, bool) or not (self.self_label_voxels > 0
                                                             and math.isfinite(self.self_label_voxels)):
            raise NbpError(f"train: self_label_voxels must be positive and finite, got {self.self_label_voxels!r}")
        at_least = {"iterations": 1, "epochs": 1, "trajectories_first": 1, "trajectories": 1, "episode_steps": 1, "val_samples": 1,
                    "save_every": 1, "early_stop_patience": 1, "seed": 0, "easy_iterations": 0,
                    "easy_skip_steps": 0, "lr_patience": 0, "workers": 0, "threads": 0, "oracle_stride": 1}
        for name, low in at_least.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise NbpError(f"train: {name} must be an integer >= {low}, got {value!r}")
        if self.max_train_samples is not None and not (isinstance(self.max_train_samples, int)
                                                       and self.max_train_samples >= 1):
            raise NbpError(f"train: max_train_samples must be an integer >= 1 or null, got {self.max_train_samples!r}")
        if self.select_steps is not None and (isinstance(self.select_steps, bool) or not isinstance(self.select_steps, int)
                                              or self.select_steps < 1):
            raise NbpError(f"train: select_steps must be an integer >= 1 or null, got {self.select_steps!r}")
        if self.loss_weight_lr is not None and not (self.loss_weight_lr > 0 and math.isfinite(self.loss_weight_lr)):
            raise NbpError(f"train: loss_weight_lr must be positive or null, got {self.loss_weight_lr}")
        if not (self.lr > 0 and self.min_lr >= 0 and self.weight_decay >= 0 and self.replay_ratio >= 0
                and all(math.isfinite(v) for v in (self.lr, self.min_lr, self.weight_decay, self.replay_ratio))):
            raise NbpError("train: lr must be > 0; min_lr, weight_decay and replay_ratio finite and >= 0")
        if not 0 < self.lr_factor < 1:
            raise NbpError(f"train: lr_factor must be in (0, 1), got {self.lr_factor}")
        if not 0 < self.stop_coverage <= 1:
            raise NbpError(f"train: stop_coverage must be in (0, 1], got {self.stop_coverage}")

    @property
    def effective_batch(self) -> int:
        return self.batch_size * self.accum_steps

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["sim_overrides"] = list(self.sim_overrides)
        d["select_scenes"] = list(self.select_scenes)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        d = dict(d)
        for key in ("sim_overrides", "select_scenes"):
            if key in d:
                d[key] = tuple(d[key])
        known = {f.name for f in dataclasses.fields(cls)}
        # settings measured and removed (docs/experiments.md): a run made before that, at their
        # defaults, is what this code does; with another value it is not
        for key, default in REMOVED_TRAIN_SETTINGS.items():
            if key in d and d[key] == default:
                d.pop(key)
        unknown = set(d) - known
        if unknown:
            raise NbpError(f"train config: unknown keys {sorted(unknown)} (removed settings at other values than "
                           "their defaults, or a newer nbp's)")
        return cls(**d)


def _paper() -> tuple[ModelConfig, TrainConfig]:
    return (ModelConfig(preset="paper", input_size=256, channels=(64, 128, 256, 512, 1024), value_size=64,
                        obstacle_size=256),
            TrainConfig())


def _cpu() -> tuple[ModelConfig, TrainConfig]:
    # The recipe of the shipped Simple model (docs/experiments.md, "Value labels from the oracle"):
    # dense oracle labels need many small optimiser steps to learn (~100 before the value head
    # moves), group norm keeps those steps smooth, and with the true value map the goals are
    # already the ones worth visiting, so no penalty on observed cells.
    return (ModelConfig(preset="cpu", channels=(8, 16, 32, 64, 128), norm="group", observed_penalty=0.0),
            TrainConfig(iterations=8, trajectories_first=1, trajectories=1, batch_size=32, accum_steps=1,
                        lr=5e-4, val_samples=600, max_train_samples=3000, value_labels="oracle",
                        # The published code's 5% of pixels and 50k GT points; a quarter-size image
                        # keeps the same points per frame at a quarter of the rays.
                        sim_overrides=("camera.width=228", "camera.height=128", "coverage.pixel_stride=5",
                                       "coverage.gt_max_points=50000")))


def _macarons() -> tuple[ModelConfig, TrainConfig]:
    # The macarons policy's model (docs/baselines.md): the cpu preset's network, collection and
    # optimiser, with the self-supervised value labels (no ground truth in them). One heading is
    # labelled per cell, as with "paths", so no heading contrast; no observed penalty: a label
    # already counts only what the agent had not reconstructed. The in-run selection explores with
    # the macarons rule, and so does the collection (collect_moves=1, on-policy: its samples hold the
    # states the rule meets, every neighbour visited among them; run S-macarons-onpolicy,
    # docs/baselines.md: val9 0.441 -> 0.579 in four iterations from the Boltzmann-collected model).
    mcfg, tcfg = _cpu()
    return (dataclasses.replace(mcfg, preset="macarons", observed_penalty=0.0),
            dataclasses.replace(tcfg, value_labels="self", heading_contrast=0.0, select_policy="macarons",
                                collect_moves=1))


def _scone() -> tuple[ModelConfig, TrainConfig]:
    # The scone policy's model (docs/baselines.md): the cpu preset's encoder, obstacle head, collection
    # and optimiser; its value head predicts a surface-occupancy field of 8 slices of 0.625 m over a
    # 64 x 64 map (0.625 m cells), labelled 0/1 from the ground-truth surface points (value_scale 1:
    # the MSE of a 0/1 label is the Brier score, so the head estimates the probability). The collection
    # walks to goals drawn uniformly (no gain map to draw them from). Not trained yet: every size and
    # setting here is a first choice, unmeasured.
    mcfg, tcfg = _cpu()
    return (dataclasses.replace(mcfg, preset="scone", surface_slices=8, value_size=64, value_scale=1.0,
                                observed_penalty=0.0),
            dataclasses.replace(tcfg, value_labels="surface", heading_contrast=0.0, select_policy="scone"))


def _tiny() -> tuple[ModelConfig, TrainConfig]:
    # For tests: seconds per iteration on two small scenes.
    return (ModelConfig(preset="tiny", input_size=32, extent=20.0, channels=(4, 8, 16), value_size=16,
                        obstacle_size=32, value_scale=10.0),
            TrainConfig(iterations=2, easy_iterations=1, easy_skip_steps=2, trajectories_first=1, trajectories=1,
                        episode_steps=12,
                        batch_size=8, accum_steps=2, val_samples=6, workers=0, save_every=1, lr=3e-3, threads=1,
                        weight_decay=0.0, autocast="off"))  # float32: the same figures on every CPU


PRESETS = {"paper": _paper, "cpu": _cpu, "macarons": _macarons, "scone": _scone, "tiny": _tiny}


def preset(name: str) -> tuple[ModelConfig, TrainConfig]:
    """``(ModelConfig, TrainConfig)`` of a named preset (``paper``, ``cpu``, ``macarons``, ``scone``, ``tiny``)."""
    if name not in PRESETS:
        raise NbpError(f"unknown model preset {name!r} (choose from {', '.join(PRESETS)})")
    return PRESETS[name]()


def replace(cfg: Any, **changes: Any) -> Any:
    try:
        return dataclasses.replace(cfg, **changes)
    except TypeError as exc:
        raise NbpError(f"bad setting: {exc}") from None
