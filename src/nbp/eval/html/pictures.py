"""The report's pictures of a results folder: its coverage curves, and top-down pictures of the
episodes of its first scenes, replayed from their poses through the simulator (deterministic) to
colour the surface covered and missed."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

from nbp.errors import NbpError, NbpWarning
from nbp.eval.html.folder import ResultsFolder
from nbp.eval.html.tables import safe_name


def picture_name(scene: str, policy: str, trajectory_index: int) -> str:
    """Where an episode's top-down picture lies in its section's folder."""
    return f"topdown/{safe_name(scene)}__{safe_name(policy)}__{trajectory_index}.png"


def scene_paths(folder: ResultsFolder) -> dict[str, Path]:
    """Scene name in the episode files -> its mesh path, found below the folder's ``--scenes``
    (as given, relative to the working directory) or its own ``scenes`` folder (the demo's)."""
    from nbp.eval.benchmark import discover_scenes, scene_key

    found: dict[str, Path] = {}
    roots = [Path(folder.config["scenes"])] if isinstance(folder.config.get("scenes"), str) else []
    roots.append(folder.path / "scenes")
    for root in roots:
        if not root.exists():
            continue
        try:
            split = folder.config.get("split") if isinstance(folder.config.get("split"), str) else None
            for p in discover_scenes(root, split):
                found.setdefault(scene_key(p, root), p)
        except (NbpError, OSError):
            continue
    return found


def pictured(folder: ResultsFolder, picture_scenes: int) -> dict[str, list[dict]]:
    """Scene -> the episodes to draw: of the first ``picture_scenes`` scenes (by name), each
    policy's episode from the lowest start index that every policy of the scene ran (the same
    start across the policies), else each policy's lowest."""
    by_scene: dict[str, list[dict]] = {}
    for r in folder.episodes:
        by_scene.setdefault(r["scene"], []).append(r)
    chosen = {}
    for scene in sorted(by_scene)[:max(picture_scenes, 0)]:
        rows = by_scene[scene]
        present = {r["policy"] for r in rows}
        policies = [p for p in folder.policies if p in present] + sorted(present - set(folder.policies))
        common = set.intersection(*({r["trajectory_index"] for r in rows if r["policy"] == p} for p in policies))
        picks = []
        for p in policies:
            mine = sorted((r for r in rows if r["policy"] == p), key=lambda r: r["trajectory_index"])
            first = min(common) if common else mine[0]["trajectory_index"]
            picks.append(next(r for r in mine if r["trajectory_index"] == first))
        chosen[scene] = picks
    return chosen


def replay_episode(env, episode: dict):
    """Replay ``episode`` (an episode file's dict: ``start``, ``trajectory`` ``[[x, z, heading], ...]``
    in metres and heading indices) in ``env`` by its poses: each step's move is the lattice move
    between two consecutive poses (a refused move kept the pose: replayed as staying, which the
    simulator renders alike). Returns ``(covered (N,) bool over the scene's ground-truth points,
    the largest difference of the replayed coverage curve from the recorded one)``."""
    import numpy as np

    from nbp.pose import Pose
    from nbp.sim.motion import move_between

    n = env.config.agent.n_headings
    s = episode["start"]
    env.reset(start=Pose(float(s["x"]), env.scene.camera_y, float(s["z"]), int(s["heading"]), n))
    poses = episode["trajectory"]
    for a, b in zip(poses[:-1], poses[1:]):
        if env.step_count >= env.config.max_steps:
            break
        move = move_between(np.asarray(a[:2], dtype=np.float64), np.asarray(b[:2], dtype=np.float64),
                            env.config.agent.move_step)
        env.step((move, int(b[2]) % n))
    recorded, replayed = episode["coverage_curve"], env.coverage_curve
    gap = max((abs(x - y) for x, y in zip(recorded, replayed)), default=0.0)
    if len(recorded) != len(replayed):
        gap = max(gap, 1.0)
    return env.coverage.covered.copy(), float(gap)


def draw_pictures(folder: ResultsFolder, section: Path, out: Path, picture_scenes: int, bar) -> tuple[dict, list[str]]:
    """Draw the top-down pictures of :func:`pictured` into ``section/topdown``; returns (scene ->
    [(episode, picture path relative to ``out`` or None, caption)], notes for the page)."""
    from nbp.config import SimConfig
    from nbp.scenes.scene import load_scene
    from nbp.sim.env import ExplorationEnv
    from nbp.viz.topdown import episode_picture

    chosen = pictured(folder, picture_scenes)
    notes = []
    if not chosen:
        return {}, notes
    try:
        sim = SimConfig.from_dict(folder.config["sim"])
    except (NbpError, TypeError, ValueError) as exc:
        return {}, [f"no top-down pictures: the folder's simulator settings do not load ({exc})"]
    paths = scene_paths(folder)
    missing = [s for s in chosen if s not in paths]
    if missing:
        notes.append(f"no top-down pictures of {', '.join(missing)}: its scene files were not found below "
                     f"{folder.config.get('scenes', '?')} (relative to the working directory) or "
                     f"{folder.path / 'scenes'}")
    drawn: dict[str, list] = {}
    mesh = {k: folder.config[k] for k in ("up", "scale") if folder.config.get(k) is not None}
    for scene_name, episodes in chosen.items():
        if scene_name not in paths:
            bar.update(len(episodes))
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", NbpWarning)  # said when the episodes ran
                scene = load_scene(paths[scene_name], sim.agent, sim.coverage, **mesh)
                env = ExplorationEnv(scene, sim)
        except (NbpError, OSError, ValueError) as exc:
            notes.append(f"no top-down pictures of {scene_name}: the scene does not load ({exc})")
            bar.update(len(episodes))
            continue
        for ep in episodes:
            k, policy = ep["trajectory_index"], ep["policy"]
            rel = section.relative_to(out) / picture_name(scene_name, policy, k)
            caption = (f"{policy}, start {k}: final coverage {ep['final_coverage']:.3f}, AUC {ep['auc']:.3f}, "
                       f"{len(ep['trajectory']) - 1} steps, {ep.get('blocked_moves', 0)} refused")
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", NbpWarning)  # the start's lattice: said when the episode ran
                    covered, gap = replay_episode(env, ep)
                if gap > 1e-6:  # another ray-casting back-end or code than the run's: the colours are approximate
                    caption += f" (replayed coverage differs from the recorded by up to {gap:.3f})"
                episode_picture(scene, ep["trajectory"], covered, out / rel, n_headings=sim.agent.n_headings,
                                move_step=sim.agent.move_step,
                                title=f"{policy} on {scene_name}, start {k}: coverage {ep['final_coverage']:.3f}")
                drawn.setdefault(scene_name, []).append((ep, rel, caption))
            except (NbpError, ValueError, TypeError, IndexError) as exc:  # no lattice path: an edited file
                drawn.setdefault(scene_name, []).append((ep, None, f"{caption}; not drawn: {exc}"))
            bar.update(1)
    return drawn, notes


def coverage_picture(folder: ResultsFolder, section: Path, out: Path) -> Path | None:
    """The folder's coverage.png copied into ``section``, or drawn there from its episodes' curves;
    its path relative to ``out`` (None when there is neither)."""
    target = section / "coverage.png"
    if (folder.path / "coverage.png").is_file():
        shutil.copyfile(folder.path / "coverage.png", target)
        return target.relative_to(out)
    if not folder.episodes:
        return None
    from nbp.eval.metrics import padded_curve
    from nbp.viz.topdown import coverage_plot

    budget = folder.summary["step_budget"]
    curves = {p: [padded_curve(r["coverage_curve"], budget) for r in folder.episodes if r["policy"] == p]
              for p in folder.policies}
    coverage_plot({k: v for k, v in curves.items() if v}, target,
                  title=f"{len({r['scene'] for r in folder.episodes})} scene(s), {budget} steps")
    return target.relative_to(out)
