"""``scone``: a greedy next-best view in the spirit of SCONE (Guedon et al., NeurIPS 2022), composed
of nbp's parts (docs/baselines.md lists every difference to the original).

SCONE predicts an occupancy probability field around the camera from its partial point cloud and
scores each candidate pose by *volumetric integration*: how much of what may be surface, and is not
covered yet, the candidate would see. Here:

- **the field** is predicted by NBP's network (:mod:`nbp.model`) from NBP's encoder input (the
  height-slice densities and visit counts of the window around the agent,
  :meth:`nbp.policies.nbp.maps.Knowledge.encode`), with a value head that is a surface-occupancy
  field: ``ModelConfig.surface_slices`` height slices of the window map, each cell the probability
  that the scene's surface passes through it (model preset ``scone``, trained by ``nbp train`` on
  the ground-truth surface, ``TrainConfig.value_labels = "surface"``);
- **the decision** is ``nbv-ig``'s (:mod:`nbp.policies.nbv`, whose policy this one extends): its 3D
  voxel map of the agent's own frames, its candidate views (the lattice points within ``horizon``
  moves on its plan graph, every heading), its rays stopping at the first occupied voxel, its score
  (discounted by path length), first move and frontier fallback; only the gain of a view differs:
  the sum, over the distinct unknown voxels its rays cross, of the predicted surface probability of
  each voxel's field cell (:meth:`nbp.policies.nbv.VoxelMap.gains` with ``weights``) instead of
  their number. Voxels outside the model's window weigh 0. ``min_gain`` is in those units
  (expected surface voxels).

No ground truth is used while exploring; the model has seen it in training only.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from nbp.errors import NbpError
from nbp.mapping.projection import surface_slice, window_index
from nbp.model.checkpoint import load_checkpoint, policy_checkpoint
from nbp.policies.base import EpisodeContext
from nbp.policies.nbp.config import NBPConfig
from nbp.policies.nbp.maps import Knowledge
from nbp.policies.nbv import NBVConfig, NBVPolicy


@dataclass(frozen=True)
class SconeConfig(NBVConfig):
    """Every setting of ``scone``: those of ``nbv-ig`` (:class:`NBVConfig`, the same defaults but
    ``min_gain``), and the encoder's subsample of a frame (as NBP's ``max_frame_points``).

    ``min_gain``: a best view of a weighted gain (expected surface voxels) below this hands the
    decision to FBE's frontier; 100, a third of ``nbv-ig``'s 300 voxels, is a first choice, unmeasured."""

    min_gain: float = 100.0
    max_frame_points: int = NBPConfig.max_frame_points

    def __post_init__(self):
        super().__post_init__()
        if self.max_frame_points < 1:
            raise NbpError(f"scone: max_frame_points must be at least 1, got {self.max_frame_points}")


class SconePolicy(NBVPolicy):
    """``scone``: the module docstring. ``checkpoint``: a model of the ``scone`` preset (a
    surface-occupancy head; default: the shipped ``scone_cpu_<level>.pt``, of which
    the Simple one exists); ``model``: a model object instead; ``device``: torch device (default CUDA when present);
    ``config`` or single :class:`SconeConfig` fields as keywords.

    After a decision, ``last_field`` holds the predicted field ``(surface_slices, V, V)``
    (probabilities) and ``weights`` the voxel weights the gains were counted with."""

    name = "scone"
    needs_checkpoint = True
    reusable = True  # reset() makes all that an episode changes; the model is loaded once
    checkpoint_family = "scone"  # nbp.model.checkpoint.FAMILIES
    options_config = SconeConfig
    extra_options = ("device",)

    def __init__(self, checkpoint: str | Path | None = None, device: str | None = None, model=None,
                 config: SconeConfig | None = None, **options):
        super().__init__(config or SconeConfig(), **options)
        if model is None:
            model, _ = load_checkpoint(policy_checkpoint(checkpoint, self.checkpoint_family), device=device)
        if model.cfg.surface_slices < 1:
            raise NbpError(f"policy 'scone' needs a model with a surface-occupancy head (model preset scone, "
                           f"surface_slices > 0); {checkpoint or 'this model'} predicts a coverage-gain map "
                           f"(preset {model.cfg.preset!r}): train one with nbp train --model-preset scone")
        self.model = model.eval()
        self.mcfg = model.cfg
        self.device = next(model.parameters()).device

    def reset(self, context: EpisodeContext) -> None:
        super().reset(context)
        # the encoder's view of the episode: NBP's (sub-voxels of the observed points, trajectory)
        self.known = Knowledge(self.mcfg, context, observed_free=False, max_frame_points=self.cfg.max_frame_points)
        self.weights = np.zeros(self.views.map.state.shape, dtype=np.float32)
        self._box: tuple[int, int, int, int] | None = None  # the voxel columns weighted last
        self.last_field: np.ndarray | None = None

    def observe(self, obs: dict, info: dict) -> None:
        super().observe(obs, info)
        self.known.observe(obs, info, remember_allowed=False)

    def predict(self, pose) -> np.ndarray:
        """``(surface_slices, V, V)`` float32: the predicted surface probability of every cell of the
        field around ``pose`` (the head's output over ``value_scale``, clipped to [0, 1])."""
        x = torch.from_numpy(self.known.encode(pose)[None]).to(self.device)
        value, _ = self.model.predict(x)
        field = value[0].float().cpu().numpy() / self.mcfg.value_scale
        self.last_field = np.clip(field, 0.0, 1.0)
        return self.last_field

    def view_gains(self, positions: np.ndarray, pose) -> np.ndarray:
        """nbv-ig's gains weighted by the predicted field: ``(C, n_headings)`` float64."""
        self.weigh(self.predict(pose), pose)
        return self.views.gains(positions, self.weights)

    def weigh(self, field: np.ndarray, pose) -> None:
        """Set ``weights`` to ``field``'s probability at the centre of every voxel of the window
        around ``pose`` (its cell, :func:`nbp.mapping.projection.window_index`, and height slice,
        :func:`nbp.mapping.projection.surface_slice`); 0 elsewhere."""
        vmap, cfg, size = self.views.map, self.mcfg, field.shape[1]
        here = np.array([pose.x, pose.z], dtype=np.float64)
        if self._box is not None:  # only the last window's columns hold weights
            z0, z1, x0, x1 = self._box
            self.weights[:, z0:z1, x0:x1] = 0.0
        ny, nz, nx = vmap.state.shape
        corner = vmap.corner[[0, 2]]
        lo = np.floor((here - 0.5 * cfg.extent - corner) / vmap.voxel).astype(np.int64)
        hi = np.ceil((here + 0.5 * cfg.extent - corner) / vmap.voxel).astype(np.int64)
        x0, z0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
        x1, z1 = min(int(hi[0]), nx), min(int(hi[1]), nz)
        self._box = (z0, z1, x0, x1)
        if x1 <= x0 or z1 <= z0:
            return
        xs = vmap.corner[0] + (np.arange(x0, x1) + 0.5) * vmap.voxel
        zs = vmap.corner[2] + (np.arange(z0, z1) + 0.5) * vmap.voxel
        ys = vmap.corner[1] + (np.arange(ny) + 0.5) * vmap.voxel
        ix = window_index(np.column_stack([xs, np.full(len(xs), here[1])]), here, cfg.extent, size)[:, 1]
        iz = window_index(np.column_stack([np.full(len(zs), here[0]), zs]), here, cfg.extent, size)[:, 0]
        k = surface_slice(ys, pose.y, self.context.config.agent.camera_height, cfg)
        inside = ((k >= 0)[:, None, None] & ((iz >= 0) & (iz < size))[None, :, None]
                  & ((ix >= 0) & (ix < size))[None, None, :])
        w = field[np.clip(k, 0, None)[:, None, None], np.clip(iz, 0, size - 1)[None, :, None],
                  np.clip(ix, 0, size - 1)[None, None, :]]
        self.weights[:, z0:z1, x0:x1] = np.where(inside, w, 0.0)
