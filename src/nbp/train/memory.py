"""The replay memory of online training, on disk.

Layout of a memory folder::

    index.json            the committed state (atomically replaced): format, version, sizes,
                          the list of shards and the validation rows
    shards/<name>.npz     one trajectory's samples (written to a temporary name, then renamed)

A shard (``numpy.savez_compressed``) holds ``n`` samples:

==============  ==========================  =================================================
key             shape, dtype                meaning
==============  ==========================  =================================================
``inputs``      (n, K+1, S, S) uint16       encoder input: point counts per height slice, then
                                            visit counts (clipped at 65535), rows = world Z
``obstacle``    (n, ceil(O*O/8)) uint8      ``numpy.packbits`` of the (O, O) obstacle label
``label_ptr``   (n + 1,) int64              sample i's value labels are ``[ptr[i], ptr[i+1])``
``label_index`` (L,) int32                  ``heading * V^2 + iz * V + ix`` in its value map
``label_value`` (L,) float32                coverage gain x ``value_scale``
``step``        (n,) int16                  time step of the sample in its trajectory (= row)
``uid``         (n,) int64                  unique sample id (``shard id * 2^20 + row``)
``meta``        () str                      JSON: scene, iteration, trajectory, seed, coverage
==============  ==========================  =================================================

An entry of ``index.json["shards"]`` is ``{"name", "id", "n", "iteration", "scene", "trajectory",
"min_step"}`` (plus ``final_coverage`` of the trajectory); samples with ``step < min_step`` (the curriculum's first steps) are not part of the
memory. ``index.json["val"]`` maps shard names to the rows held out for validation. A shard not
listed in the index (a run killed while writing) is ignored and rewritten.
"""

from __future__ import annotations

import io
import json
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from nbp.errors import NbpError
from nbp.io import atomic_write_bytes, atomic_write_text

FORMAT = "nbp-replay"
VERSION = 1


def _atomic_json(path: Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1))  # a full disk: one line naming the file, no temporary left


def pack_samples(inputs: np.ndarray, obstacles: np.ndarray, labels: list[tuple[np.ndarray, np.ndarray]],
                 steps: np.ndarray, meta: dict) -> dict:
    """Arrays of a shard from ``inputs`` ``(n, K+1, S, S)`` counts, ``obstacles`` ``(n, O, O)``
    bool, per-sample sparse ``labels`` and ``steps`` ``(n,)`` (``uid`` is filled in on commit)."""
    n = len(inputs)
    if not np.array_equal(np.asarray(steps), np.arange(n)):
        raise ValueError("a shard holds one sample per time step, in order")
    ptr = np.zeros(n + 1, dtype=np.int64)
    ptr[1:] = np.cumsum([len(f) for f, _ in labels])
    return {
        "inputs": np.clip(inputs, 0, 65535).astype(np.uint16),
        "obstacle": np.packbits(obstacles.reshape(n, -1).astype(bool), axis=1),
        "label_ptr": ptr,
        "label_index": np.concatenate([f for f, _ in labels]).astype(np.int32) if n else np.zeros(0, np.int32),
        "label_value": np.concatenate([v for _, v in labels]).astype(np.float32) if n else np.zeros(0, np.float32),
        "step": np.asarray(steps, dtype=np.int16),
        "meta": np.array(json.dumps(meta)),
    }


class ReplayMemory:
    """A replay memory folder (created if missing). ``sizes``: the model sizes it holds
    (``input_channels``, ``input_size``, ``value_size``, ``n_headings``, ``obstacle_size``); an
    existing memory of other sizes is an error."""

    def __init__(self, root: str | Path, sizes: dict, writer: bool = True):
        self.root = Path(root)
        self.sizes = dict(sizes)
        path = self.root / "index.json"
        if not writer:  # a reader beside the process that writes (the other ranks of a parallel run)
            if not path.exists():
                raise NbpError(f"replay memory {self.root} has no index.json: the run folder must be on a file "
                               "system every process sees")
            self.reload()
            return
        (self.root / "shards").mkdir(parents=True, exist_ok=True)
        for tmp in (self.root / "shards").glob(".*.tmp*"):  # a shard write killed half-way
            tmp.unlink(missing_ok=True)
        if path.exists():
            self.reload()
        else:
            self.index = {"format": FORMAT, "version": VERSION, "sizes": self.sizes, "shards": [], "val": {}}
            self._save()

    def reload(self) -> None:
        """Read ``index.json`` again (a reader, after the writer committed more)."""
        path = self.root / "index.json"
        try:
            self.index = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise NbpError(f"replay memory index {path} is unreadable: {exc}") from None
        if self.index.get("format") != FORMAT or self.index.get("version") != VERSION:
            raise NbpError(f"{path} is not an nbp replay memory (version {VERSION})")
        if self.index.get("sizes") != self.sizes:
            raise NbpError(f"replay memory {self.root} holds samples of other sizes {self.index.get('sizes')}")

    def _save(self) -> None:
        _atomic_json(self.root / "index.json", self.index)

    # -- writing ------------------------------------------------------------------------------
    def has(self, name: str) -> bool:
        return any(s["name"] == name for s in self.index["shards"])

    def commit(self, name: str, arrays: dict, iteration: int, scene: str, trajectory: int, min_step: int,
               extra: dict | None = None) -> dict:
        """Write a shard and list it in the index (a shard already listed is left as it is);
        ``extra`` (JSON-able) is stored in its index entry."""
        if self.has(name):
            return next(s for s in self.index["shards"] if s["name"] == name)
        sid = 1 + max((s["id"] for s in self.index["shards"]), default=-1)
        n = len(arrays["step"])
        arrays = dict(arrays)
        arrays["uid"] = sid * (1 << 20) + np.arange(n, dtype=np.int64)
        data = io.BytesIO()  # written whole or not at all, like the index
        np.savez_compressed(data, **arrays)
        atomic_write_bytes(self.root / "shards" / f"{name}.npz", data.getbuffer())
        entry = {"name": name, "id": sid, "n": n, "iteration": iteration, "scene": scene, "trajectory": trajectory,
                 "min_step": min_step, **(extra or {})}
        self.index["shards"].append(entry)
        self._save()
        return entry

    def set_validation(self, rows: dict[str, list[int]]) -> None:
        self.index["val"] = {k: sorted(int(r) for r in v) for k, v in rows.items()}
        self._save()

    # -- reading ------------------------------------------------------------------------------
    def rows(self, iterations: set[int] | None = None, exclude_val: bool = True) -> list[tuple[str, int]]:
        """``(shard name, row)`` of the memory's samples (of the given iterations), in index order."""
        out = []
        for s in self.index["shards"]:
            if iterations is not None and s["iteration"] not in iterations:
                continue
            val = set(self.index["val"].get(s["name"], [])) if exclude_val else set()
            for r in range(s["n"]):  # row r is time step r of the trajectory
                if r in val or r < s["min_step"]:
                    continue
                out.append((s["name"], r))
        return out

    def val_rows(self) -> list[tuple[str, int]]:
        return [(k, r) for k, v in self.index["val"].items() for r in v]

    def load(self, name: str) -> dict:
        try:
            with np.load(self.root / "shards" / f"{name}.npz") as d:
                return {k: d[k] for k in d.files}
        except Exception as exc:
            raise NbpError(f"replay shard {name} is unreadable: {exc}") from None

    def gather(self, rows: list[tuple[str, int]]) -> dict:
        """The samples ``rows`` as arrays: ``inputs`` (n, K+1, S, S) uint16, ``obstacle`` (n, O, O)
        bool, ``labels`` list of (index, value), ``step`` (n,), ``uid`` (n,)."""
        by_shard: dict[str, list[int]] = {}
        for pos, (name, r) in enumerate(rows):
            by_shard.setdefault(name, []).append(pos)
        n = len(rows)
        c, s, o = self.sizes["input_channels"], self.sizes["input_size"], self.sizes["obstacle_size"]
        inputs = np.zeros((n, c, s, s), dtype=np.uint16)
        obstacle = np.zeros((n, o, o), dtype=bool)
        labels: list = [None] * n
        step = np.zeros(n, dtype=np.int16)
        uid = np.zeros(n, dtype=np.int64)
        def fill(item):
            name, positions = item
            d = self.load(name)
            for pos in positions:
                r = rows[pos][1]
                inputs[pos] = d["inputs"][r]
                obstacle[pos] = np.unpackbits(d["obstacle"][r], count=o * o).reshape(o, o).astype(bool)
                a, b = d["label_ptr"][r], d["label_ptr"][r + 1]
                labels[pos] = (d["label_index"][a:b], d["label_value"][a:b])
                step[pos] = d["step"][r]
                uid[pos] = d["uid"][r]

        # Decompressing the shards dominates; zlib releases the GIL, so threads overlap it.
        with ThreadPoolExecutor(max(1, min(4, os.cpu_count() or 1))) as pool:
            list(pool.map(fill, by_shard.items()))
        return {"inputs": inputs, "obstacle": obstacle, "labels": labels, "step": step, "uid": uid}

    def bytes_on_disk(self) -> int:
        """Bytes of the committed shards (not the temporaries of a write in progress or killed)."""
        return sum(p.stat().st_size for p in (self.root / "shards").glob("*.npz") if not p.name.startswith("."))

    def __len__(self) -> int:
        """The samples training can draw (:meth:`rows`): not the held-out validation ones, nor the
        curriculum's skipped first steps, which the shard files hold but no iteration ever draws."""
        return len(self.rows())
