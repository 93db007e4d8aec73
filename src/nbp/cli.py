"""The ``nbp`` command line. Thin: parses arguments into configs and calls the library."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
import threading
from pathlib import Path

from nbp import __version__
from nbp.errors import NbpError, show_warnings_as_lines
from nbp.policies.registry import is_oracle, policy_names


def _sim_config(args):
    from nbp.config import STEP_BUDGETS, parse_overrides, sim_preset

    # The step budget, weakest first: the preset's, the scene's level (_level_budget), --level,
    # --set max_steps=N, --steps.
    cfg = sim_preset(args.preset)
    level = getattr(args, "level", None)
    if level:
        if level not in STEP_BUDGETS:
            raise NbpError(f"unknown level {level!r} (choose from {', '.join(STEP_BUDGETS)})")
        cfg = cfg.replace(max_steps=STEP_BUDGETS[level])
    if getattr(args, "set", None):
        cfg = parse_overrides(cfg, args.set)
    if getattr(args, "backend", None):
        cfg = cfg.replace(backend=args.backend)
    if getattr(args, "steps", None) is not None:
        if args.steps <= 0:
            raise NbpError(f"--steps must be positive, got {args.steps}")
        cfg = cfg.replace(max_steps=args.steps)
    if getattr(args, "epsilon", None) is not None:
        if args.epsilon <= 0:
            raise NbpError(f"--epsilon must be positive, got {args.epsilon}")
        cfg = cfg.replace(coverage=dataclasses.replace(cfg.coverage, epsilon=args.epsilon))
    return cfg


def _level_budget(sim, args, levels: set):
    """With no step budget given (--steps, --level, --set max_steps), scenes that all share one level
    get that level's budget."""
    from nbp.config import level_budget, sets_key

    explicit = args.steps is not None or args.level is not None or sets_key(getattr(args, "set", None), "max_steps")
    return level_budget(sim, levels, explicit)


def _policy_kwargs(args, policies: list[str]) -> dict:
    """Constructor arguments of the learned policies: --checkpoint and --policy-option KEY=VALUE."""
    options = {}
    for item in getattr(args, "policy_option", None) or []:
        if "=" not in item:
            raise NbpError(f"--policy-option {item!r} is not of the form key=value")
        key, raw = item.split("=", 1)
        try:
            options[key.strip()] = json.loads(raw)
        except ValueError:  # not JSON (a plain string), or an integer of more digits than Python reads
            options[key.strip()] = raw
    learned = _learned(policies)
    if (options or getattr(args, "checkpoint", None)) and not learned:
        raise NbpError("--checkpoint and --policy-option set the learned (nbp) policies, and none is run")
    kwargs = {}
    for name in policies:
        if name in learned:
            kwargs[name] = dict(options)
            if getattr(args, "checkpoint", None):
                kwargs[name]["checkpoint"] = args.checkpoint
    return kwargs


def _learned(policies: list[str]) -> list[str]:
    """The policies among ``policies`` that run a learned model (they take --checkpoint); unknown
    names are left to the policy registry to refuse."""
    from nbp.policies.registry import policy_class

    out = []
    for name in policies:
        try:
            if getattr(policy_class(name), "needs_checkpoint", False):
                out.append(name)
        except NbpError:
            pass
    return out


def _level_checkpoint(args, policies: list[str], levels: set) -> None:
    """With no --checkpoint, learned policies on scenes of one level take that level's shipped
    checkpoint (``nbp_cpu_<level>.pt``); the Simple one where the level has none (said in a line)."""
    from nbp.model.checkpoint import shipped_checkpoint

    if getattr(args, "checkpoint", None) or not _learned(policies):
        return
    level = next(iter(levels)) if len(levels) == 1 else None
    path = shipped_checkpoint(level, fallback=False)
    if path is not None:
        args.checkpoint = str(path)
    elif level is not None:
        print(f"note: no checkpoint is shipped for level {level}: the learned policies use the Simple one "
              f"({shipped_checkpoint(None).name}); --checkpoint chooses another")


def _add_mesh_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--up", choices=["y", "z"], default=None,
                   help="gravity axis of the mesh files, over their meta.json's 'up' [default: that, else y]")
    p.add_argument("--scale", type=float, default=None,
                   help="multiply mesh coordinates into metres, over meta.json's 'scale' [default: that, else 1]")


def _add_policy_module_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy-module", action="append", default=[], metavar="FILE.py|MODULE",
                   help="a Python file or module defining policies of your own (subclasses of "
                   "nbp.policies.base.Policy with a class attribute `name`, implementing reset and act), then "
                   "named like the built-in ones; repeatable")


def _load_policy_modules(specs: list[str]) -> None:
    from nbp.policies.registry import load_policy_module

    for spec in specs:
        load_policy_module(spec)


def _load_folder_policies(folder: Path, stored, names: list[str]) -> None:
    """Load the files that a results folder's config.json (``stored``: policy name -> file or
    module) says its policies ``names`` came from, unless a given --policy-module provides them."""
    from nbp.policies.registry import USER_POLICIES, load_policy_module

    stored = stored if isinstance(stored, dict) else {}
    for name in names:
        spec = stored.get(name)
        if name in USER_POLICIES or not isinstance(spec, str):
            continue
        try:
            load_policy_module(spec)
        except NbpError as exc:
            raise NbpError(f"{exc}; the policy {name!r} of {folder} came from there (its config.json): pass "
                           "--policy-module with where it is now") from None


def _user_policy_sources(policies: list[str]) -> dict:
    """policy name -> the file (absolute) or module it was loaded from, for the user's policies."""
    from nbp.policies.registry import USER_POLICIES

    return {p: USER_POLICIES[p].spec for p in policies if p in USER_POLICIES}


def _add_sim_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="aimdoom", help="simulator preset: aimdoom (456x256, vFOV 60), mp3d "
                   "(256x256, hFOV 90), tiny (tests) [default: aimdoom]")
    p.add_argument("--steps", type=int, default=None, help="step budget [default: the scenes' level's (simple "
                   "100, normal 200, hard 400, insane 500), else the preset's (aimdoom 100, mp3d 1000, tiny 20)]")
    p.add_argument("--level", default=None, help="take the paper's step budget of this level "
                   "(simple 100, normal 200, hard 400, insane 500)")
    p.add_argument("--epsilon", type=float, default=None, help="coverage threshold in metres "
                   "(aimdoom preset: 0.5, mp3d: 0.05)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any simulator setting, e.g. camera.width=128 or agent.move_step=1.0")
    p.add_argument("--backend", choices=["auto", "mitsuba", "embree"], default=None, help="ray-casting backend [default: the preset's, "
                   "auto: mitsuba if it loads, else embree]")
    p.add_argument("--checkpoint", default=None, help="model checkpoint for the nbp policies "
                   "(default: the shipped one)")
    p.add_argument("--policy-option", action="append", default=[], metavar="KEY=VALUE",
                   help="option of the nbp policies, e.g. goal=rate, headings=uniform or obstacle_threshold=0.3 (docs/nbp.md)")


# -- commands --------------------------------------------------------------------------------
def cmd_explore(args) -> int:
    from nbp.provenance import code_record
    from nbp.eval.benchmark import episode_seed
    from nbp.eval.episode import run_episode
    from nbp.io import atomic_write_text, output_folder, write_json
    from nbp.policies.registry import make_policy
    from nbp.scenes.scene import load_scene
    from nbp.sim.env import ExplorationEnv
    from nbp.viz.topdown import episode_picture

    sim = _sim_config(args)
    _load_policy_modules(args.policy_module)
    if args.seed < 0:
        raise NbpError("--seed must be non-negative")
    if args.start_index < 0:
        raise NbpError(f"--start-index must be >= 0, got {args.start_index}")
    scene = load_scene(args.scene, sim.agent, sim.coverage, up=args.up, scale=args.scale)
    _level_checkpoint(args, [args.policy], {scene.meta.get("level")})
    policy = make_policy(args.policy, **_policy_kwargs(args, [args.policy]).get(args.policy, {}))
    out = output_folder(args.out)
    sim = _level_budget(sim, args, {scene.meta.get("level")})
    env = ExplorationEnv(scene, sim)
    start = scene.start_poses(args.start_index + 1, args.seed, sim.agent.n_headings, sim.agent.move_step)[args.start_index]
    result = run_episode(env, policy, start, seed=episode_seed(args.seed, args.start_index),
                         progress=not args.no_progress)
    config = {"sim": sim.to_dict(), "scene": str(args.scene), "policy": args.policy, "seed": args.seed,
              "start_index": args.start_index, "checkpoint": args.checkpoint,
              "policy_options": sorted(args.policy_option), "nbp": code_record()}
    config.update({k: v for k, v in (("up", args.up), ("scale", args.scale)) if v is not None})
    if _user_policy_sources([args.policy]):
        config["policy_modules"] = _user_policy_sources([args.policy])
    write_json(out / "config.json", config)
    write_json(out / "trajectory.json", {"scene": scene.name, "policy": args.policy, "start": result.start,
                                         "poses": result.trajectory, "final_coverage": result.final_coverage,
                                         "auc": result.auc, "epsilon": sim.coverage.epsilon})
    atomic_write_text(out / "coverage.csv", "step,coverage\n" + "".join(
        f"{i},{c:.6f}\n" for i, c in enumerate(result.coverage_curve)))
    _write_ply(out / "reconstruction.ply", env.reconstruction.points)
    episode_picture(scene, result.trajectory, env.coverage.covered.copy(), out / "topdown.png",
                    title=f"{args.policy} on {scene.name}: coverage {result.final_coverage:.3f}",
                    n_headings=sim.agent.n_headings)
    print(f"{args.policy} on {scene.name}: final coverage {result.final_coverage:.3f}, AUC {result.auc:.3f} "
          f"(epsilon {sim.coverage.epsilon:g} m, {result.steps} steps, {result.seconds:.1f} s); "
          f"{len(env.reconstruction.points)} points")
    print(f"results in {out}/ (trajectory.json, coverage.csv, reconstruction.ply, topdown.png)")
    return 0


def _write_ply(path: Path, points) -> None:
    import numpy as np

    from nbp.io import atomic_write_bytes

    pts = np.ascontiguousarray(points, dtype=np.float32)
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts)}\n"
              "property float x\nproperty float y\nproperty float z\nend_header\n").encode()
    atomic_write_bytes(path, header + pts.astype("<f4").tobytes())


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


def cmd_evaluate(args) -> int:
    import warnings

    from nbp.errors import NbpWarning
    from nbp.eval.benchmark import EpisodesFailed, check_fingerprints, check_run, check_scenes, discover_scenes, evaluate
    from nbp.eval.report import write_reports
    from nbp.io import folder_lock, output_folder, read_json_object, setting_changes, write_json
    from nbp.provenance import code_record
    from nbp.eval.metrics import padded_curve
    from nbp.scenes.scene import find_mesh, read_meta
    from nbp.viz.topdown import coverage_plot

    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    if not policies:
        raise NbpError("--policies is empty")
    if args.seed < 0:
        raise NbpError("--seed must be non-negative")
    if args.reference is not None and args.reference not in policies and not Path(args.out, "config.json").exists():
        raise NbpError(f"--reference {args.reference} is not one of --policies ({', '.join(policies)})")
    root = Path(args.scenes)
    scenes = discover_scenes(root, args.split)
    sim = _sim_config(args)
    broken = check_scenes(scenes, sim, args.up, args.scale)  # before any worker starts
    if broken and not args.skip_broken:
        raise NbpError(f"{len(broken)} of the {len(scenes)} scene(s) cannot be loaded (--skip-broken leaves them "
                       f"out); first: {broken[0][1]}")
    for path, error in broken:
        warnings.warn(f"scene left out: {error}", NbpWarning)
    scenes = [p for p in scenes if p not in {b for b, _ in broken}]
    if not scenes:
        raise NbpError(f"none of the scenes under {root} can be loaded")
    metas = [read_meta(find_mesh(p)) for p in scenes]
    sim = _level_budget(sim, args, {m.get("level") for m in metas})
    _load_policy_modules(args.policy_module)
    _level_checkpoint(args, policies, {m.get("level") for m in metas})
    previous = Path(args.out) / "config.json"
    if previous.is_file():  # the folder's policies of the user's files: named or not, the tables cover them
        try:
            old = json.loads(previous.read_text())
            stored, old_policies = old.get("policy_modules"), list(old.get("policies") or [])
        except (OSError, ValueError, AttributeError, TypeError):
            stored, old_policies = None, []  # a damaged config.json is reported below, inside the lock
        finished = _finished_in_folder(Path(args.out))[0]  # a policy without a finished episode is not run again
        _load_folder_policies(Path(args.out), stored,
                              policies + [p for p in old_policies if isinstance(p, str) and p in finished])
    check_run(policies, args.trajectories, args.workers, _policy_kwargs(args, policies), sim)
    out = output_folder(args.out)
    with folder_lock(out, "nbp evaluate"):  # a second evaluate on the folder would interleave its writes
        run_config = {"sim": sim.to_dict(), "scenes": str(root), "split": args.split, "policies": policies,
                      "trajectories": args.trajectories, "seed": args.seed, "checkpoint": args.checkpoint,
                      "policy_options": sorted(args.policy_option)}
        run_config.update({k: v for k, v in (("up", args.up), ("scale", args.scale)) if v is not None})
        run_config["nbp"] = code_record()  # of this run; each episode file records its own
        previous = out / "config.json"
        # A folder whose runs all failed before finishing an episode holds nothing to protect.
        if not previous.exists() and any((out / "episodes").rglob("*.json")):  # fail closed, not open
            raise NbpError(f"{out} holds episodes but no config.json: the settings that made them are unknown; "
                           f"choose another --out (or remove {out / 'episodes'} to start it again)")
        if previous.exists() and any((out / "episodes").rglob("*.json")):
            # Adding policies or start poses to a results folder is fine (start k and its episode seed do not
            # depend on how many are asked for); changing anything that shapes the episodes is not.
            old = read_json_object(previous, "choose another --out")
            volatile = ("policies", "checkpoint", "trajectories", "policy_modules", "nbp")
            differ = sorted(k for k in set(old) | set(run_config)
                            if k not in volatile and not _same_setting(k, old.get(k), run_config.get(k)))
            if differ:
                changes = [c for k in differ for c in setting_changes(k, old.get(k), run_config.get(k))]
                shown = "; ".join(changes[:4]) + ("; ..." if len(changes) > 4 else "")
                raise NbpError(f"{out} holds results of a different configuration ({shown}); choose another --out")
            # A learned policy's checkpoint is checked by content (policies.json); a folder written
            # before that file existed has only the checkpoint's path to go by.
            learned = _learned(policies)
            if (not (out / "policies.json").exists() and learned and args.checkpoint not in (None, old.get("checkpoint"))
                    and any(p in old.get("policies", []) for p in learned)):
                raise NbpError(f"{out} holds {', '.join(learned)} results of checkpoint "
                               f"{old.get('checkpoint') or 'shipped'}; choose another --out")
            # The tables cover every policy of the folder with finished episodes (one whose first run was
            # stopped before any finished is forgotten): the earlier ones are evaluated again (their
            # finished episodes are kept), with the folder's checkpoint unless another is given, and
            # from as many start poses as the folder holds, so that no table loses episodes.
            finished, old_trajectories = _finished_in_folder(out)
            old_policies = [p for p in old.get("policies", []) if isinstance(p, str) and p in finished]
            run_config["policies"] = list(dict.fromkeys(old_policies + policies))
            run_config["checkpoint"] = args.checkpoint or old.get("checkpoint")
            if old_trajectories > args.trajectories:
                run_config["trajectories"] = old_trajectories
                print(f"{out} holds {old_trajectories} start poses a scene: every policy runs from all of them "
                      f"(not {args.trajectories})")
        policies = run_config["policies"]
        if _user_policy_sources(policies):
            run_config["policy_modules"] = _user_policy_sources(policies)
        if args.reference is not None and args.reference not in policies:
            raise NbpError(f"--reference {args.reference} is not one of the policies ({', '.join(policies)})")
        kwargs = _policy_kwargs(argparse.Namespace(policy_option=args.policy_option,
                                                   checkpoint=run_config["checkpoint"]), policies)
        check_fingerprints(out, policies, kwargs)  # before config.json is touched
        write_json(previous, run_config)
        trajectories = run_config["trajectories"]
        kept = sum(1 for _ in (out / "episodes").rglob("*.json")) if (out / "episodes").is_dir() else 0
        print(f"{len(scenes)} scene(s) x {trajectories} start pose(s) x {len(policies)} polic(ies), "
              f"{sim.max_steps} steps, epsilon {sim.coverage.epsilon:g} m"
              + (f"; {kept} finished episode(s) kept" if kept else ""))
        recorded = min(len(m.get("start_poses") or []) for m in metas)
        if args.seed != 0 and recorded >= trajectories:
            print(f"note: every scene records at least {recorded} start poses, so all {trajectories} are recorded "
                  f"ones: --seed {args.seed} does not change them (it draws only starts beyond them)")
        failed = None
        try:
            results = evaluate(scenes, root, policies, trajectories, args.seed, out, sim, workers=args.workers,
                               policy_kwargs=kwargs, progress=not args.no_progress, up=args.up, scale=args.scale)
        except EpisodesFailed as exc:  # the episodes that finished still get their tables
            failed, results = exc, exc.results
            if not results:
                raise
        table = write_reports(out, results, policies, sim.coverage.epsilon, sim.max_steps, reference=args.reference,
                              oracles=[p for p in policies if is_oracle(p)])
        curves = {p: [padded_curve(r["coverage_curve"], sim.max_steps) for r in results if r["policy"] == p]
                  for p in policies}
        coverage_plot({k: v for k, v in curves.items() if v}, out / "coverage.png",
                      title=f"{root.name}{f' ({args.split})' if args.split else ''}: {len(scenes)} scene(s) x "
                      f"{trajectories} start(s), {sim.max_steps} steps, epsilon {sim.coverage.epsilon:g} m")
        print(table)
        print(f"results in {out}/ (summary.md/csv/json, episodes.csv/json, coverage.png/pdf)")
        if failed:
            raise NbpError(f"{failed}; the tables hold the {len(results)} finished episode(s)")
    return 0


def cmd_compare(args) -> int:
    from nbp.eval.compare import merge_folders
    from nbp.provenance import code_record
    from nbp.eval.metrics import padded_curve
    from nbp.eval.report import write_reports
    from nbp.io import output_folder, read_json_object, write_json
    from nbp.viz.topdown import coverage_plot

    out = Path(args.out)
    if any(Path(f).resolve() == out.resolve() for f in args.folders):
        raise NbpError("--out must be a new folder, not one of the results folders compared")
    if (out / "episodes").exists() or ((out / "config.json").is_file()
                                       and "compared" not in read_json_object(out / "config.json", "choose another --out")):
        raise NbpError(f"{out} is a results folder of nbp evaluate: its tables would be replaced; choose another --out")
    results, policies, sim, oracles = merge_folders(args.folders)
    if args.reference is not None and args.reference not in policies:
        raise NbpError(f"--reference {args.reference} is not one of the policies ({', '.join(policies)})")
    out = output_folder(args.out)
    epsilon, budget = sim["coverage"]["epsilon"], sim["max_steps"]
    table = write_reports(out, results, policies, epsilon, budget, reference=args.reference, oracles=oracles)
    curves = {p: [padded_curve(r["coverage_curve"], budget) for r in results if r["policy"] == p] for p in policies}
    coverage_plot({k: v for k, v in curves.items() if v}, out / "coverage.png",
                  title=f"{len({r['scene'] for r in results})} scene(s), {budget} steps, epsilon {epsilon:g} m")
    write_json(out / "config.json", {"compared": [str(Path(f).resolve()) for f in args.folders],
                                     "policies": policies, "sim": sim, "nbp": code_record()})
    print(table)
    print(f"results in {out}/ (summary.md/csv/json, paired.csv, episodes.csv/json, coverage.png/pdf)")
    return 0


def cmd_demo(args) -> int:
    from nbp.demo import run_demo

    from nbp.io import output_folder

    return run_demo(output_folder(args.out), workers=args.workers)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nbp", description="Active 3D mapping: explore unseen indoor scenes with a depth camera, "
        "measure surface coverage, benchmark and train exploration policies.")
    parser.add_argument("--version", action="version", version=f"nbp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("explore", help="run one episode of a policy in a scene",
                       description="Run one episode and write trajectory.json, coverage.csv, "
                       "reconstruction.ply and topdown.png into --out.")
    p.add_argument("--scene", required=True, help="mesh file (OBJ/PLY/GLB/STL/OFF) or scene folder")
    p.add_argument("--policy", default="fbe", help=f"{', '.join(policy_names())}, or one of --policy-module "
                   "[default: fbe]")
    p.add_argument("--seed", type=int, default=0, help="seed of the policy and of start poses drawn beyond the "
                   "scene's recorded ones (a generated map records 5, the same for every seed) [default: 0]; "
                   "--seed S --start-index K replays episode K of `nbp evaluate --seed S` on the scene")
    p.add_argument("--start-index", type=int, default=0, help="which of the seed's start poses [default: 0]")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (e.g. in logs)")
    _add_policy_module_option(p)
    _add_mesh_options(p)
    _add_sim_options(p)
    p.set_defaults(handler=cmd_explore, on_interrupt="nothing was written")

    p = sub.add_parser("evaluate", help="benchmark policies on a folder of scenes",
                       description="Every policy from the same start poses on every scene; per-episode "
                       "rows, a summary table (mean ± std) and the differences to a reference policy paired "
                       "by scene and start pose. Resumable: finished episodes are kept.")
    p.add_argument("--scenes", required=True, help="a scene, or a folder of scenes / a generated dataset")
    p.add_argument("--split", default=None,
                   help="only scenes of this split (train/test) of a dataset [default: every scene]")
    p.add_argument("--policies", default="random,fbe",
                   help=f"comma-separated names of {', '.join(policy_names())}, and of the policies of "
                   "--policy-module [default: random,fbe]")
    p.add_argument("--trajectories", type=int, default=5,
                   help="start poses per scene [default: 5]; a results folder holding more keeps its number")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the episodes and of the start poses drawn beyond a scene's recorded ones: a "
                   "generated map records 5 (the benchmark's fixed starts, the same for every seed) [default: 0]")
    p.add_argument("--out", required=True, help="results folder")
    p.add_argument("--reference", default=None,
                   help="policy the others are paired against [default: fbe if evaluated, else the first]")
    p.add_argument("--workers", type=int, default=None, help="worker processes [default and 0: one per core]")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (e.g. in logs)")
    p.add_argument("--skip-broken", action="store_true", help="leave out, with a warning each, the scenes that "
                   "cannot be loaded (bad meta.json, unreadable mesh) [default: refuse the run]")
    _add_policy_module_option(p)
    _add_mesh_options(p)
    _add_sim_options(p)
    p.set_defaults(handler=cmd_evaluate, on_interrupt="finished episodes are kept; run the same command again "
                   "to resume")

    p = sub.add_parser("compare", help="tables over several results folders, paired on the same starts",
                       description="Put the episodes of results folders of `nbp evaluate` side by side (e.g. two "
                       "checkpoints, or two option values, each evaluated into its own --out) and write the "
                       "tables of one folder: summary.md/csv/json, paired.csv, episodes.csv/json, coverage.png/pdf. "
                       "A policy found in several folders is named NAME@FOLDER. The folders must share the "
                       "simulator settings and start poses (same --seed); scenes are matched by name.")
    p.add_argument("folders", nargs="+", metavar="RESULTS", help="results folders of nbp evaluate (two or more)")
    p.add_argument("--out", required=True, help="folder for the merged tables")
    p.add_argument("--reference", default=None, help="policy (as named in the tables) the others are paired "
                   "against [default: fbe if it is in exactly one folder, else the first]")
    p.set_defaults(handler=cmd_compare, on_interrupt="nothing was written")

    from nbp.eval.html import register as register_report  # nbp report: the HTML page of results folders
    register_report(sub)
    from nbp.eval.table2 import register as register_reproduce  # nbp reproduce table2
    register_reproduce(sub)

    p = sub.add_parser("dataset", help="generate, import, inspect scene datasets")
    dsub = p.add_subparsers(dest="dataset_command", metavar="SUBCOMMAND")
    for module in ("nbp.scenes.generator.cli", "nbp.scenes.wad.cli"):
        try:
            __import__(module, fromlist=["register"]).register(dsub)
        except ImportError:
            pass
    p.set_defaults(handler=lambda a, parser=p: (parser.print_help(), 2)[1])  # bound now: p is reused below

    try:
        from nbp.train.cli import register as register_train

        register_train(sub)
    except ImportError:
        pass

    p = sub.add_parser("demo", help="the main job on a built-in default: baselines (and NBP) on a few "
                       "generated Simple maps, with tables and pictures",
                       description="Generate the first two maps of the Simple test split (never trained on), run "
                       "random, fbe and the shipped checkpoint's nbp, nbp-rate, nbp-rate-random-headings and "
                       "nbp-frontier on them from the same 2 start poses each (100 steps), and write the summary table, per-episode rows, "
                       "coverage curves and one top-down picture per policy into --out. Resumable.")
    p.add_argument("--out", default="results/demo", help="results folder [default: results/demo]")
    p.add_argument("--workers", type=int, default=None, help="worker processes [default: all cores]")
    p.set_defaults(handler=cmd_demo, on_interrupt="finished episodes are kept; run it again to resume")
    return parser


class _Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, a job scheduler's stop): handled as Ctrl-C is."""


def _raise_terminated(signum, frame):
    raise _Terminated()


def main(argv: list[str] | None = None) -> int:
    # Before numba / torch start OpenMP: idle worker threads must sleep, not spin, or two parallel
    # kernels on a 2-core machine starve each other (docs/coverage.md); one BLAS thread per process.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    show_warnings_as_lines()
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    # A `kill` stops the work as Ctrl-C does: worker pools shut down, nothing half-written, the same
    # resume message (by default Python would die at once, leaving the pool's semaphores behind).
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if main_thread else None
    try:
        return _run(args)
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


def _import_trimesh_uninterrupted() -> None:
    """Import trimesh with Ctrl-C and SIGTERM held back until it is done: its optional imports
    catch ``BaseException``, so a signal arriving during them (the first second of a command)
    would be swallowed and the command would run to its end. Held, it is delivered after."""
    if "trimesh" in sys.modules or threading.current_thread() is not threading.main_thread():
        return
    held = {signal.SIGINT, signal.SIGTERM}
    signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        import trimesh  # noqa: F401
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, held)


def _os_error(exc: OSError, out) -> str:
    """``exc`` in one line that names the file, or for a full disk (the OS names none) the output folder."""
    import errno

    reason = exc.strerror or str(exc)
    if exc.filename:
        return f"{exc.filename}: {reason}"
    if exc.errno in (errno.ENOSPC, errno.EDQUOT) and out:
        return f"cannot write into {out}: {reason}"
    return reason


def _run(args) -> int:
    from nbp.io import remove_empty_created

    try:
        _import_trimesh_uninterrupted()
        return int(args.handler(args) or 0)
    except NbpError as exc:
        remove_empty_created()
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a disk or permission problem met during the work: one line, not a traceback
        remove_empty_created()
        print(f"error: {_os_error(exc, getattr(args, 'out', None))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        remove_empty_created()
        print(f"interrupted: {getattr(args, 'on_interrupt', 'stopped')}", file=sys.stderr)
        return 143 if isinstance(exc, _Terminated) else 130  # 128 + the signal, as a shell reports it
    finally:
        from nbp.io import CREATED_FOLDERS

        CREATED_FOLDERS.clear()  # the next command in this process (tests) starts afresh


if __name__ == "__main__":
    sys.exit(main())
