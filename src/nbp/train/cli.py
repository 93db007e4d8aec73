"""``nbp train``: online training of the next-best-path model on a folder of training scenes."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
from pathlib import Path

from nbp.errors import NbpError


def register(subparsers) -> None:
    """Add the ``train`` sub-command."""
    p = subparsers.add_parser(
        "train", help="train the next-best-path model online (Algorithm 1 of the paper)",
        description="Collect trajectories with the current model on every training scene, label them, mix them 1:1 "
                    "with the replay memory, train, validate; repeat. Writes OUT/config.json, state.json, train_state.pt "
                    "(the resume point), log.csv, steps.csv, training.png, memory/, model_iter<N>.pt (0: the "
                    "untrained model), best.pt (lowest validation loss), best_explore.pt and select/it<N>/ (with "
                    "--select-scenes) and final.pt. Killed at any point, run again with "
                    "--resume to continue from the last completed step.")
    # Defaults are filled in by run_train: a resumed run refuses what was given and differs from its own.
    p.add_argument("--level", default=None, help="scenes DIR/<level>/<split> of a generated dataset "
                   "[default: simple]")
    p.add_argument("--scenes", default=None, help="dataset folder, or a folder of scenes "
                   "[default: data/aimdoom]")
    p.add_argument("--split", default=None, help="split of the dataset [default: train, or every scene of a "
                   "folder that has no train split]")
    from nbp.cli_options import add_set, add_sim_preset, add_starts, alias

    p.add_argument("--model-preset", dest="model_preset", default=None, metavar="NAME",
                   help="model and training preset: cpu, paper, macarons (the macarons policy's model, "
                   "self-supervised labels), scone (the scone policy's: a surface-occupancy head, ground-truth "
                   "surface labels), tiny [default: cpu]; `nbp config keys "
                   "--model-preset NAME` shows its settings")
    alias(p, "--preset", "--model-preset", "model_preset")
    add_sim_preset(p, default=None, old=None)
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--resume", action="store_true", help="continue the run in --out with its saved settings; "
                   "--iterations, --workers and --set train.early_stop_patience/threads/save_every given with it "
                   "change them (e.g. --iterations 30 extends a finished run)")
    p.add_argument("--workers", type=int, default=None, help="collection processes [default: the preset's: cpu and paper 2, tiny 0 = in the "
                   "main process]")
    from nbp.cli_options import add_executor

    add_executor(p, "collection's trajectories and the selection's episodes (the run folder and the scenes must "
                 "be at the same path on every machine)")
    p.add_argument("--iterations", type=int, default=None, help="number of iterations N [default: the preset's]")
    p.add_argument("--max-scenes", type=int, default=None, help="use only the first N scenes")
    p.add_argument("--device", default=None, help="torch device for training [default: cuda if present, else cpu; "
                   "under torchrun each process takes the GPU of its LOCAL_RANK]")
    p.add_argument("--dist-backend", default="auto", choices=("auto", "gloo", "nccl"),
                   help="process group of a run launched by torchrun with several processes: nccl for GPUs, gloo "
                        "for the CPU [default: auto, the one of the device]; docs/distributed-training.md")
    p.add_argument("--init", default=None, metavar="CHECKPOINT",
                   help="start from this checkpoint's weights (same preset and model sizes) instead of random "
                        "ones, to fine-tune, e.g. the shipped src/nbp/checkpoints/nbp_cpu_simple.pt")
    p.add_argument("--select-scenes", default=None, metavar="DIR",
                   help="validation scenes (a scene, a folder of scenes or a dataset; never the test split you "
                        "report on): after each iteration the model explores them, and the iteration of highest "
                        "mean final coverage becomes best_explore.pt and final.pt [default: none, final.pt is "
                        "the lowest validation loss]")
    add_starts(p, "--select-starts", "--select-trajectories", "select_starts", None,
               "start poses per selection scene [default: 1]")
    add_set(p, ("train", "model"), "train.batch_size=16 or model.channels=[16,32,64,128,256] (model settings shape "
            "a new run; a resumed one keeps its own)")
    alias(p, "--train-set", "--set train.KEY=VALUE", "set", scope="train")
    alias(p, "--model-set", "--set model.KEY=VALUE", "set", scope="model")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(handler=run_train, on_interrupt="the run is saved at its last completed step; run the same "
                   "command with --resume to continue")


def _parse_settings(cfg, items: list[str], scope: str = "train") -> dict:
    """``KEY=VALUE`` items of ``--set SCOPE.`` (``scope`` train or model) as a dict of typed settings
    of the dataclass ``cfg`` (values read as JSON where they parse, lists as tuples)."""
    changes = {}
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    for item in items:
        if "=" not in item:
            raise NbpError(f"--set {scope}.{item!r} is not KEY=VALUE")
        k, raw = (s.strip() for s in item.split("=", 1))
        if k not in fields:
            kind = "training setting" if scope == "train" else "model setting"
            raise NbpError(f"unknown {kind} {k!r} (`nbp config keys --scope {scope}` lists them)")
        try:
            v = json.loads(raw)
        except json.JSONDecodeError:
            try:  # a bare comma list: channels=16,32,64
                v = json.loads(f"[{raw}]") if "," in raw else raw
            except json.JSONDecodeError:
                v = raw
        changes[k] = _checked(type(cfg), k, v, f"--set {scope}.{k}")
    return changes


def _checked(cls, name: str, value, key: str):
    """``value`` of the type that field ``name`` of ``cls`` declares (a list for a tuple field,
    each item typed), or a one-line error."""
    import typing

    from nbp.config import typed_field

    hint = typing.get_type_hints(cls)[name]
    if typing.get_origin(hint) is tuple:
        if not isinstance(value, (list, tuple)):
            raise NbpError(f"{key} must be a list, e.g. {key.split()[-1]}=[a,b], got {value!r}")
        item = typing.get_args(hint)[0]
        checked = []
        for v in value:
            if item is str and not isinstance(v, str):
                raise NbpError(f"{key} must be a list of strings, got {value!r}")
            if item is int and (isinstance(v, bool) or not isinstance(v, int)):
                raise NbpError(f"{key} must be a list of integers, got {value!r}")
            checked.append(v)
        return tuple(checked)
    value = typed_field(cls, name, value, key)
    if isinstance(value, float) and not math.isfinite(value):
        raise NbpError(f"{key} must be a finite number, got {value!r}")
    return value


DEFAULTS = {"level": "simple", "scenes": "data/aimdoom", "model_preset": "cpu", "sim_preset": "aimdoom"}


def _training_scenes(args) -> list[str]:
    """The scenes ``--scenes``/``--level``/``--split``/``--max-scenes`` select (absolute paths)."""
    from nbp.config import STEP_BUDGETS
    from nbp.scenes.discovery import discover_scenes

    if args.max_scenes is not None and args.max_scenes < 1:
        raise NbpError(f"--max-scenes must be at least 1, got {args.max_scenes}")
    root = Path(args.scenes)
    level_root = root / args.level if args.level and (root / args.level).is_dir() else root
    if level_root == root and args.level:
        others = sorted(lv for lv in STEP_BUDGETS if (root / lv).is_dir())
        if others:  # a dataset without that level: never fall back to all of its levels
            raise NbpError(f"no level {args.level!r} in {root} (it has {', '.join(others)})")
    if args.split is not None:
        found = discover_scenes(level_root, args.split)
    else:  # a dataset's train split, or a plain folder of scenes as it is
        found = discover_scenes(level_root)
        parts = {part for p in found for part in Path(p).relative_to(level_root).parts[:-1]}
        if level_root.name == "train" or "train" in parts:
            found = discover_scenes(level_root, "train")
        elif parts & {"test", "val"} or level_root.name in ("test", "val"):
            only = ", ".join(sorted(parts & {"test", "val"}) or [level_root.name])
            raise NbpError(f"{level_root} has no train split (only {only}): never train on test maps; give --split "
                           "to choose a split on purpose")
    scenes = [str(p.resolve()) for p in found]
    return scenes[: args.max_scenes] if args.max_scenes is not None else scenes


def _check_resume_arguments(args, explicit: set, saved: dict) -> None:
    """Refuse a --resume whose explicitly given scenes or presets are not those of the saved run
    (they were ignored before: the run goes on with its own)."""
    from nbp.config import parse_overrides, sim_preset
    from nbp.model.config import TrainConfig

    differ = []
    from nbp.cli_options import spelled

    if "model_preset" in explicit and saved.get("model", {}).get("preset") != args.model_preset:
        differ.append(f"{spelled(args, 'model_preset', '--model-preset')} (the run's is "
                      f"{saved.get('model', {}).get('preset')})")
    if "sim_preset" in explicit and "train" in saved and "sim" in saved:
        tcfg = TrainConfig.from_dict(saved["train"])
        sim = parse_overrides(sim_preset(args.sim_preset), list(tcfg.sim_overrides)).replace(
            max_steps=tcfg.episode_steps)
        if sim.to_dict() != saved["sim"]:
            differ.append("--sim-preset")
    if explicit & {"scenes", "level", "split", "max_scenes"} and "scenes" in saved:
        given = _training_scenes(args)
        if given != [str(Path(p).resolve()) for p in saved["scenes"]]:
            differ.append(f"the training scenes ({len(given)} given, the run has {len(saved['scenes'])})")
    if differ:
        raise NbpError(f"--resume continues the run in {args.out} with its own settings; these differ: "
                       f"{'; '.join(differ)}. Leave them out, or start a new run with another --out")


def _executor(args, tcfg, changes: dict, scenes: list[str], saved: dict | None):
    """The collection's executor (``--executor``); on Ray its workers read the checkpoints from and
    write the oracle's view sets into the run folder, and read the scenes: they must see them."""
    from nbp.cli_options import executor_from_args

    executor = executor_from_args(args)
    if executor.is_local:
        return executor
    workers = changes.get("workers", (saved or {}).get("train", {}).get("workers", tcfg.workers))
    if not workers:
        raise NbpError("--executor ray needs --workers N (N >= 1): with 0 the trajectories are collected in this "
                       "process")
    scenes = scenes or [str(p) for p in (saved or {}).get("scenes", [])]
    return executor_from_args(args, shared=(str(Path(args.out).resolve()), *scenes))


def run_train(args) -> int:
    from nbp.config import sim_preset
    from nbp.scenes.discovery import discover_scenes
    from nbp.io import output_folder
    from nbp.model.config import ModelConfig, preset, replace
    from nbp.train.loop import train

    explicit = {k for k in (*DEFAULTS, "split", "max_scenes") if getattr(args, k) is not None}
    for k, v in DEFAULTS.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    from nbp.cli_options import scoped_sets

    sets = scoped_sets(args.set, ("train", "model"), "nbp train")
    mcfg, tcfg = preset(args.model_preset)
    # The settings given on the command line: they shape a new run, or change a resumed one.
    # (paths absolute, as the run stores them: the same command repeated with --resume changes nothing)
    changes = {k: v for k, v in (("iterations", args.iterations), ("workers", args.workers),
                                 ("init_checkpoint", args.init and str(Path(args.init).resolve()))) if v is not None}
    changes.update(_parse_settings(tcfg, sets["train"], "train"))
    if args.select_scenes is not None:
        changes["select_scenes"] = tuple(str(p.resolve()) for p in discover_scenes(args.select_scenes))
    if args.select_starts is not None:
        changes["select_trajectories"] = args.select_starts
    tcfg = replace(tcfg, **changes)
    if args.resume and not (Path(args.out) / "state.json").exists():
        raise NbpError(f"nothing to resume in {args.out} (no state.json)")
    saved_config = Path(args.out) / "config.json"
    if args.resume and saved_config.exists():
        if sets["model"]:
            raise NbpError("--set model.KEY=VALUE cannot change the model of a run being resumed; start a new run "
                           "with another --out")
        from nbp.io import read_json_object

        saved = read_json_object(saved_config, "the run cannot be resumed")
        _check_resume_arguments(args, explicit, saved)
        mcfg = ModelConfig.from_dict(saved["model"])
    elif sets["model"]:
        mcfg = replace(mcfg, **_parse_settings(mcfg, sets["model"], "model"))
    resuming = args.resume and saved_config.exists()
    scenes = [] if resuming else _training_scenes(args)
    output_folder(args.out)
    if not scenes and not resuming:
        raise NbpError(f"no training scenes under {args.scenes}")
    from nbp.io import folder_lock
    from nbp.train.distributed import MainFailed, is_main_process

    main = is_main_process()  # under torchrun rank 0 holds the lock and writes; the others only train
    try:
        from nbp.workers import use_executor

        with folder_lock(args.out, "nbp train") if main else contextlib.nullcontext(), \
                use_executor(_executor(args, tcfg, changes, scenes, saved if resuming else None)):
            state = train(scenes, args.out, mcfg, tcfg, sim_preset(args.sim_preset), resume=args.resume,
                          device=args.device, progress=not args.no_progress,
                          resume_changes=changes if args.resume else None, dist_backend=args.dist_backend)
    except MainFailed:
        return 2  # rank 0 says why, in one line
    if not main:
        return 0
    chosen = state.get("best_select")
    explored = (f"; best exploration: iteration {chosen['iteration']}, final coverage {chosen['coverage']:.3f}"
                if chosen else "")
    early = ""
    if state.get("done"):  # finished before its iterations: stopped early; its limits are in its config.json
        from nbp.io import read_json_object

        limits = read_json_object(Path(args.out) / "config.json", "the run folder is damaged").get("train", {})
        if state["iteration"] - 1 < limits.get("iterations", state["iteration"]):
            early = (f" (stopped early: {state['bad_iterations']} iterations without a lower validation loss, "
                     f"early_stop_patience {limits.get('early_stop_patience')})")
    print(f"iteration {state['iteration'] - 1} done{early}; best validation loss {state['best_val']}{explored}; "
          f"run folder {args.out}")
    return 0
