"""Training-sample augmentation by the symmetries of the square window (`TrainConfig.augment`).

Every map of a sample (encoder input, value-map target and mask, obstacle target) is an
axis-aligned window centred on the agent, and the height slices do not depend on the direction
of x or z. Turning the scene a quarter turn about the agent's vertical axis, or mirroring it,
therefore turns a sample into the sample of another valid scene: the same arrays rotated or
flipped, with the value map's heading channels permuted the same way. The 8 transforms form the
dihedral group of the square; transform ``t`` is ``flip = t >= 4`` (mirror x, i.e. reverse the
columns) followed by ``t % 4`` quarter turns (``torch.rot90`` over the last two axes, rows = z,
columns = x, see docs/conventions.md). The camera's field of view is left-right symmetric and
the move set is closed under these maps, so the labels stay exact.

One inexactness: a map cell is found by flooring, so a point lying exactly on a cell boundary
(lattice points are, where a multiple of ``move_step`` is a multiple of the cell size, e.g. on the
agent's own row and column) belongs to the cell on its + side, and after a mirror of that axis
its label lands in the neighbouring cell instead. With the shipped sizes those cells never hold a
lattice point, so planning never reads them: such labels are lost to the read cell, not put where
they mislead.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from nbp.errors import NbpError

N_TRANSFORMS = 8


def transform_offset(t: int, dx: float, dz: float) -> tuple[float, float]:
    """World ``(dx, dz)`` offset from the agent after transform ``t`` (what happens to a point)."""
    if t >= 4:
        dx = -dx
    for _ in range(t % 4):  # torch.rot90 moves element [i, j] to [n-1-j, i]: (dz, dx) -> (-dx, dz)
        dx, dz = dz, -dx
    return dx, dz


def heading_permutation(t: int, n_headings: int) -> np.ndarray:
    """``(n_headings,)`` int64: heading ``h`` of a sample is heading ``perm[h]`` after transform ``t``.

    Headings look along ``(cos(2 pi h / n), sin(2 pi h / n))`` in (x, z); quarter turns need
    ``n % 4 == 0`` and mirrors an even ``n``.
    """
    if (t % 4 and n_headings % 4) or (t >= 4 and n_headings % 2):
        raise NbpError(f"augment: transform {t} needs a number of headings divisible by "
                       f"{4 if t % 4 else 2}, got {n_headings}")
    step = 2 * math.pi / n_headings
    perm = np.empty(n_headings, dtype=np.int64)
    for h in range(n_headings):
        dx, dz = transform_offset(t, math.cos(h * step), math.sin(h * step))
        perm[h] = round(math.atan2(dz, dx) / step) % n_headings
    return perm


def _apply(a: torch.Tensor, t: int) -> torch.Tensor:
    if t >= 4:
        a = torch.flip(a, dims=(-1,))
    return torch.rot90(a, t % 4, dims=(-2, -1)) if t % 4 else a


def augment_batch(transforms: np.ndarray, x: torch.Tensor, value_target: torch.Tensor, value_mask: torch.Tensor,
                  obstacle_target: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Apply transform ``transforms[i]`` (ints in ``[0, 8)``) to sample ``i`` of a batch.

    ``x`` ``(B, K+1, S, S)``, ``value_target`` / ``value_mask`` ``(B, N_c, V, V)``,
    ``obstacle_target`` ``(B, O, O)``: the tensors of :func:`nbp.train.loop.to_batch`; new tensors
    of the same shapes are returned.
    """
    n_headings = value_target.shape[1]
    x, vt, vm, ot = x.clone(), value_target.clone(), value_mask.clone(), obstacle_target.clone()
    for t in np.unique(transforms):
        t = int(t)
        if t == 0:
            continue
        idx = torch.from_numpy(np.flatnonzero(transforms == t)).to(x.device)
        inverse = torch.from_numpy(np.argsort(heading_permutation(t, n_headings))).to(x.device)
        x[idx] = _apply(x[idx], t)
        # channel perm[h] of the result is channel h of the sample: take channel inverse[c] for c
        vt[idx] = _apply(vt[idx][:, inverse], t)
        vm[idx] = _apply(vm[idx][:, inverse], t)
        ot[idx] = _apply(ot[idx], t)
    return x, vt, vm, ot


def transform_points(t: int, points: np.ndarray, center_xz: np.ndarray) -> np.ndarray:
    """``(N, 3)`` world points (or ``(N, 2)`` (x, z)) turned by transform ``t`` about ``center_xz``:
    the scene whose encoder input is ``_apply(input, t)``. Heights are kept."""
    points = np.asarray(points, dtype=np.float64)
    out = points.copy()
    xi, zi = (0, 2) if points.shape[-1] == 3 else (0, 1)
    dx, dz = transform_offset(t, points[..., xi] - center_xz[0], points[..., zi] - center_xz[1])
    out[..., xi], out[..., zi] = center_xz[0] + dx, center_xz[1] + dz
    return out


def undo_map(a: torch.Tensor, t: int) -> torch.Tensor:
    """The inverse of the array map of transform ``t`` over the last two axes: a window map of the
    turned scene (e.g. an obstacle map, cells covering the same region) back in the scene's frame."""
    if t % 4:
        a = torch.rot90(a, -(t % 4), dims=(-2, -1))
    return torch.flip(a, dims=(-1,)) if t >= 4 else a


def value_gather(t: int, size: int, extent: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    """``(rows, cols)`` ``(size, size)`` int64: cell ``[i, j]`` of a value map of the scene is read at
    ``[rows[i, j], cols[i, j]]`` of the value map of the scene turned by ``t`` (heading channels
    apart: channel ``h`` there is ``heading_permutation(t)[h]``).

    A lattice point (offsets from the agent that are multiples of ``step``) is labelled in the cell
    holding it by flooring; one lying on a cell boundary is therefore labelled, in the turned scene,
    in another cell than the array map would put it (see the module docstring). So each cell is
    represented by the lattice point it holds (cells narrower than ``step`` hold at most one) or by
    its centre, that offset is turned, and the cell of the turned offset is the one read.
    """
    cell = extent / size
    lo = np.arange(size) * cell - 0.5 * extent
    k = np.ceil(lo / step - 1e-9)
    rep = np.where(k * step < lo + cell - 1e-9, k * step, lo + 0.5 * cell)  # per-axis offset of a cell
    dz, dx = np.meshgrid(rep, rep, indexing="ij")
    tx, tz = transform_offset(t, dx, dz)
    cols = np.floor((tx + 0.5 * extent) / cell + 1e-9).astype(np.int64)
    rows = np.floor((tz + 0.5 * extent) / cell + 1e-9).astype(np.int64)
    return np.clip(rows, 0, size - 1), np.clip(cols, 0, size - 1)
