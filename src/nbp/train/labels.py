"""Training labels of section 4.4, computed from what the simulator already recorded.

Value map: along an executed shortest path ``c_0 .. c_m`` every pair ``i < j`` gives the label
``M_{c_i}[c_j] = Delta Cov_{c_i -> c_j}`` (Eq. 2 with the sub-path augmentation). Coverage only
grows, so the gain from ``c_i`` to ``c_j`` is the number of ground-truth points covered for the
first time by the frames of steps ``t_i + 1 .. t_j``, divided by ``N_GT``: it comes from the
per-step sets of newly covered ids (``info["newly_covered"]``), never from rendering again.

Self-supervised value labels (``TrainConfig.value_labels = "self"``, the ``macarons`` policy's,
docs/baselines.md): the same pairs, with the gain counted on the agent's own reconstruction
instead of the ground truth: the voxels of the reconstruction opened by the frames of steps
``t_i + 1 .. t_j`` (``info["new_voxels"]``), divided by a fixed normaliser
(``TrainConfig.self_label_voxels``) in place of ``N_GT``. :func:`pair_gains` takes either count.

Surface labels (``TrainConfig.value_labels = "surface"``, the ``scone`` policy's model, whose value
head is a surface-occupancy field: ``ModelConfig.surface_slices`` > 0): every cell of the field's
window and height slices is labelled, 1 x ``value_scale`` where one of the scene's ground-truth
surface points lies in it, else 0 (:func:`surface_labels`; stored sparse as the occupied cells, read
dense by :func:`dense_value_target`).

Obstacle map: the scene's ground-truth free space at the agent's height (the mesh cut by the
body's slab, dilated by the body radius: :class:`nbp.scenes.freespace.FreeSpace`), sampled at
the cell centres of the window around the agent: 1 = the agent cannot stand there.
"""

from __future__ import annotations

import numpy as np

from nbp.mapping.projection import surface_cells, window_centres, window_index


def first_cover_counts(newly_covered: list[np.ndarray]) -> np.ndarray:
    """``(T + 1,)`` int64: ground-truth points covered for the first time at each step (index 0 =
    the reset frame), from per-step id arrays. An id listed again later counts only once."""
    ids = [np.asarray(a, dtype=np.int64).ravel() for a in newly_covered]
    if not ids:
        return np.zeros(0, dtype=np.int64)
    step = np.concatenate([np.full(len(a), t, dtype=np.int64) for t, a in enumerate(ids)])
    allid = np.concatenate(ids)
    if len(allid) == 0:
        return np.zeros(len(ids), dtype=np.int64)
    order = np.lexsort((step, allid))  # by id, then by step: first occurrence first
    allid, step = allid[order], step[order]
    first = np.ones(len(allid), dtype=bool)
    first[1:] = allid[1:] != allid[:-1]
    return np.bincount(step[first], minlength=len(ids)).astype(np.int64)


def pair_gains(counts: np.ndarray, steps: np.ndarray, n_gt: float) -> np.ndarray:
    """``(m + 1, m + 1)`` float64 ``G[i, j] = Delta Cov_{c_i -> c_j}`` for the path poses taken at
    trajectory steps ``steps`` (increasing); zero on and below the diagonal.

    ``counts`` ``(T + 1,)``: what each step gained (index 0 = the reset frame), counted once:
    ground-truth points covered for the first time (:func:`first_cover_counts`; ``n_gt`` = the
    number of ground-truth points), or the new voxels of the agent's own reconstruction (each voxel
    is new once by construction; ``n_gt`` = the fixed normaliser ``TrainConfig.self_label_voxels``)."""
    cum = np.concatenate([[0], np.cumsum(counts)])  # cum[t + 1] = points covered up to step t
    s = np.asarray(steps, dtype=np.int64)
    g = (cum[s + 1][None, :] - cum[s + 1][:, None]) / float(n_gt)
    return np.triu(g, k=1)


def value_labels(positions: np.ndarray, headings: np.ndarray, gains: np.ndarray, extent: float, size: int,
                 scale: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """For every pose ``i`` of a path (``positions`` ``(m + 1, 2)`` world x, z; ``headings``
    ``(m + 1,)``), the labels of its value map: ``(flat index (L,) int32, value (L,) float32)``
    with flat index ``heading * size^2 + iz * size + ix`` of ``c_j`` in the window centred on
    ``c_i``, value ``gains[i, j] * scale``. Targets outside the window are dropped."""
    pos = np.asarray(positions, dtype=np.float64)
    out = []
    for i in range(len(pos)):
        j = np.arange(i + 1, len(pos))
        idx = window_index(pos[j], pos[i], extent, size)
        ok = (idx >= 0).all(axis=1) & (idx < size).all(axis=1)
        j, idx = j[ok], idx[ok]
        flat = (np.asarray(headings)[j] * size + idx[:, 0]) * size + idx[:, 1]
        out.append((flat.astype(np.int32), (gains[i, j] * scale).astype(np.float32)))
    return out


def surface_labels(gt_points: np.ndarray, center_xz: np.ndarray, camera_y: float, camera_height: float,
                   cfg) -> tuple[np.ndarray, np.ndarray]:
    """The surface labels of one pose (agent at ``center_xz``, camera height ``camera_y``): ``(flat
    index (L,) int32, value (L,) float32)`` of the field cells (:func:`nbp.mapping.projection.surface_cells`)
    that hold at least one of the ground-truth surface points ``gt_points`` ``(N, 3)``, each
    ``cfg.value_scale``; every other cell of the field is labelled 0 (``dense`` in :func:`dense_value_target`)."""
    cells = surface_cells(gt_points, center_xz, camera_y, camera_height, cfg)
    flat = np.unique(cells[cells >= 0]).astype(np.int32)
    return flat, np.full(len(flat), cfg.value_scale, dtype=np.float32)


def obstacle_label(free, center_xz: np.ndarray, extent: float, size: int) -> np.ndarray:
    """``(size, size)`` bool, True where the agent cannot stand (not in the reachable free space,
    or outside the scene's grid), sampled at the cell centres of the window around ``center_xz``."""
    c = window_centres(center_xz, extent, size)
    return ~free.is_free(c.reshape(-1, 2)).reshape(size, size)


def dense_value_target(labels: tuple[np.ndarray, np.ndarray], n_headings: int, size: int,
                       dense: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Sparse labels -> ``(target (N_c, V, V) float32, mask (N_c, V, V) bool)``; a cell labelled
    twice keeps its last value. ``n_headings``: the value head's channels N_c. ``dense``: every cell
    is labelled, 0 where the sparse labels list none (the surface labels)."""
    flat, val = labels
    target = np.zeros(n_headings * size * size, dtype=np.float32)
    mask = np.full(n_headings * size * size, dense, dtype=bool)
    target[flat] = val
    mask[flat] = True
    return target.reshape(n_headings, size, size), mask.reshape(n_headings, size, size)
