"""``nbp dataset generate | stats | show``: the procedural level generator's commands."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from nbp.errors import NbpError
from nbp.scenes.generator.params import LEVELS, param_specs, parse_param_overrides


def register(dataset_subparsers) -> None:
    """Add ``generate``, ``stats`` and ``show`` to the ``nbp dataset`` group."""
    specs = param_specs()
    names = ", ".join(specs)
    p = dataset_subparsers.add_parser(
        "generate", help="generate Doom-like maps (AiMDoom-style) at a difficulty level",
        description="Write OUT/<level>/{train,test}/<level>_<seed>/mesh.obj + meta.json. Map i has seed SEED+i; "
                    "the first round(SPLIT*COUNT) maps are train, the rest test. Resumable: complete maps are kept.",
        epilog=f"parameters (--param): {names}. Ranges and meanings: src/nbp/scenes/generator/levels.json")
    p.add_argument("--level", required=True, help=f"difficulty: {', '.join(LEVELS)}, or 'all'")
    p.add_argument("--count", type=int, default=100, help="maps per level [default: 100]")
    p.add_argument("--seed", type=int, default=0, help="seed of the first map [default: 0]")
    p.add_argument("--out", required=True, help="dataset folder, e.g. data/aimdoom")
    p.add_argument("--split", type=float, default=0.7, help="share of maps in train [default: 0.7]")
    p.add_argument("--workers", type=int, default=None, help="worker processes [default and 0: one per core]")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="override a level parameter, e.g. --param grid=12 --param loop_prob=0.2")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(handler=run_generate, on_interrupt="complete maps are kept; run the same command again to resume")

    from nbp.cli_options import add_mesh_options

    p = dataset_subparsers.add_parser(
        "stats", help="Table 1 statistics of a folder of scenes",
        description="Number of scenes, total and mean floor space, navigation complexity (max geodesic / "
                    "euclidean distance over pose-lattice pairs, see nbp.scenes.navigation), triangles; per level. "
                    "The scenes are found as nbp evaluate --scenes finds them; those without the figures in "
                    "their meta.json (meshes of your own) are measured from the mesh.")
    p.add_argument("dir", help="dataset folder (or one level / split / map of it), a folder of scenes or of mesh "
                   "files, or one mesh file")
    p.add_argument("--by-split", action="store_true", help="one row per level and split")
    p.add_argument("--recompute", action="store_true", help="recompute from the meshes instead of meta.json")
    p.add_argument("--json", default=None, help="also write the table as JSON to this file")
    add_mesh_options(p)
    p.set_defaults(handler=run_stats)

    p = dataset_subparsers.add_parser(
        "show", help="top-down picture of a map",
        description="Floor heights as shading, walls, doors (orange), windows (cyan), wide openings (purple), "
                    "the reference start and the recorded start poses.")
    p.add_argument("map", help="scene folder (mesh.* and meta.json) or mesh file")
    p.add_argument("--out", required=True, help="image file, e.g. map.png")
    add_mesh_options(p)
    p.set_defaults(handler=run_show)


def run_generate(args: argparse.Namespace) -> int:
    from nbp.io import output_folder
    from nbp.scenes.generator.dataset import generate_dataset, plan_dataset

    overrides = parse_param_overrides(args.param)
    levels = list(LEVELS) if args.level == "all" else [args.level]
    if args.workers is not None and args.workers < 0:
        raise NbpError(f"--workers must be >= 0 (0: one per core), got {args.workers}")
    plans = [plan_dataset(lv, args.count, args.seed, args.out, args.split, overrides) for lv in levels]
    output_folder(args.out)  # after the checks: a typo leaves no folder behind
    for jobs in plans:
        written, kept = generate_dataset(jobs, workers=args.workers, progress=not args.no_progress)
        root = Path(args.out) / jobs[0].level
        n_train = sum(j.split == "train" for j in jobs)
        print(f"{jobs[0].level}: {written} map(s) written, {kept} kept, in {root}/ "
              f"(train {n_train}, test {len(jobs) - n_train})")
    return 0


def run_stats(args: argparse.Namespace) -> int:
    from nbp.scenes.generator.dataset import find_maps, map_stats, stats_table

    if args.json:
        from nbp.io import output_file

        output_file(args.json)
    maps = find_maps(args.dir)
    if not maps:
        raise NbpError(f"no scenes under {args.dir}")
    rows = []
    for m in maps:
        try:
            rows.append(map_stats(m, recompute=args.recompute, up=args.up, scale=args.scale))
        except (OSError, json.JSONDecodeError, KeyError) as exc:
            raise NbpError(f"cannot read the statistics of {m}: {exc}") from None
    table, summary = stats_table(rows, by_split=args.by_split)
    print(table)
    if args.json:
        from nbp.io import write_json

        write_json(args.json, {"summary": summary, "maps": rows})
    return 0


def run_show(args: argparse.Namespace) -> int:
    from nbp.io import output_file
    from nbp.scenes.generator.show import show_map

    out = show_map(args.map, output_file(args.out), up=args.up, scale=args.scale)
    print(f"wrote {out}")
    return 0
