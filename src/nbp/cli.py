"""The ``nbp`` command line. Thin: parses arguments into the parameters of the library's functions
(:mod:`nbp.eval.run` for explore and evaluate, :mod:`nbp.eval.compare`, ...) and calls them; the
sub-commands of other packages register their own parsers (``register(sub)``)."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading

from nbp import __version__
from nbp.errors import NbpError, show_warnings_as_lines
from nbp.policies.registry import policy_names


def _add_mesh_options(p: argparse.ArgumentParser) -> None:
    from nbp.cli_options import add_mesh_options

    add_mesh_options(p)


def _add_policy_module_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy-module", action="append", default=[], metavar="FILE.py|MODULE",
                   help="a Python file or module defining policies of your own (subclasses of "
                   "nbp.policies.base.Policy with a class attribute `name`, implementing reset and act), then "
                   "named like the built-in ones; repeatable")


def _add_sim_options(p: argparse.ArgumentParser) -> None:
    from nbp.cli_options import add_set, add_sim_preset

    add_sim_preset(p)
    p.add_argument("--steps", type=int, default=None, help="step budget [default: the scenes' level's (simple "
                   "100, normal 200, hard 400, insane 500), else the preset's (aimdoom 100, mp3d 1000, tiny 20)]")
    p.add_argument("--level", default=None, help="take the paper's step budget of this level "
                   "(simple 100, normal 200, hard 400, insane 500)")
    p.add_argument("--epsilon", type=float, default=None, help="coverage threshold in metres "
                   "(aimdoom preset: 0.5, mp3d: 0.05)")
    add_set(p, ("sim",), "coverage.epsilon=0.1 or agent.move_step=1.0")
    p.add_argument("--backend", choices=["auto", "mitsuba", "embree"], default=None, help="ray-casting backend [default: the preset's, "
                   "auto: mitsuba if it loads, else embree]")
    p.add_argument("--checkpoint", default=None, help="model checkpoint for the nbp policies "
                   "(default: the shipped one)")
    p.add_argument("--policy-option", action="append", default=[], metavar="KEY=VALUE",
                   help="an option of the run's policies that have it, e.g. goal=rate or obstacle_threshold=0.3 (NBP, "
                   "docs/nbp.md), lookahead=4 (oracle), horizon=3 (nbv-ig), goal_radius=2 (fbe); POLICY:KEY=VALUE "
                   "sets one policy's only (oracle:rate_offset=1); repeatable")


def _sim_options(args, command: str):
    from nbp.cli_options import scoped_sets
    from nbp.config import SimOptions

    sets = scoped_sets(args.set, ("sim",), command)["sim"]
    return SimOptions(preset=args.sim_preset, level=args.level, sets=tuple(sets), backend=args.backend,
                      steps=args.steps, epsilon=args.epsilon)


# -- commands: arguments into the library's functions (nbp.eval.run, nbp.eval.compare) -----------
def cmd_explore(args) -> int:
    from nbp.eval.run import run_explore

    run_explore(args.scene, args.out, args.policy, _sim_options(args, "nbp explore"), seed=args.seed, start_index=args.start_index,
                checkpoint=args.checkpoint, policy_options=args.policy_option, policy_modules=args.policy_module,
                up=args.up, scale=args.scale, progress=not args.no_progress)
    return 0


def cmd_evaluate(args) -> int:
    from nbp.eval.run import run_evaluate

    from nbp.cli_options import spelled

    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    if args.starts < 1:
        raise NbpError(f"{spelled(args, 'starts', '--starts')} must be positive, got {args.starts}")
    from nbp.cli_options import executor_from_args
    from nbp.workers import use_executor

    with use_executor(executor_from_args(args)):
        run_evaluate(args.scenes, args.out, policies, _sim_options(args, "nbp evaluate"), split=args.split,
                     trajectories=args.starts,
                     seed=args.seed, reference=args.reference, workers=args.workers, checkpoint=args.checkpoint,
                     policy_options=args.policy_option, policy_modules=args.policy_module, up=args.up,
                     scale=args.scale, skip_broken=args.skip_broken, progress=not args.no_progress)
    return 0


def cmd_compare(args) -> int:
    from nbp.eval.compare import run_compare

    run_compare(args.folders, args.out, reference=args.reference)
    return 0


def cmd_config_keys(args) -> int:
    from nbp.cli_options import SCOPES, keys_text

    print(keys_text(args.scope or tuple(SCOPES), args.sim_preset, args.model_preset))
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
    from nbp.cli_options import add_starts

    add_starts(p, "--starts", "--trajectories", "starts", 5,
               "start poses per scene [default: 5]; a results folder holding more keeps its number")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the episodes and of the start poses drawn beyond a scene's recorded ones: a "
                   "generated map records 5 (the benchmark's fixed starts, the same for every seed) [default: 0]")
    p.add_argument("--out", required=True, help="results folder")
    p.add_argument("--reference", default=None,
                   help="policy the others are paired against [default: fbe if evaluated, else the first]")
    p.add_argument("--workers", type=int, default=None, help="worker processes [default and 0: one per core]")
    from nbp.cli_options import add_executor

    add_executor(p)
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

    from nbp.cli_options import SCOPES

    p = sub.add_parser("config", help="the settings of the simulator, training and model that --set takes")
    csub = p.add_subparsers(dest="config_command", metavar="SUBCOMMAND")
    k = csub.add_parser("keys", help="list every key of --set with its default and what it is",
                        description="Every setting that --set SCOPE.KEY=VALUE takes: the simulator's (sim., the "
                        "scope of a key without one; explore, evaluate, reproduce table2), training's (train.) and "
                        "the model's (model.; both nbp train's), with its value in a preset (by default those the "
                        "commands use: simulator aimdoom, model cpu) and the one line the source says about it.")
    k.add_argument("--sim-preset", default=None, metavar="NAME", help="show this simulator preset's values "
                   "(aimdoom, mp3d, tiny) [default: aimdoom]")
    k.add_argument("--model-preset", default=None, metavar="NAME", help="show this model preset's model and "
                   "training values (cpu, paper, macarons, scone, tiny) [default: cpu]")
    k.add_argument("--scope", action="append", choices=list(SCOPES), default=None,
                   help="only this scope's keys; repeatable [default: all]")
    k.set_defaults(handler=cmd_config_keys, on_interrupt="stopped")
    p.set_defaults(handler=lambda a, parser=p: (parser.print_help(), 2)[1])

    from nbp.eval.html import register as register_report  # nbp report: the HTML page of results folders
    register_report(sub)
    from nbp.eval.table2 import register as register_reproduce  # nbp reproduce table2
    register_reproduce(sub)
    __import__("nbp.eval.figure", fromlist=["register"]).register(sub)  # nbp figure greedy-trap (Figure 4)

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
                       "random, fbe and, with the shipped checkpoint, nbp, nbp-rate-gain-headings and "
                       "nbp-rate-gain-headings-frontier on them from the same 2 start poses each (100 steps), and write the summary table, per-episode rows, "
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
