"""What ``nbp explore`` and ``nbp evaluate`` do, as functions: one episode into a folder, and a
benchmark into a results folder reconciled with what the folder already holds.

:func:`run_evaluate` is also what ``nbp reproduce table2`` (:mod:`nbp.eval.table2`) runs for each
level. Both functions check their inputs before long work starts (one-line ``NbpError``) and print
what the command prints; the command line only parses the arguments into their parameters.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

from nbp.config import SimConfig, SimOptions
from nbp.errors import NbpError, NbpWarning


# -- the policies of a run ---------------------------------------------------------------------
def learned_policies(policies: list[str]) -> list[str]:
    """The policies among ``policies`` that run a learned model (they take ``--checkpoint``);
    unknown names are left to the policy registry to refuse."""
    from nbp.policies.registry import policy_class

    out = []
    for name in policies:
        try:
            if getattr(policy_class(name), "needs_checkpoint", False):
                out.append(name)
        except NbpError:
            pass
    return out


def policy_kwargs(policies: list[str], options: list[str] = (), checkpoint: str | None = None) -> dict:
    """Constructor arguments of ``policies``: ``checkpoint`` for the learned ones, and the
    ``[POLICY:]KEY=VALUE`` strings ``options`` (``--policy-option``; a value is JSON, else a
    string). ``POLICY:KEY=VALUE`` goes to that policy only; ``KEY=VALUE`` to every policy of the
    run that has an option ``KEY`` (:meth:`nbp.policies.base.Policy.option_names`), and is an error
    when none has."""
    parsed: dict[str, dict] = {}
    for item in options or []:
        if "=" not in item:
            raise NbpError(f"--policy-option {item!r} is not of the form key=value or policy:key=value")
        key, raw = item.split("=", 1)
        scope, _, key = key.strip().rpartition(":")
        try:
            value = json.loads(raw)
        except ValueError:  # not JSON (a plain string), or an integer of more digits than Python reads
            value = raw
        if scope:
            if scope not in policies:
                raise NbpError(f"--policy-option {item!r}: policy {scope!r} is not run here "
                               f"(--policies {','.join(policies)})")
            parsed.setdefault(scope, {})[key] = value
            continue
        targets = [name for name in policies if key in _option_names(name)]
        if not targets:
            known = "; ".join(f"{name}: {', '.join(sorted(_option_names(name))) or 'none'}"
                              for name in policies)
            raise NbpError(f"--policy-option {item!r}: no policy of this run has an option {key!r} ({known})")
        for name in targets:
            parsed.setdefault(name, {})[key] = value
    learned = learned_policies(policies)
    if checkpoint and not learned:
        raise NbpError("--checkpoint sets the learned (nbp) policies, and none is run")
    kwargs = {name: dict(parsed.get(name, {})) for name in policies if name in parsed or name in learned}
    for name in learned:
        family = checkpoint_family(name)
        if family != "nbp":  # its own family's shipped checkpoint where the run's is a shipped one or none
            from nbp.model.checkpoint import family_checkpoint

            kwargs[name]["checkpoint"] = family_checkpoint(family, checkpoint)
        elif checkpoint:
            kwargs[name]["checkpoint"] = checkpoint
    return kwargs


def _option_names(name: str) -> frozenset:
    """The options policy ``name`` takes (none for a policy class without ``option_names``)."""
    from nbp.policies.registry import policy_class

    try:
        return getattr(policy_class(name), "option_names", lambda: frozenset())()
    except NbpError:  # an unknown name: the registry refuses it where the policy is made
        return frozenset()


def checkpoint_family(name: str) -> str:
    """The family of shipped checkpoints (:data:`nbp.model.checkpoint.FAMILIES`) that the learned
    policy ``name`` runs with: ``nbp`` but for a policy that declares another (``macarons``)."""
    from nbp.policies.registry import policy_class

    return getattr(policy_class(name), "checkpoint_family", "nbp")


def level_checkpoint(checkpoint: str | None, policies: list[str], levels: set) -> str | None:
    """``checkpoint``, or with none given and learned policies on scenes of one level, that level's
    shipped checkpoint (``nbp_cpu_<level>.pt``; when no NBP policy is run, that of the learned
    policies' family, e.g. ``macarons_cpu_<level>.pt``); where the level has none, the nearest easier
    level's (said in a line; the Simple one is the policies' own default, returned as ``None``); a
    one-line error when the family ships none at all. :func:`policy_kwargs` gives a policy of another
    family its own."""
    from nbp.model.checkpoint import missing_checkpoint, shipped_checkpoint, stand_in_note

    learned = learned_policies(policies)
    if checkpoint or not learned:
        return checkpoint
    families = {checkpoint_family(p) for p in learned}
    family = "nbp" if "nbp" in families else min(families)
    level = next(iter(levels)) if len(levels) == 1 else None
    path = shipped_checkpoint(level, fallback=False, family=family)
    if path is not None:
        return str(path)
    nearest = shipped_checkpoint(level, family=family)
    if family != "nbp" and not nearest.is_file():
        raise missing_checkpoint(family, level)
    if level is not None:
        print(stand_in_note(level, nearest) + "; --checkpoint chooses another")
    simple = shipped_checkpoint(None, family=family)
    return None if nearest == simple else str(nearest)


def load_policy_modules(specs: list[str]) -> None:
    """Register the policies of the user's files or modules (``--policy-module``)."""
    from nbp.policies.registry import load_policy_module

    for spec in specs:
        load_policy_module(spec)


def user_policy_sources(policies: list[str]) -> dict:
    """policy name -> the file (absolute) or module it was loaded from, for the user's policies."""
    from nbp.policies.registry import USER_POLICIES

    return {p: USER_POLICIES[p].spec for p in policies if p in USER_POLICIES}


# -- nbp explore -------------------------------------------------------------------------------
def run_explore(scene_path: str | Path, out: str | Path, policy_name: str = "fbe", sim_options: SimOptions = SimOptions(),
                seed: int = 0, start_index: int = 0, checkpoint: str | None = None, policy_options: list[str] = (),
                policy_modules: list[str] = (), up: str | None = None, scale: float | None = None,
                progress: bool = True) -> Path:
    """One episode of ``policy_name`` in the scene from start ``start_index`` of ``seed`` (episode
    ``start_index`` of ``nbp evaluate --seed seed``), written into ``out``: config.json,
    trajectory.json, coverage.csv, reconstruction.ply, topdown.png. Returns ``out``."""
    from nbp.eval.benchmark import episode_seed
    from nbp.eval.episode import run_episode, standing_still_line
    from nbp.io import atomic_write_text, output_folder, write_json
    from nbp.policies.registry import make_policy
    from nbp.provenance import code_record
    from nbp.scenes.scene import load_scene
    from nbp.sim.env import ExplorationEnv
    from nbp.viz.topdown import episode_picture

    sim = sim_options.config()
    load_policy_modules(policy_modules)
    if seed < 0:
        raise NbpError("--seed must be non-negative")
    if start_index < 0:
        raise NbpError(f"--start-index must be >= 0, got {start_index}")
    scene = load_scene(scene_path, sim.agent, sim.coverage, up=up, scale=scale)
    print(f"{scene.name}: floor at y = {scene.floor_y:.2f} m, camera at {scene.camera_y:.2f} m; "
          f"{scene.describe_ground_truth()}")
    checkpoint = level_checkpoint(checkpoint, [policy_name], {scene.meta.get("level")})
    policy = make_policy(policy_name, **policy_kwargs([policy_name], policy_options, checkpoint).get(policy_name, {}))
    out = output_folder(out)
    sim = sim_options.for_levels(sim, {scene.meta.get("level")})
    env = ExplorationEnv(scene, sim)
    start = scene.start_poses(start_index + 1, seed, sim.agent.n_headings, sim.agent.move_step)[start_index]
    result = run_episode(env, policy, start, seed=episode_seed(seed, start_index), progress=progress)
    config = {"sim": sim.to_dict(), "scene": str(scene_path), "policy": policy_name, "seed": seed,
              "start_index": start_index, "checkpoint": checkpoint, "policy_options": sorted(policy_options),
              "nbp": code_record()}
    config.update({k: v for k, v in (("up", up), ("scale", scale)) if v is not None})
    if user_policy_sources([policy_name]):
        config["policy_modules"] = user_policy_sources([policy_name])
    write_json(out / "config.json", config)
    write_json(out / "trajectory.json", {"scene": scene.name, "policy": policy_name, "start": result.start,
                                         "poses": result.trajectory, "final_coverage": result.final_coverage,
                                         "auc": result.auc, "epsilon": sim.coverage.epsilon})
    atomic_write_text(out / "coverage.csv", "step,coverage\n" + "".join(
        f"{i},{c:.6f}\n" for i, c in enumerate(result.coverage_curve)))
    _write_ply(out / "reconstruction.ply", env.reconstruction.points)
    episode_picture(scene, result.trajectory, env.coverage.covered.copy(), out / "topdown.png",
                    title=f"{policy_name} on {scene.name}: coverage {result.final_coverage:.3f}",
                    n_headings=sim.agent.n_headings)
    print(f"{policy_name} on {scene.name}: final coverage {result.final_coverage:.3f}, AUC {result.auc:.3f} "
          f"(epsilon {sim.coverage.epsilon:g} m, {result.steps} steps, {result.seconds:.1f} s); "
          f"{len(env.reconstruction.points)} points")
    if standing_still_line(result):
        print(standing_still_line(result))
    print(f"results in {out}/ (trajectory.json, coverage.csv, reconstruction.ply, topdown.png)")
    return out


def _write_ply(path: Path, points) -> None:
    """``points`` ``(N, 3)`` metres as a binary little-endian PLY point cloud."""
    import numpy as np

    from nbp.io import atomic_write_bytes

    pts = np.ascontiguousarray(points, dtype=np.float32)
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts)}\n"
              "property float x\nproperty float y\nproperty float z\nend_header\n").encode()
    atomic_write_bytes(path, header + pts.astype("<f4").tobytes())


# -- nbp evaluate ------------------------------------------------------------------------------
def results_config(sim: SimConfig, scenes: str | Path, split: str | None, policies: list[str], trajectories: int,
                   seed: int, checkpoint: str | None, policy_options=()) -> dict:
    """The settings a results folder's ``config.json`` records of its episodes (what
    :func:`_reconcile` and ``nbp compare`` read back)."""
    return {"sim": sim.to_dict(), "scenes": str(scenes), "split": split, "policies": list(policies),
            "trajectories": trajectories, "seed": seed, "checkpoint": checkpoint,
            "policy_options": sorted(policy_options)}


def run_evaluate(scenes: str | Path, out: str | Path, policies: list[str], sim_options: SimOptions = SimOptions(),
                 split: str | None = None, trajectories: int = 5, seed: int = 0, reference: str | None = None,
                 workers: int | None = None, checkpoint: str | None = None, policy_options: list[str] = (),
                 policy_modules: list[str] = (), up: str | None = None, scale: float | None = None,
                 skip_broken: bool = False, progress: bool = True) -> Path:
    """Every policy from the same start poses on every scene under ``scenes`` into the results
    folder ``out`` (:func:`nbp.eval.benchmark.evaluate`), then its tables and coverage curves.

    A folder that holds episodes is resumed: its settings must be those asked for
    (:func:`_reconcile`), its policies with finished episodes are run too and from as many starts as
    it holds. Scenes that do not load are an error (``skip_broken``: left out, with a warning each).
    Episodes that fail are an error after the tables of the finished ones are written. Returns ``out``."""
    from nbp.eval.benchmark import EpisodesFailed, check_fingerprints, check_run, check_scenes, discover_scenes, evaluate
    from nbp.eval.report import write_coverage_plot, write_reports
    from nbp.io import folder_lock, output_folder, write_json
    from nbp.policies.registry import is_oracle
    from nbp.provenance import code_record
    from nbp.scenes.scene import find_mesh, read_meta

    policies = list(policies)
    if not policies:
        raise NbpError("--policies is empty")
    if seed < 0:
        raise NbpError("--seed must be non-negative")
    if reference is not None and reference not in policies and not Path(out, "config.json").exists():
        raise NbpError(f"--reference {reference} is not one of --policies ({', '.join(policies)})")
    root = Path(scenes)
    found = discover_scenes(root, split)
    sim = sim_options.config()
    broken = check_scenes(found, sim, up, scale)  # before any worker starts
    if broken and not skip_broken:
        raise NbpError(f"{len(broken)} of the {len(found)} scene(s) cannot be loaded (--skip-broken leaves them "
                       f"out); first: {broken[0][1]}")
    for path, error in broken:
        warnings.warn(f"scene left out: {error}", NbpWarning)
    found = [p for p in found if p not in {b for b, _ in broken}]
    if not found:
        raise NbpError(f"none of the scenes under {root} can be loaded")
    metas = [read_meta(find_mesh(p)) for p in found]
    sim = sim_options.for_levels(sim, {m.get("level") for m in metas})
    load_policy_modules(policy_modules)
    checkpoint = level_checkpoint(checkpoint, policies, {m.get("level") for m in metas})
    _load_folder_policies(Path(out), policies)
    check_run(policies, trajectories, workers, policy_kwargs(policies, policy_options, checkpoint), sim)
    out = output_folder(out)
    with folder_lock(out, "nbp evaluate"):  # a second evaluate on the folder would interleave its writes
        run_config = results_config(sim, root, split, policies, trajectories, seed, checkpoint, policy_options)
        run_config.update({k: v for k, v in (("up", up), ("scale", scale)) if v is not None})
        run_config["nbp"] = code_record()  # of this run; each episode file records its own
        _reconcile(out, run_config, metas)
        policies = run_config["policies"]
        if user_policy_sources(policies):
            run_config["policy_modules"] = user_policy_sources(policies)
        if reference is not None and reference not in policies:
            raise NbpError(f"--reference {reference} is not one of the policies ({', '.join(policies)})")
        kwargs = policy_kwargs(policies, policy_options, run_config["checkpoint"])
        check_fingerprints(out, policies, kwargs)  # before config.json is touched
        write_json(out / "config.json", run_config)
        trajectories = run_config["trajectories"]
        kept = sum(1 for _ in (out / "episodes").rglob("*.json")) if (out / "episodes").is_dir() else 0
        print(f"{len(found)} scene(s) x {trajectories} start pose(s) x {len(policies)} polic(ies), "
              f"{sim.max_steps} steps, epsilon {sim.coverage.epsilon:g} m"
              + (f"; {kept} finished episode(s) kept" if kept else ""))
        recorded = min(len(m.get("start_poses") or []) for m in metas)
        if seed != 0 and recorded >= trajectories:
            print(f"note: every scene records at least {recorded} start poses, so all {trajectories} are recorded "
                  f"ones: --seed {seed} does not change them (it draws only starts beyond them)")
        failed = None
        try:
            results = evaluate(found, root, policies, trajectories, seed, out, sim, workers=workers,
                               policy_kwargs=kwargs, progress=progress, up=up, scale=scale)
        except EpisodesFailed as exc:  # the episodes that finished still get their tables
            failed, results = exc, exc.results
            if not results:
                raise
        table = write_reports(out, results, policies, sim.coverage.epsilon, sim.max_steps, reference=reference,
                              oracles=[p for p in policies if is_oracle(p)])
        write_coverage_plot(out, results, policies, sim.max_steps,
                            title=f"{root.name}{f' ({split})' if split else ''}: {len(found)} scene(s) x "
                            f"{trajectories} start(s), {sim.max_steps} steps, epsilon {sim.coverage.epsilon:g} m")
        print(table)
        print(f"results in {out}/ (summary.md/csv/json, episodes.csv/json, coverage.png/pdf)")
        if failed:
            raise NbpError(f"{failed}; the tables hold the {len(results)} finished episode(s)")
    return out


def _load_folder_policies(out: Path, policies: list[str]) -> None:
    """Load the files that the results folder ``out``'s config.json says its policies came from
    (the asked ``policies``, and those of the folder with finished episodes: named or not, the
    tables cover them), unless a given ``--policy-module`` provides them. A damaged config.json is
    reported later, inside the folder's lock."""
    from nbp.policies.registry import USER_POLICIES, load_policy_module

    previous = out / "config.json"
    if not previous.is_file():
        return
    try:
        old = json.loads(previous.read_text())
        stored, old_policies = old.get("policy_modules"), list(old.get("policies") or [])
    except (OSError, ValueError, AttributeError, TypeError):
        stored, old_policies = None, []
    finished = _finished_in_folder(out)[0]  # a policy without a finished episode is not run again
    stored = stored if isinstance(stored, dict) else {}
    for name in policies + [p for p in old_policies if isinstance(p, str) and p in finished]:
        spec = stored.get(name)
        if name in USER_POLICIES or not isinstance(spec, str):
            continue
        try:
            load_policy_module(spec)
        except NbpError as exc:
            raise NbpError(f"{exc}; the policy {name!r} of {out} came from there (its config.json): pass "
                           "--policy-module with where it is now") from None


def _reconcile(out: Path, run_config: dict, metas: list[dict]) -> None:
    """Check the run ``run_config`` (as config.json) against the episodes the results folder
    ``out`` holds, and widen it to them: ``NbpError`` when they were made with other settings;
    the folder's earlier policies with finished episodes join ``policies`` (their episodes are
    kept, the tables cover them), with the folder's checkpoint unless another is given, and from as
    many start poses as the folder holds, so that no table loses episodes."""
    from nbp.eval.benchmark import config_as_run_on
    from nbp.io import read_json_object, setting_changes

    previous = out / "config.json"
    # A folder whose runs all failed before finishing an episode holds nothing to protect.
    if not previous.exists() and any((out / "episodes").rglob("*.json")):  # fail closed, not open
        raise NbpError(f"{out} holds episodes but no config.json: the settings that made them are unknown; "
                       f"choose another --out (or remove {out / 'episodes'} to start it again)")
    if not (previous.exists() and any((out / "episodes").rglob("*.json"))):
        return
    # Adding policies or start poses to a results folder is fine (start k and its episode seed do not
    # depend on how many are asked for); changing anything that shapes the episodes is not.
    old = read_json_object(previous, "choose another --out")
    volatile = ("policies", "checkpoint", "trajectories", "policy_modules", "nbp")
    was, now = config_as_run_on(old, metas), config_as_run_on(run_config, metas)
    differ = sorted(k for k in set(was) | set(now) if k not in volatile and not _same_setting(k, was.get(k), now.get(k)))
    if differ:
        changes = [c for k in differ for c in setting_changes(k, was.get(k), now.get(k))]
        shown = "; ".join(changes[:4]) + ("; ..." if len(changes) > 4 else "")
        raise NbpError(f"{out} holds results of a different configuration ({shown}); choose another --out")
    policies, checkpoint, trajectories = run_config["policies"], run_config["checkpoint"], run_config["trajectories"]
    # A learned policy's checkpoint is checked by content (policies.json); a folder written
    # before that file existed has only the checkpoint's path to go by.
    learned = learned_policies(policies)
    if (not (out / "policies.json").exists() and learned and checkpoint not in (None, old.get("checkpoint"))
            and any(p in old.get("policies", []) for p in learned)):
        raise NbpError(f"{out} holds {', '.join(learned)} results of checkpoint "
                       f"{old.get('checkpoint') or 'shipped'}; choose another --out")
    # One whose first run was stopped before any episode finished is forgotten.
    finished, old_trajectories = _finished_in_folder(out)
    old_policies = [p for p in old.get("policies", []) if isinstance(p, str) and p in finished]
    run_config["policies"] = list(dict.fromkeys(old_policies + policies))
    run_config["checkpoint"] = checkpoint or old.get("checkpoint")
    if old_trajectories > trajectories:
        run_config["trajectories"] = old_trajectories
        print(f"{out} holds {old_trajectories} start poses a scene: every policy runs from all of them "
              f"(not {trajectories})")


def _finished_in_folder(out: Path) -> tuple[set[str], int]:
    """The policies with a finished episode in results folder ``out``, and the number of start
    poses those episodes use (highest start index + 1), from the names of its episode files
    (``episodes/<scene>/<policy>__<k>.json``)."""
    policies, trajectories = set(), 0
    for f in (out / "episodes").glob("*/*.json"):
        name, _, index = f.stem.rpartition("__")
        if name and index.isdigit():
            policies.add(name)
            trajectories = max(trajectories, int(index) + 1)
    return policies, trajectories


def _same_setting(key: str, old, new) -> bool:
    if key == "scenes" and isinstance(old, str):  # the same folder written another way
        return Path(old).resolve() == Path(new).resolve()
    return old == new
