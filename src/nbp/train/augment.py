"""Symmetry augmentation of training samples: the 8 rotations and reflections of the square window.

Every map of a sample (encoder input, value labels, obstacle label) is a square window centred on
the agent and aligned with the world axes, indexed ``[iz, ix]`` (:mod:`nbp.mapping.projection`).
Turning or mirroring the world about the vertical through the agent turns or mirrors all of them
the same way and permutes the value map's heading channels: heading ``k`` looks along
``(dx, dz) = (cos 2 pi k / N_c, sin 2 pi k / N_c)`` (:func:`nbp.pose.camera_to_world`). Indoor
levels have no preferred direction, so each transformed sample is as likely as the original; the
value map's heading channels, whose labels differ by a fraction of a label unit, see each
arrangement of walls under 8 orientations instead of one.

Exact up to cell boundaries: :func:`nbp.mapping.projection.window_index` puts a point on a boundary
in the upper cell, so under a mirror the points exactly in line with the agent along an axis (the
agent's own row and column of the lattice, and every 5th lattice row at the default 1.5 m / 0.625 m)
move one cell further than the others: their labels land in a cell the policy never reads, and the
past positions of the input's trajectory image one cell off.
"""

from __future__ import annotations

import numpy as np

#: The transforms, as bits: 1 = swap the z and x axes, 2 = mirror x, 4 = mirror z (applied in that order).
N_TRANSFORMS = 8


def heading_permutation(transform: int, n_headings: int) -> np.ndarray:
    """``(n_headings,)`` int64: heading ``k`` becomes heading ``perm[k]`` under ``transform``
    (``n_headings`` a multiple of 4, so that every transform maps headings onto headings)."""
    if n_headings % 4:
        raise ValueError("symmetry augmentation needs a number of headings divisible by 4")
    theta = 2.0 * np.pi * np.arange(n_headings) / n_headings
    dx, dz = np.cos(theta), np.sin(theta)
    if transform & 1:
        dx, dz = dz, dx
    if transform & 2:
        dx = -dx
    if transform & 4:
        dz = -dz
    return np.round(np.arctan2(dz, dx) / (2.0 * np.pi / n_headings)).astype(np.int64) % n_headings


def transform_maps(maps: np.ndarray, transform: int) -> np.ndarray:
    """``maps`` ``(..., Z, X)`` (square) under ``transform``: a view, not a copy."""
    if transform & 1:
        maps = np.swapaxes(maps, -1, -2)
    if transform & 2:
        maps = maps[..., ::-1]
    if transform & 4:
        maps = maps[..., ::-1, :]
    return maps


def transform_sample(inputs: np.ndarray, value_target: np.ndarray, value_mask: np.ndarray, obstacle: np.ndarray,
                     transform: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One sample under ``transform``: ``inputs`` ``(C, S, S)``, ``value_target`` / ``value_mask``
    ``(N_c, V, V)`` (channel = heading), ``obstacle`` ``(O, O)``; contiguous copies."""
    perm = heading_permutation(transform, value_target.shape[0])
    vt, vm = np.empty_like(value_target), np.empty_like(value_mask)
    vt[perm] = transform_maps(value_target, transform)
    vm[perm] = transform_maps(value_mask, transform)
    return (np.ascontiguousarray(transform_maps(inputs, transform)), vt, vm,
            np.ascontiguousarray(transform_maps(obstacle, transform)))
