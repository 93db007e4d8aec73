"""The benchmark: scenes x start poses x policies, in worker processes, resumable.

Layout of a results folder::

    config.json              the resolved simulator config, the command's arguments, the nbp version
                             and source fingerprint of the last run (nbp.provenance)
    episodes/<scene>/<policy>__<k>.json   one finished episode (EpisodeResult, with ``nbp_source``: the
                             source fingerprint of the code that ran it), written atomically
    episodes.csv / episodes.json          every finished episode, one row each
    summary.md / summary.csv / summary.json   mean +- std per policy (and per scene in the JSON)
    coverage.png / .pdf      mean coverage over steps per policy
    policies.json            what made each policy's episodes: its options and the SHA-256 of its
                             checkpoint file

A killed run started again with the same arguments keeps the finished episodes and runs the rest.
Episodes of a policy whose options or checkpoint *content* changed since are not reused: an error
(``on_change="error"``) or they are redone (``on_change="redo"``, the demo). Episodes made by
other nbp source code are kept with a warning that says how many, or redone (``"redo"``).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path


from nbp.config import SimConfig
from nbp.errors import NbpError, NbpWarning
from nbp.io import atomic_write_text
from nbp.progress import progress_bar
from nbp.provenance import source_tag
from nbp.scenes.discovery import discover_scenes, scene_key  # noqa: F401 (also nbp.eval.benchmark's)


@dataclass(frozen=True)
class Task:
    scene_path: str
    scene_name: str
    policy: str
    trajectory_index: int
    seed: int


def episode_file(out: Path, task: Task) -> Path:
    return out / "episodes" / task.scene_name / f"{task.policy}__{task.trajectory_index}.json"


# -- worker side ------------------------------------------------------------------------------
#: A worker's settings (:func:`_init_worker`), the environment of its current scene and its
#: reusable policies, kept between its episodes.
_worker_state: dict = {}


def _init_worker(sim_dict: dict, policy_kwargs: dict, mesh_options: dict | None = None,
                 policy_modules: tuple[str, ...] = ()) -> None:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    source_tag()  # fingerprint the source as this worker starts importing it, not at its first episode
    from nbp.policies.registry import USER_POLICIES, load_policy_module

    for spec in policy_modules:  # a spawned worker starts without the parent's loaded modules
        if not any(p.spec == spec for p in USER_POLICIES.values()):
            load_policy_module(spec)
    _worker_state.clear()
    _worker_state["sim"] = SimConfig.from_dict(sim_dict)
    _worker_state["policy_kwargs"] = policy_kwargs
    _worker_state["mesh_options"] = mesh_options or {}


def _env_for(scene_path: str):
    from nbp.scenes.scene import load_scene
    from nbp.sim.env import ExplorationEnv

    from nbp.workers_ray import worker_path

    cache = _worker_state.setdefault("envs", {})
    if scene_path not in cache:
        cache.clear()  # one scene at a time per worker keeps memory flat
        sim = _worker_state["sim"]
        scene = load_scene(worker_path(scene_path), sim.agent, sim.coverage, **_worker_state.get("mesh_options", {}))
        cache[scene_path] = ExplorationEnv(scene, sim)
    return cache[scene_path]


def episode_seed(seed: int, trajectory_index: int) -> int:
    """The seed of the episode from start pose ``trajectory_index`` of a benchmark with ``seed``
    (its policy's and the simulator's randomness): ``nbp explore --seed S --start-index K`` replays
    episode K of ``nbp evaluate --seed S``."""
    return seed * 1000 + trajectory_index


def _policy_for(name: str):
    """The worker's policy ``name`` with the run's options: made once and kept for the worker's
    later episodes when it is :attr:`~nbp.policies.base.Policy.reusable` (each episode resets it;
    a learned policy loads its checkpoint once a worker), else made for each episode."""
    from nbp.policies.registry import make_policy

    kept = _worker_state.setdefault("policies", {})
    if name in kept:
        return kept[name]
    from nbp.workers_ray import worker_path

    kwargs = dict(_worker_state["policy_kwargs"].get(name, {}))
    if kwargs.get("checkpoint") is not None:  # on a Ray worker, maybe the copy sent to its machine
        kwargs["checkpoint"] = worker_path(str(kwargs["checkpoint"]))
    policy = make_policy(name, **kwargs)
    if getattr(policy, "reusable", False):
        kept[name] = policy
    return policy


def run_task(task: Task, out: str | None) -> dict:
    """Run one episode and write its JSON into the results folder ``out`` (``None``: the driver
    writes it, as on a Ray worker that may not see the folder); returns the result as a dict."""
    from nbp.eval.episode import run_episode

    env = _env_for(task.scene_path)
    sim = _worker_state["sim"]
    starts = env.scene.start_poses(task.trajectory_index + 1, task.seed, sim.agent.n_headings, sim.agent.move_step)
    policy = _policy_for(task.policy)
    result = run_episode(env, policy, starts[task.trajectory_index], seed=episode_seed(task.seed, task.trajectory_index),
                         trajectory_index=task.trajectory_index)
    result.scene = task.scene_name
    d = result.to_dict()
    d["nbp_source"] = source_tag()  # which code made it (a mixed folder is noticed on resume)
    if out is not None:
        atomic_write_text(episode_file(Path(out), task), json.dumps(d))
    return d


def _run_task_safe(args):
    task, out = args
    from nbp.policies.registry import USER_POLICIES

    try:
        return run_task(task, out), None
    except NbpError as exc:
        return None, f"{task.scene_name} / {task.policy} #{task.trajectory_index}: {exc}"
    except Exception as exc:
        if task.policy not in USER_POLICIES:
            raise
        # A bug in the user's policy: this episode fails, the others run; say where, and how to replay it.
        import traceback

        source = USER_POLICIES[task.policy].source
        frames = [f for f in traceback.extract_tb(exc.__traceback__) if f.filename == source]
        where = f" at {Path(source).name}:{frames[-1].lineno}" if frames else ""
        return None, (f"{task.scene_name} / {task.policy} #{task.trajectory_index}: {type(exc).__name__}: {exc}{where} "
                      f"(replay: nbp explore --scene {task.scene_path} --policy-module {USER_POLICIES[task.policy].spec} "
                      f"--policy {task.policy} --seed {task.seed} --start-index {task.trajectory_index})")


# -- driver ----------------------------------------------------------------------------------
def _worker_files(tasks: list[Task], policy_kwargs: dict) -> dict[str, list[str]]:
    """What a worker reads besides its settings, for :func:`nbp.workers.ordered_map` to send to a
    Ray cluster once: each scene's mesh file and meta.json (what :func:`nbp.scenes.scene.load_scene`
    reads; its derived data is computed and cached on the worker's machine), each checkpoint file."""
    from nbp.scenes.scene import find_mesh

    files = {}
    for path in dict.fromkeys(t.scene_path for t in tasks):
        mesh = find_mesh(Path(path))
        files[path] = [str(mesh)] + ([str(mesh.parent / "meta.json")] if (mesh.parent / "meta.json").is_file() else [])
    for kwargs in policy_kwargs.values():
        ckpt = kwargs.get("checkpoint")
        if ckpt is not None and Path(ckpt).is_file():
            files[str(ckpt)] = [str(ckpt)]
    return files


def policy_fingerprint(name: str, kwargs: dict) -> dict:
    """What decides a policy's episodes besides the simulator: its options (the checkpoint by the
    SHA-256 of its content, so a file replaced in place is noticed and a moved one is not; a policy of
    :func:`nbp.policies.registry.load_policy_module` by its source file's)."""
    from nbp.policies.registry import USER_POLICIES, policy_class

    fp = {k: str(v) for k, v in sorted(kwargs.items()) if k != "checkpoint"}
    if name in USER_POLICIES:  # a policy of the user's own file: an edit of that file is a new policy
        source = Path(USER_POLICIES[name].source)
        if source.is_file():
            st = source.stat()
            fp["source_sha256"] = _file_sha256(str(source.resolve()), st.st_mtime_ns, st.st_size)
    ckpt = kwargs.get("checkpoint")
    if ckpt is None and getattr(policy_class(name), "needs_checkpoint", False):
        from nbp.model.checkpoint import shipped_checkpoint

        ckpt = shipped_checkpoint(None, family=getattr(policy_class(name), "checkpoint_family", "nbp"))
    if ckpt is not None and Path(ckpt).is_file():
        st = Path(ckpt).stat()
        fp["checkpoint_sha256"] = _file_sha256(str(Path(ckpt).resolve()), st.st_mtime_ns, st.st_size)
    return fp


@functools.lru_cache(maxsize=16)
def _file_sha256(path: str, mtime_ns: int, size: int) -> str:
    """Keyed on the file's stamp too: the same checkpoint serves several policies and checks, and
    is read once; a file replaced in place has a new stamp."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _stored_fingerprints(out: Path) -> dict | None:
    """The fingerprints of ``out``'s policies.json (``{}`` without one); ``None`` when the file is
    damaged: then what made the folder's episodes is unknown."""
    path = out / "policies.json"
    if not path.exists():
        return {}
    try:
        stored = json.loads(path.read_text())
    except (OSError, ValueError):  # ValueError: bad JSON or bad UTF-8
        return None
    return stored if isinstance(stored, dict) and all(isinstance(v, dict) for v in stored.values()) else None


def changed_policies(out: Path, policies: list[str], policy_kwargs: dict,
                     fingerprints: dict | None = None) -> list[str]:
    """The policies among ``policies`` that have episodes in ``out`` made with other options or
    another checkpoint (by content) than ``policy_kwargs`` give, or of unknown origin (a damaged
    policies.json): reusing those would mix runs."""
    stored = _stored_fingerprints(out)
    fingerprints = fingerprints or {n: policy_fingerprint(n, policy_kwargs.get(n, {})) for n in policies}
    return [n for n in policies if (stored is None or stored.get(n) not in (None, fingerprints[n]))
            and any(out.glob(f"episodes/*/{n}__*.json"))]


def check_fingerprints(out: Path, policies: list[str], policy_kwargs: dict, fingerprints: dict | None = None) -> None:
    """Refuse (``NbpError``) a run whose policies' episodes in ``out`` were made otherwise. With a
    damaged policies.json nothing is known to refuse: :func:`evaluate` runs those episodes again."""
    if _stored_fingerprints(out) is None:
        return
    changed = changed_policies(out, policies, policy_kwargs, fingerprints)
    if changed:
        raise NbpError(f"{out} holds {', '.join(changed)} episodes made with other options, another checkpoint or "
                       "another version of the policy's file; choose another --out")


def _check_fingerprints(out: Path, policies: list[str], policy_kwargs: dict, on_change: str) -> None:
    fingerprints = {n: policy_fingerprint(n, policy_kwargs.get(n, {})) for n in policies}
    if on_change == "error":
        check_fingerprints(out, policies, policy_kwargs, fingerprints)
    unknown = _stored_fingerprints(out) is None and changed_policies(out, policies, policy_kwargs, fingerprints)
    if unknown:  # kept, they could mix with this run's (another checkpoint): run again, not trusted
        warnings.warn(f"{out / 'policies.json'} is damaged: what made the episodes of {', '.join(unknown)} (options, "
                      "checkpoint) is unknown, so they are run again", NbpWarning, stacklevel=3)
    for name in changed_policies(out, policies, policy_kwargs, fingerprints):
        for f in out.glob(f"episodes/*/{name}__*.json"):
            f.unlink()
    stored = _stored_fingerprints(out) or {}  # a damaged one: its policies' episodes were removed above
    stored.update(fingerprints)
    atomic_write_text(out / "policies.json", json.dumps(stored, indent=1))


def _finished(path: Path, task: Task) -> dict | None:
    """The episode result stored at ``path`` for ``task``, or None when it is missing or is not one
    (a damaged or foreign file is redone, never reported)."""
    if not path.exists():
        return None
    try:
        d = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    if not valid_episode(d):
        return None
    if (d.get("scene"), d.get("policy"), d.get("trajectory_index")) != (task.scene_name, task.policy,
                                                                         task.trajectory_index):
        return None
    return d


def valid_episode(d) -> bool:
    """Whether ``d`` (a parsed episode file) has what the tables read, of the right types: a file
    edited by hand or written by something else is no finished episode (it is redone)."""
    import math

    def number(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    if not isinstance(d, dict):
        return False
    start = d.get("start")
    curve = d.get("coverage_curve")
    return (isinstance(d.get("scene"), str) and isinstance(d.get("policy"), str)
            and isinstance(d.get("trajectory_index"), int) and not isinstance(d.get("trajectory_index"), bool)
            and number(d.get("final_coverage")) and number(d.get("auc"))
            and isinstance(curve, list) and len(curve) > 0 and all(number(c) for c in curve)
            and isinstance(start, dict) and all(number(start.get(k)) for k in ("x", "z", "heading")))


def config_as_run_on(config: dict, metas: list[dict] | None) -> dict:
    """``config`` (a results folder's config.json) with ``coverage.gt_visible`` as what it does on
    the scenes of ``metas``: "auto" resolved to "on" / "off" where it is the same for all of them,
    the filter's own settings left out where it is off, and "off" for a folder written before the
    setting existed (whole-mesh ground truth): such a folder of generated or imported maps goes on.
    ``metas`` None (the scenes are not at hand): "auto" stays as it is."""
    from nbp.scenes.scene import is_generated_or_imported

    sim = config.get("sim")
    if not (isinstance(sim, dict) and isinstance(sim.get("coverage"), dict)):
        return config
    coverage = dict(sim["coverage"])
    mode = coverage.get("gt_visible", "off")
    if mode == "auto" and metas:
        on = {not is_generated_or_imported(m) for m in metas}
        mode = "on" if on == {True} else "off" if on == {False} else "auto"
    coverage["gt_visible"] = mode
    if mode == "off":
        coverage = {k: v for k, v in coverage.items() if not k.startswith("gt_visible_")}
    return {**config, "sim": {**sim, "coverage": coverage}}


def folder_scene_metas(config: dict) -> list[dict] | None:
    """The meta.json of the scenes a results folder's ``config`` ran (its ``scenes`` and
    ``split``), or ``None`` when they are no longer where it says."""
    from nbp.scenes.scene import find_mesh, read_meta

    try:
        return [read_meta(find_mesh(p)) for p in discover_scenes(Path(config["scenes"]), config.get("split"))]
    except (NbpError, OSError, KeyError, TypeError):
        return None


def read_episodes(folder: Path) -> tuple[list[dict], int]:
    """The finished episodes of a results folder (``episodes/<scene>/<policy>__<k>.json``, sorted)
    and the number of files there that are none (damaged, foreign: a later run redoes them)."""
    rows, damaged = [], 0
    for f in sorted((Path(folder) / "episodes").glob("*/*.json")):
        try:
            d = json.loads(f.read_text())
        except (OSError, ValueError):
            d = None
        if valid_episode(d):
            rows.append(d)
        else:
            damaged += 1
    return rows, damaged


#: Start poses a scene at most (:func:`check_run`): days of episodes a scene, far more than a map has
#: distinct starts on its lattice.
MAX_TRAJECTORIES = 10_000


class EpisodesFailed(NbpError):
    """Some episodes of :func:`evaluate` failed (the message says how many, and the first);
    ``results`` holds the episodes that finished, for the tables."""

    def __init__(self, message: str, results: list[dict]):
        super().__init__(message)
        self.results = results


def check_scenes(scenes: list[Path], sim: SimConfig, up: str | None = None,
                 scale: float | None = None) -> list[tuple[Path, str]]:
    """``(scene, error)`` for each of ``scenes`` that cannot be loaded: its meta.json, its mesh file
    (missing, unreadable, empty, non-finite) and its size (:func:`nbp.scenes.scene.check_size`), before
    any episode. The free space is not computed here (that is the workers' work, and cached): a scene
    without room for the agent fails its episodes instead."""
    from nbp.scenes.scene import check_size, read_scene_mesh

    broken = []
    for path in scenes:
        with warnings.catch_warnings(record=True) as hints:
            warnings.simplefilter("always")
            try:
                check_size(read_scene_mesh(path, up, scale)[2], sim.coverage, str(path))
            except NbpError as exc:
                broken.append((Path(path), str(exc)))
        if broken and broken[-1][0] == Path(path):  # a hint on why (a Z-up mesh read Y up); else the workers give it
            for hint in hints:
                warnings.warn(hint.message, stacklevel=2)
    return broken


def check_run(policies: list[str], trajectories: int, workers: int | None = None,
              policy_kwargs: dict | None = None, sim: SimConfig | None = None) -> None:
    """Refuse a benchmark that cannot run, before anything is written or any worker starts: bad
    counts, a policy named twice, a bad policy name, option or checkpoint, a policy that cannot
    run with ``sim`` (:meth:`nbp.policies.base.Policy.check_config`)."""
    from nbp.policies.registry import make_policy

    if trajectories <= 0:
        raise NbpError(f"--starts must be positive, got {trajectories}")
    if trajectories > MAX_TRAJECTORIES:  # the task list alone would fill the memory before any episode ran
        raise NbpError(f"--starts {trajectories} is more start poses a scene than a benchmark runs (at most "
                       f"{MAX_TRAJECTORIES})")
    if workers is not None and workers < 0:
        raise NbpError(f"--workers must be >= 0 (0: one per core), got {workers}")
    twice = sorted({p for p in policies if policies.count(p) > 1})
    if twice:
        raise NbpError(f"--policies names {', '.join(twice)} more than once")
    for name in policies:
        policy = make_policy(name, **(policy_kwargs or {}).get(name, {}))
        if sim is not None:
            policy.check_config(sim)


def evaluate(scenes: list[Path], root: Path, policies: list[str], trajectories: int, seed: int, out: Path,
             sim: SimConfig, workers: int | None = None, policy_kwargs: dict | None = None,
             progress: bool = True, on_change: str = "error", up: str | None = None,
             scale: float | None = None, executor=None) -> list[dict]:
    """Run every (scene, start pose, policy) episode not already in ``out``; return all results.
    ``on_change``: what to do with a policy's episodes when its options or checkpoint changed
    (``"error"`` or ``"redo"``; ``"redo"`` also runs again the episodes made by other nbp source
    code, which ``"error"`` keeps with a warning). ``up`` / ``scale``: of every mesh, over those of its meta.json
    (:func:`nbp.scenes.scene.load_scene`). Policies of the user's files
    (:func:`nbp.policies.registry.load_policy_module`, loaded before) run too: the workers load
    the same files. ``executor`` (:class:`nbp.workers.Executor`, default
    :func:`nbp.workers.current_executor`): where the workers run; on Ray the scenes and checkpoints
    are sent to the workers once and the episodes' files are written here, by the driver, byte for
    byte what a local worker writes."""
    from nbp.workers import current_executor

    executor = executor or current_executor()
    source_tag()  # the code this run starts with (cached: the warning below compares to it)
    check_run(policies, trajectories, workers, policy_kwargs, sim)
    out.mkdir(parents=True, exist_ok=True)
    policy_kwargs = policy_kwargs or {}
    _check_fingerprints(out, policies, policy_kwargs, on_change)
    tasks = [Task(str(p), scene_key(p, root), pol, k, seed) for p in scenes for k in range(trajectories)
             for pol in policies]
    names = [t.scene_name for t in tasks]
    if len(set(names)) * trajectories * len(policies) != len(tasks):
        raise NbpError("two scenes map to the same name; give distinct folders")
    results, todo = [], []
    for t in tasks:
        done = _finished(episode_file(out, t), t)
        if done is not None and on_change == "redo" and done.get("nbp_source") != source_tag():
            done = None  # made by other code: run again
        if done is None:
            todo.append(t)
        else:
            results.append(done)
    workers = max(1, min(workers or (executor.default_workers() if todo else 1), len(todo) or 1))
    mesh_options = {"up": up, "scale": scale}
    from nbp.policies.registry import USER_POLICIES

    modules = tuple(dict.fromkeys(USER_POLICIES[p].spec for p in policies if p in USER_POLICIES))
    errors = []
    bar = progress_bar(total=len(tasks), initial=len(tasks) - len(todo), desc="episodes", unit="ep", disable=not progress)
    in_process = workers == 1 and executor.is_local
    if todo:
        if in_process:
            _init_worker(sim.to_dict(), policy_kwargs, mesh_options, modules)
            iterator = map(_run_task_safe, [(t, str(out)) for t in todo])
        else:
            from nbp.workers import ordered_map

            # a Ray worker's machine may lack the results folder, the scenes and the checkpoints:
            # it returns each episode for the driver to write, and gets the files once each
            items = [(t, str(out) if executor.is_local else None) for t in todo]
            files = None if executor.is_local else _worker_files(todo, policy_kwargs)
            iterator = ordered_map(_run_task_safe, items, workers, _init_worker,
                                   (sim.to_dict(), policy_kwargs, mesh_options, modules), what="benchmark episode",
                                   executor=executor, files=files,
                                   describe=lambda item: f"{item[0].scene_name} / {item[0].policy} "
                                                         f"#{item[0].trajectory_index}")
        try:
            for t, (res, err) in zip(todo, iterator):
                if err:
                    errors.append(err)
                else:
                    if not executor.is_local:
                        atomic_write_text(episode_file(out, t), json.dumps(res))
                    results.append(res)
                    bar.set_postfix(last=f"{res['policy']} {res['final_coverage']:.3f}")
                bar.update(1)
        finally:
            if not in_process:
                iterator.close()  # stops the workers now, also on Ctrl-C
    bar.close()
    if errors:
        raise EpisodesFailed(f"{len(errors)} episode(s) failed; first: {errors[0]}", results)
    other = sum(r.get("nbp_source") != source_tag() for r in results)
    if other:
        warnings.warn(f"{out}: {other} of the {len(results)} episodes were made by another version of nbp's source "
                      f"code than this one ({source_tag()}; see nbp_source in their files, none in files older than "
                      "the record) and are mixed with its own in the tables; a new --out runs all with this code",
                      NbpWarning, stacklevel=2)
    return results
