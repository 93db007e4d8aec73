"""What each view of the pose lattice sees of the ground truth, as bitsets.

A *view* is a lattice point and a heading. Its *set* is the ground-truth points within
``coverage.epsilon`` of the points its camera hits on the true mesh: the coverage rule of the
simulator (:class:`nbp.mapping.coverage.CoverageTracker`), with two economies that make a view cost
about a millisecond:

- the camera is the agent's, sampled at every ``stride``-th pixel in both directions (a subset of
  the full image's rays, so a view's set is a subset of what the full frame covers: at stride 4 on
  Simple maps about 0.9 of it; ``coverage.pixel_stride`` is not applied); the hits are thinned to
  one per ``coverage.recon_voxel`` voxel, the first, as the simulator's reconstruction keeps them,
  so that at stride 1 (and pixel stride 1) a view's set is what the simulator's frame covers;
- the ground truth is a fixed random subsample of at most ``max_points`` points (all of them when
  there are fewer), so a set's share of the subsample estimates its share of the whole.

Sets are bitsets ``(n_words,)`` uint64 over the subsample: bit ``i % 64`` of word ``i // 64`` is
subsample point ``i``. They are rendered on demand for the lattice points asked for, in batches,
and kept: the lattice is the one through ``anchor_xz`` (every start of one lattice shares them).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from nbp.config import SimConfig
from nbp.lattice import lattice_coords
from nbp.mapping.coverage import CoverageTracker
from nbp.mapping.reconstruction import VoxelReconstruction
from nbp.pose import camera_to_world
from nbp.render.camera import pixel_rays
from nbp.render.raycast import RayCaster

#: Lattice points rendered per ray-casting call (bounds the rays held at once).
BATCH_POINTS = 24


def popcount(bits: np.ndarray) -> np.ndarray:
    """Set bits along the last axis of a uint64 array: ``(..., W) -> (...)`` int64."""
    return np.bitwise_count(bits).sum(axis=-1, dtype=np.int64)


def pack_ids(ids: np.ndarray, n: int) -> np.ndarray:
    """Bitset ``(ceil(n / 64),)`` uint64 of the ids ``ids`` (ints in ``[0, n)``)."""
    flags = np.zeros(((n + 63) // 64) * 64, dtype=bool)
    flags[np.asarray(ids, dtype=np.int64)] = True
    return np.packbits(flags, bitorder="little").view("<u8").astype(np.uint64, copy=False)


def unpack_ids(bits: np.ndarray) -> np.ndarray:
    """The ids set in bitset ``bits`` ``(W,)`` uint64, ascending."""
    flags = np.unpackbits(np.ascontiguousarray(bits, dtype="<u8").view(np.uint8), bitorder="little")
    return np.flatnonzero(flags)


class LatticeViews:
    """The ground-truth sets of the views of one scene's pose lattice.

    ``scene``: a :class:`nbp.scenes.scene.Scene`; ``config``: the simulator's settings (camera,
    coverage epsilon, move step, headings); ``anchor_xz``: a lattice point (world x, z metres, e.g.
    the start). ``stride``, ``max_points``, ``seed``: see the module docstring.
    """

    def __init__(self, scene, config: SimConfig, anchor_xz, stride: int = 4, max_points: int = 50_000,
                 seed: int = 0, raycaster: RayCaster | None = None):
        if stride < 1 or max_points < 1:
            raise ValueError("stride and max_points must be >= 1")
        self.config = config
        self.step = config.agent.move_step
        self.n_headings = config.agent.n_headings
        self.anchor = np.asarray(anchor_xz, dtype=np.float64).reshape(2)
        self.camera_y = float(scene.camera_y)
        self.stride = int(stride)
        gt = scene.gt_points
        if len(gt) > max_points:
            self.gt_ids = np.sort(np.random.default_rng(seed).choice(len(gt), max_points, replace=False))
        else:
            self.gt_ids = np.arange(len(gt))
        self.n_points = len(self.gt_ids)
        self._sub_of = np.full(len(gt), -1, dtype=np.int64)  # scene GT id -> subsample id, -1 = not in it
        self._sub_of[self.gt_ids] = np.arange(self.n_points)
        self.n_words = (self.n_points + 63) // 64
        self._tracker = CoverageTracker(gt[self.gt_ids], config.coverage.epsilon, parallel=False)
        self._voxels = VoxelReconstruction(config.coverage.recon_voxel)
        cam = config.camera
        grid = pixel_rays(cam).reshape(cam.height, cam.width, 3)
        s = self.stride
        rays = grid[s // 2::s, s // 2::s].reshape(-1, 3)
        self._zfac = 1.0 / np.linalg.norm(rays, axis=1)  # z-depth per unit of range, for max_range
        self._rays = rays * self._zfac[:, None]
        self._raycaster = raycaster or RayCaster(scene.mesh.vertices, scene.mesh.faces, backend=config.backend)
        self._row: dict[tuple[int, int], int] = {}
        self._bits = np.zeros((64, self.n_headings, self.n_words), dtype=np.uint64)  # rows [0, len(_row)) used
        self.rendered = 0  # views rendered so far

    # -- lattice coordinates ------------------------------------------------------------------
    def keys(self, xz: np.ndarray) -> np.ndarray:
        """``(n, 2)`` int64 lattice coordinates of world points ``xz`` ``(n, 2)`` (nearest point)."""
        return lattice_coords(xz, self.anchor, self.step)

    def world(self, keys: np.ndarray) -> np.ndarray:
        """``(n, 2)`` world x, z of lattice coordinates ``keys``."""
        return self.anchor + self.step * np.asarray(keys, dtype=np.float64).reshape(-1, 2)

    # -- sets -----------------------------------------------------------------------------------
    def bits(self, keys: np.ndarray) -> np.ndarray:
        """``(n, n_headings, n_words)`` uint64: the sets of the views of lattice points ``keys``
        ``(n, 2)`` int, one per heading (rendered now for the points not seen before)."""
        keys = np.asarray(keys, dtype=np.int64).reshape(-1, 2)
        missing = list(dict.fromkeys(k for k in map(tuple, keys.tolist()) if k not in self._row))
        for a in range(0, len(missing), BATCH_POINTS):
            self._render(missing[a:a + BATCH_POINTS])
        rows = np.fromiter((self._row[k] for k in map(tuple, keys.tolist())), dtype=np.int64, count=len(keys))
        return self._bits[rows]

    def covered_bits(self, covered: np.ndarray) -> np.ndarray:
        """Bitset ``(n_words,)`` of the subsample points covered in ``covered`` ``(N,)`` bool over
        all of the scene's ground-truth points (e.g. ``env.coverage.covered``)."""
        return pack_ids(np.flatnonzero(np.asarray(covered)[self.gt_ids]), self.n_points)

    def ids_bits(self, ids: np.ndarray) -> np.ndarray:
        """Bitset ``(n_words,)`` of the subsample points among the scene's ground-truth ids ``ids``
        (e.g. ``info["newly_covered"]``)."""
        sub = self._sub_of[np.asarray(ids, dtype=np.int64)]
        return pack_ids(sub[sub >= 0], self.n_points)

    # -- keeping them --------------------------------------------------------------------------
    def _identity(self) -> dict:
        """What the sets depend on besides the scene: a stored copy is used only when all agree."""
        cfg = self.config
        return {"anchor": [round(float(v), 6) for v in self.anchor], "step": self.step, "n_headings": self.n_headings,
                "stride": self.stride, "n_points": self.n_points, "camera": repr(cfg.camera),
                "epsilon": cfg.coverage.epsilon, "voxel": cfg.coverage.recon_voxel, "camera_y": self.camera_y}

    def save(self, path: str | Path) -> None:
        """Write the sets rendered so far to ``path`` (``.npz``, replaced atomically)."""
        import json

        from nbp.io import atomic_write_bytes

        keys = np.array(list(self._row), dtype=np.int64).reshape(-1, 2)
        rows = np.fromiter(self._row.values(), dtype=np.int64, count=len(self._row))
        buf = io.BytesIO()
        np.savez_compressed(buf, keys=keys, bits=self._bits[rows], identity=json.dumps(self._identity()))
        atomic_write_bytes(Path(path), buf.getvalue())

    def load(self, path: str | Path) -> bool:
        """Add the sets stored in ``path`` by :meth:`save` for these settings; ``False`` (nothing
        added) when the file is missing, unreadable or of other settings."""
        import json

        try:
            with np.load(Path(path)) as d:
                if json.loads(str(d["identity"])) != self._identity():
                    return False
                keys, bits = d["keys"], d["bits"]
        except (OSError, ValueError, KeyError):
            return False
        new = [i for i, k in enumerate(map(tuple, keys.tolist())) if k not in self._row]
        if new:
            self._store([tuple(k) for k in keys[new].tolist()], bits[new])
        return True

    def _store(self, keys: list[tuple[int, int]], bits: np.ndarray) -> None:
        base = len(self._row)
        if base + len(keys) > len(self._bits):  # grow by doubling: a map's worth of rows is copied a few times
            grown = np.zeros((2 * (base + len(keys)),) + self._bits.shape[1:], dtype=np.uint64)
            grown[:base] = self._bits[:base]
            self._bits = grown
        self._bits[base:base + len(keys)] = bits
        for i, k in enumerate(keys):
            self._row[k] = base + i

    def _render(self, keys: list[tuple[int, int]]) -> None:
        xz = self.world(np.array(keys))
        h = self.n_headings
        origins, dirs = [], []
        for x, z in xz:
            position = np.array([x, self.camera_y, z])
            for k in range(h):
                m = camera_to_world(position, 2.0 * np.pi * k / h)
                dirs.append(self._rays @ m[:3, :3].T)
                origins.append(np.broadcast_to(position, self._rays.shape))
        o, d = np.concatenate(origins), np.concatenate(dirs)
        t, _ = self._raycaster.intersect(o, d)
        n_rays = len(self._rays)
        t = t.reshape(len(keys) * h, n_rays)
        ok = np.isfinite(t) & (t * self._zfac[None, :] <= self.config.camera.max_range)
        hits = (o + d * np.where(np.isfinite(t), t, 0.0).reshape(-1)[:, None]).reshape(len(keys) * h, n_rays, 3)
        new = np.zeros((len(keys), h, self.n_words), dtype=np.uint64)
        tracker, voxels = self._tracker, self._voxels
        for v in range(len(keys) * h):
            tracker.reset()
            voxels.reset()
            voxels.add(hits[v][ok[v]].astype(np.float32))
            ids = tracker.update(voxels.points)
            new[v // h, v % h] = pack_ids(ids, self.n_points)
        self._store(keys, new)
        self.rendered += len(keys) * h
