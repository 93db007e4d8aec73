"""Online data collection (Algorithm 1, section 4.4): the current model explores a training scene
in explore mode and every visited pose becomes a training sample.

Explore mode (section 4.3, training phase): at each decision the goal is drawn by Boltzmann
exploration over the predicted value map, the path to it is the shortest one on the ground-truth
free space (scipy Dijkstra on the lattice), the headings along it are drawn from the value map.
With ``TrainConfig.collect_moves`` the goals are drawn among the unvisited points that many moves
away only (a greedy next-best-view rule's candidates, ``macarons``' on-policy collection).
The path is followed to its end, then the next decision is taken. Labels (``TrainConfig.value_labels``):
:mod:`nbp.train.labels` (the paper's, or the same pairs counted on the agent's own reconstruction:
``"self"``), the oracle's true value map, or (``"surface"``, a model whose value head is a
surface-occupancy field) the ground-truth surface cells of the window around each pose; such a
model has no gain map to draw goals from, so its collection draws them uniformly (Boltzmann over a
zero map: every reachable point and heading alike).
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch

from nbp.mapping.projection import SubVoxels, encode_env
from nbp.model.config import ModelConfig, TrainConfig
from nbp.model.planning import freespace_graph, plan_boltzmann, window_lattice
from nbp.sim.motion import move_between
from nbp.train.labels import first_cover_counts, obstacle_label, pair_gains, surface_labels, value_labels
from nbp.train.memory import pack_samples


def predict_value(model, x: np.ndarray, device) -> np.ndarray:
    """``(N_c, V, V)`` float32 value map for one ``(K+1, S, S)`` input."""
    with torch.no_grad():
        v, _ = model.predict(torch.from_numpy(x[None]).to(device))
    return v[0].float().cpu().numpy()


def _encoder(env, mcfg, voxels):
    def encode(obs):
        if voxels is not None:
            for f in obs["frames"]:
                voxels.add(f.points)
        return encode_env(env, mcfg, voxels)
    return encode


def collect_trajectory(env, model, mcfg: ModelConfig, tcfg: TrainConfig, start, rng: np.random.Generator,
                       device="cpu", views=None) -> tuple[dict, dict]:
    """Run one explore-mode trajectory from ``start``; returns ``(samples, stats)`` where
    ``samples`` has ``inputs`` (n, K+1, S, S) float32, ``obstacles`` (n, O, O) bool, ``labels``
    (per-sample sparse value labels), ``steps`` (n,), and ``stats`` the coverage curve etc.
    ``views`` (:class:`nbp.oracle.views.LatticeViews` of the lattice through ``start``): label every
    sample with the true value map (``TrainConfig.value_labels`` = ``"oracle"``) instead of the
    executed sub-paths' gains."""
    scene, step = env.scene, env.config.agent.move_step
    t0 = time.perf_counter()
    obs, info = env.reset(start=start)
    voxels = SubVoxels(mcfg) if mcfg.density_sub > 0 else None
    encode = _encoder(env, mcfg, voxels)
    news = [info["newly_covered"]]
    new_voxels = [info["new_voxels"]]  # value_labels="self": the agent's own reconstruction, no ground truth
    oracle = _OracleLabels(views, env, mcfg) if views is not None else None
    true_labels = [oracle.label(info["newly_covered"])] if oracle else None
    inputs = [encode(obs)]
    obstacles = [obstacle_label(scene.free, env.pose.xz, mcfg.extent, mcfg.obstacle_size)]
    pos, head = [env.pose.xz], [env.pose.heading]
    paths, decisions, blocked, t, done = [], 0, 0, 0, False
    t_model = 0.0
    surface = mcfg.surface_slices > 0  # no gain map: uniform goals and headings
    while not done:
        tm = time.perf_counter()
        value = (np.zeros((mcfg.n_headings, mcfg.value_size, mcfg.value_size), np.float32) if surface
                 else predict_value(model, inputs[-1], device))
        t_model += time.perf_counter() - tm
        lat = window_lattice(env.pose.xz, step, mcfg.extent)
        graph = freespace_graph(lat, scene.free)
        exclude = lat.mask_of(np.array(pos)) if tcfg.collect_moves is not None else None  # as avoid_visited
        plan = plan_boltzmann(lat, graph, value, mcfg.extent, tcfg.beta, tcfg.heading_random, rng, env.pose.heading,
                              max_moves=tcfg.collect_moves, exclude=exclude)
        decisions += 1
        path = [t]
        for k in range(1, len(plan.positions)):
            move = move_between(env.pose.xz, plan.positions[k], step)
            obs, _, _, truncated, info = env.step((move, int(plan.headings[k])))
            t += 1
            news.append(info["newly_covered"])
            new_voxels.append(info["new_voxels"])
            if oracle:
                true_labels.append(oracle.label(info["newly_covered"]))
            inputs.append(encode(obs))
            obstacles.append(obstacle_label(scene.free, env.pose.xz, mcfg.extent, mcfg.obstacle_size))
            pos.append(env.pose.xz)
            head.append(env.pose.heading)
            path.append(t)
            done = truncated or t >= tcfg.episode_steps or info["coverage"] >= tcfg.stop_coverage
            if info["blocked"]:  # ground truth and simulator disagree at a border: decide again
                blocked += 1
                break
            if done:
                break
        paths.append(path)
    if oracle:
        labels = true_labels
    elif tcfg.value_labels == "surface":  # what the field should say around each pose: the true surface
        camera_h = env.config.agent.camera_height
        labels = [surface_labels(scene.gt_points, p, scene.camera_y, camera_h, mcfg) for p in pos]
    elif tcfg.value_labels == "self":
        labels = path_labels(np.array(new_voxels, dtype=np.int64), paths, np.array(pos), np.array(head),
                             tcfg.self_label_voxels, mcfg)
    else:
        labels = path_labels(first_cover_counts(news), paths, np.array(pos), np.array(head), len(scene.gt_points),
                             mcfg)
    stats = {"coverage": [float(c) for c in env.coverage_curve], "final_coverage": float(env.coverage.fraction),
             "steps": t, "decisions": decisions, "blocked": blocked, "seconds": time.perf_counter() - t0,
             "model_seconds": t_model, "label_seconds": oracle.seconds if oracle else 0.0}
    samples = {"inputs": np.stack(inputs), "obstacles": np.stack(obstacles), "labels": labels,
               "steps": np.arange(len(pos))}
    return samples, stats


def path_labels(counts: np.ndarray, paths: list[list[int]], pos: np.ndarray, head: np.ndarray, norm: float,
                mcfg: ModelConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """The paper's value labels of a trajectory (:mod:`nbp.train.labels`): per step, the gains of
    the sub-paths of its executed path that start there. ``counts`` ``(T + 1,)``: what each step
    gained, divided by ``norm`` (:func:`nbp.train.labels.pair_gains`: first-covered ground-truth
    points and N_GT, or the agent's new reconstruction voxels and ``TrainConfig.self_label_voxels``);
    ``paths``: the steps of each executed path; ``pos`` ``(T + 1, 2)``, ``head`` ``(T + 1,)``."""
    empty = (np.zeros(0, np.int32), np.zeros(0, np.float32))
    labels = [empty] * len(pos)
    for path in paths:  # a path's last pose is the next path's first: the later assignment wins
        p = np.array(path)
        lab = value_labels(pos[p], head[p], pair_gains(counts, p, norm), mcfg.extent, mcfg.value_size,
                           mcfg.value_scale)
        for i, tt in enumerate(path):
            labels[tt] = lab[i]
    return labels


class _OracleLabels:
    """The true value map of each step of a trajectory (:func:`nbp.oracle.value.value_window`),
    from the coverage so far and the scene's view sets."""

    def __init__(self, views, env, mcfg: ModelConfig):
        self.views, self.env, self.mcfg = views, env, mcfg
        self.covered = np.zeros(views.n_words, dtype=np.uint64)
        self.seconds = 0.0

    def label(self, newly_covered: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from nbp.oracle.value import path_gains, value_window

        t0 = time.perf_counter()
        env, mcfg = self.env, self.mcfg
        self.covered |= self.views.ids_bits(newly_covered)
        lat = window_lattice(env.pose.xz, env.config.agent.move_step, mcfg.extent)
        gains = path_gains(self.views, lat, freespace_graph(lat, env.scene.free), self.covered)
        out = value_window(gains, mcfg.extent, mcfg.value_size, mcfg.value_scale)
        self.seconds += time.perf_counter() - t0
        return out


def lattice_start(scene, rng: np.random.Generator, n_headings: int, step: float):
    """A start pose on the lattice through the scene's first start (recorded, else sampled with
    seed 0), drawn with ``rng`` among the lattice points reachable from it with room to move."""
    from nbp.pose import Pose
    from nbp.scenes.navigation import lattice_reachable

    first = scene.start_poses(1, 0, n_headings, step)[0]
    nodes, reached = lattice_reachable(scene.free, (first.x, first.z), step)
    nodes = [p for p in nodes[reached] if scene.has_room(p, step)] or [first.xz]
    x, z = nodes[int(rng.integers(len(nodes)))]
    return Pose(float(x), scene.camera_y, float(z), int(rng.integers(n_headings)), n_headings)


# -- worker processes ---------------------------------------------------------------------------
_state: dict = {}


def worker_init(sim_dict: dict, threads: int = 1) -> None:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    torch.set_num_threads(threads)
    _state.clear()
    _state["sim"] = sim_dict


def run_task(task: dict) -> dict:
    """Collect one trajectory: ``task`` has ``name``, ``scene`` (path), ``checkpoint``, ``seed``,
    ``iteration``, ``trajectory``, ``tcfg`` (dict). Returns shard arrays and stats."""
    from nbp.config import SimConfig
    from nbp.model.checkpoint import load_checkpoint
    from nbp.scenes.scene import load_scene
    from nbp.sim.env import ExplorationEnv

    sim = SimConfig.from_dict(_state.get("sim") or task["sim"])
    tcfg = TrainConfig.from_dict(task["tcfg"])
    sim = sim.replace(max_steps=tcfg.episode_steps)
    if _state.get("ckpt_path") != task["checkpoint"]:
        _state["model"], _ = load_checkpoint(task["checkpoint"], device="cpu")
        _state["ckpt_path"] = task["checkpoint"]
    if _state.get("scene_path") != task["scene"]:
        _state.pop("env", None)  # one scene at a time keeps a worker's memory flat
        _state.pop("views", None)
        scene = load_scene(task["scene"], sim.agent, sim.coverage)
        _state["env"] = ExplorationEnv(scene, sim)
        _state["scene_path"] = task["scene"]
    env, model = _state["env"], _state["model"]
    rng = np.random.default_rng(task["seed"])
    agent = sim.agent
    views = None
    # Every label source starts on the lattice through the scene's first start, as the benchmark's
    # episodes do: the generator's doorways lie on it, and the lattice through a random point of the
    # floor may miss them (9 % of simple_000003's floor reachable) and confine the trajectory.
    start = lattice_start(env.scene, rng, agent.n_headings, agent.move_step)
    if tcfg.value_labels == "oracle":
        views = _state.get("views")
        if views is None:  # every start of one scene lies on one lattice: its view sets are kept
            from nbp.oracle.views import LatticeViews

            views = LatticeViews(env.scene, sim, lattice_start(env.scene, np.random.default_rng(0), agent.n_headings,
                                                               agent.move_step).xz,
                                 stride=tcfg.oracle_stride, max_points=max(len(env.scene.gt_points), 1),
                                 raycaster=env.raycaster)
            if task.get("views_cache"):
                views.load(task["views_cache"])
            _state["views"] = views
    rendered = views.rendered if views is not None else 0
    samples, stats = collect_trajectory(env, model, model.cfg, tcfg, start, rng, "cpu", views)
    if views is not None and task.get("views_cache") and views.rendered > rendered:
        views.save(task["views_cache"])  # the next iteration's workers render only what is new
    meta = {"scene": task["scene"], "iteration": task["iteration"], "trajectory": task["trajectory"],
            "seed": task["seed"], "start": start.to_dict(), "final_coverage": stats["final_coverage"]}
    arrays = pack_samples(samples["inputs"], samples["obstacles"], samples["labels"], samples["steps"], meta)
    return {"name": task["name"], "arrays": arrays, "stats": stats, "task": {k: v for k, v in task.items()
                                                                            if k not in ("tcfg", "sim")}}
