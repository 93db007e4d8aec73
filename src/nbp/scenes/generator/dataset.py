"""Writing generated maps to disk (atomic, resumable, parallel) and reading dataset statistics.

Layout: ``<out>/<level>/<split>/<level>_<seed:06d>/{mesh.obj, meta.json}``. Map ``i`` of a call
(``0 <= i < count``) has seed ``seed + i``; the first ``round(split * count)`` go to ``train``, the
rest to ``test``.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nbp.errors import NbpError
from nbp.scenes.generator.level import generate_map
from nbp.scenes.generator.params import level_params


@dataclass(frozen=True)
class MapJob:
    level: str
    seed: int
    split: str
    folder: str
    overrides: tuple  # sorted (key, value) pairs


#: Maps one call may plan: the plan is built before the first map (1e5 jobs take a few seconds).
MAX_COUNT = 100_000


def map_name(level: str, seed: int) -> str:
    return f"{level}_{seed:06d}"


def plan_dataset(level: str, count: int, seed: int, out: str | Path, split: float = 0.7,
                 overrides: dict | None = None) -> list[MapJob]:
    """The maps of ``nbp dataset generate``, validated (bad input -> NbpError)."""
    if isinstance(count, bool) or not isinstance(count, int) or count <= 0:
        raise NbpError(f"--count must be a positive integer, got {count!r}")
    if count > MAX_COUNT:
        raise NbpError(f"--count {count} is above {MAX_COUNT:,} maps a call; generate in several calls "
                       "(consecutive --seed ranges)")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise NbpError(f"--seed must be a non-negative integer, got {seed!r}")
    if not 0.0 <= split <= 1.0:
        raise NbpError(f"--split must be the train share in [0, 1], got {split}")
    level_params(level, overrides)  # validates level and overrides
    n_train = int(round(split * count))
    ov = tuple(sorted((overrides or {}).items()))
    root = Path(out) / level
    jobs = []
    for i in range(count):
        s = seed + i
        part = "train" if i < n_train else "test"
        jobs.append(MapJob(level, s, part, str(root / part / map_name(level, s)), ov))
        other = root / ("test" if part == "train" else "train") / map_name(level, s)
        if other.exists():  # the same map in both splits would leak test maps into training
            raise NbpError(f"{other} exists: map {map_name(level, s)} would be in both splits; a map keeps its "
                           f"split (use the --count and --split of the earlier call) or use another --out")
    return jobs


def is_complete(job: MapJob) -> bool:
    """A folder with a mesh and a meta of the same level, seed and parameters. A folder of the same
    map made with other parameters is an error (it would mix two datasets)."""
    folder = Path(job.folder)
    meta_path = folder / "meta.json"
    if not (meta_path.exists() and (folder / "mesh.obj").exists()):
        return False
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    if meta.get("level") != job.level or meta.get("seed") != job.seed:
        return False
    if meta.get("params") != level_params(job.level, dict(job.overrides)):
        raise NbpError(f"{folder} was generated with other parameters; use another --out or remove it")
    return True


def write_map(job: MapJob) -> dict:
    """Generate one map and write it atomically (a temporary folder renamed into place)."""
    m = generate_map(job.level, job.seed, dict(job.overrides))
    folder = Path(job.folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = folder.parent / f".{folder.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        tmp.mkdir()
        (tmp / "mesh.obj").write_text(m.obj_text())
        (tmp / "meta.json").write_text(json.dumps(m.meta, indent=1) + "\n")
        if folder.exists():  # an incomplete earlier attempt
            shutil.rmtree(folder)
        os.replace(tmp, folder)
    except OSError as exc:  # a full disk: no half-written map is left, and the error names the map
        shutil.rmtree(tmp, ignore_errors=True)
        raise NbpError(f"cannot write {folder}: {exc.strerror or exc}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {"name": folder.name, "floor_space": m.meta["floor_space"],
            "navigation_complexity": m.meta["navigation_complexity"], "triangles": m.meta["triangles"]}


def _remove_stale_temporaries(folder: Path) -> None:
    """Remove the temporary map folders (``.<name>.tmp-<pid>``) of killed runs; those of a live
    process (another generation into the same folder) are left alone."""
    for tmp in folder.glob(".*.tmp-*") if folder.is_dir() else []:
        pid = tmp.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(tmp, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _run(job: MapJob):
    try:
        return write_map(job), None
    except NbpError as exc:
        return None, str(exc)


def generate_dataset(jobs: list[MapJob], workers: int | None = None, progress: bool = True) -> tuple[int, int]:
    """Write the maps of ``jobs`` that are not complete yet. Returns (written, kept)."""
    for folder in {Path(j.folder).parent for j in jobs}:
        _remove_stale_temporaries(folder)
    todo = [j for j in jobs if not is_complete(j)]
    kept = len(jobs) - len(todo)
    if not todo:
        return 0, kept
    workers = max(1, min(workers or os.cpu_count() or 1, len(todo)))
    bar = None
    if progress:
        from nbp.progress import progress_bar

        bar = progress_bar(total=len(todo), desc=f"generating {jobs[0].level}", unit="map")
    done = 0
    try:
        if workers == 1:
            results = map(_run, todo)
        else:
            from nbp.workers import LOCAL, ordered_map

            # this machine's processes whatever --executor says: the maps are written where the driver reads them
            results = ordered_map(_run, todo, workers, what="map generation", executor=LOCAL)
        for res, err in results:
            if err is not None:
                raise NbpError(err)
            done += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(res["name"])
    finally:
        if bar is not None:
            bar.close()
        if workers > 1:  # stops the workers at once; maps in progress are temporaries, removed by the next run
            results.close()
    return done, kept


# ------------------------------------------------------------------------------------------- stats


def find_maps(root: str | Path) -> list[Path]:
    """The scenes under ``root``, sorted, as ``nbp evaluate --scenes`` finds them
    (:func:`nbp.scenes.discovery.discover_scenes`): a dataset's or a folder's scene folders, or its
    loose mesh files, or ``root`` itself when it is one scene (a folder or a mesh file)."""
    from nbp.scenes.discovery import discover_scenes

    return discover_scenes(root)


def map_stats(folder: Path, recompute: bool = False, up: str | None = None, scale: float | None = None) -> dict:
    """Floor space, navigation complexity and triangle count of one scene (a folder or a mesh
    file): from its meta.json, or recomputed from the mesh at the generator's 0.1 m grid (always
    when ``up`` or ``scale`` are given: they read the mesh otherwise than its meta.json's figures did)."""
    from nbp.scenes.scene import find_mesh, read_meta

    folder = Path(folder)
    meta = read_meta(find_mesh(folder))
    need = (recompute or up is not None or scale is not None
            or any(k not in meta for k in ("floor_space", "navigation_complexity", "triangles")))
    if need:
        from nbp.config import CoverageConfig
        from nbp.scenes.generator.level import CHECK_AGENT
        from nbp.scenes.navigation import floor_space, navigation_complexity
        from nbp.scenes.scene import load_scene

        scene = load_scene(folder, CHECK_AGENT, CoverageConfig(gt_spacing=1.0, gt_max_points=1000), up=up, scale=scale)
        origin = scene.reference_start
        meta = dict(meta)
        meta["floor_space"] = floor_space(scene.free)
        meta["navigation_complexity"] = navigation_complexity(scene.free, origin=origin)
        meta["triangles"] = int(len(scene.mesh.faces))
    split = folder.parent.name if folder.parent.name in ("train", "test", "val") else "-"
    # a generated dataset's <level>/<split>/<map>; an imported or loose scene has no level
    level = meta.get("level") or (folder.parent.parent.name if split != "-" else "-")
    try:
        return {"map": folder.name if folder.is_dir() else folder.stem, "level": str(level), "split": split,
                "floor_space": float(meta["floor_space"]), "navigation_complexity": float(meta["navigation_complexity"]), "triangles": int(meta["triangles"])}
    except (TypeError, ValueError) as exc:
        raise NbpError(f"cannot read the statistics of {folder}: {exc}") from None


def stats_table(rows: list[dict], by_split: bool = False) -> tuple[str, list[dict]]:
    """Table 1 for a list of :func:`map_stats` rows, grouped by level (and split)."""
    order = {"simple": 0, "normal": 1, "hard": 2, "insane": 3}
    groups: dict = {}
    for r in rows:
        key = (r["level"], r["split"] if by_split else "all")
        groups.setdefault(key, []).append(r)
    summary = []
    for key in sorted(groups, key=lambda k: (order.get(k[0], 9), k[0], k[1])):
        g = groups[key]
        fs = np.array([r["floor_space"] for r in g])
        nc = np.array([r["navigation_complexity"] for r in g])
        tri = np.array([r["triangles"] for r in g])
        summary.append({"level": key[0], "split": key[1], "scenes": len(g), "floor_space_total": float(fs.sum()),
                        "floor_space_mean": float(fs.mean()), "floor_space_std": float(fs.std()),
                        "navigation_complexity_mean": float(nc.mean()), "navigation_complexity_std": float(nc.std()),
                        "navigation_complexity_min": float(nc.min()), "navigation_complexity_max": float(nc.max()),
                        "triangles_mean": float(tri.mean())})
    head = "| level | split | scenes | floor space total (m2) | floor space mean (m2) | navigation complexity mean (min-max) | triangles mean |"
    lines = [head, "|---|---|---|---|---|---|---|"]
    for s in summary:
        lines.append(f"| {s['level']} | {s['split']} | {s['scenes']} | {s['floor_space_total'] / 1000:.2f}k | "
                     f"{s['floor_space_mean']:.0f} (sd {s['floor_space_std']:.0f}) | "
                     f"{s['navigation_complexity_mean']:.2f} ({s['navigation_complexity_min']:.1f}-"
                     f"{s['navigation_complexity_max']:.1f}) | {s['triangles_mean']:.0f} |")
    return "\n".join(lines), summary
