"""``nbp dataset import-wad``: Doom maps of a WAD file as scene folders."""

from __future__ import annotations

import argparse
import sys

from nbp.errors import NbpError
from nbp.scenes.wad.importer import DEFAULT_UNITS_PER_METRE, import_wad


def register(dataset_subparsers) -> argparse.ArgumentParser:
    """Add the ``import-wad`` sub-command to the ``nbp dataset`` group."""
    p = dataset_subparsers.add_parser(
        "import-wad", help="convert the maps of a Doom WAD file (classic or UDMF) into scenes",
        description="Convert Doom maps into scene folders OUT/<MAP>/ with mesh.obj (Y up, metres) and meta.json. "
                    "Doors are opened, lifts lowered, sky ceilings capped. The start is the engine's player-1 start (the last "
                    "of several), else a player 2-4 or deathmatch start (with a warning). Exit status 1 when any map "
                    "failed.")
    p.add_argument("wad", help="the WAD file (IWAD or PWAD)")
    p.add_argument("--maps", default=None, help="comma-separated map names (default: every map), e.g. MAP01,E1M1")
    p.add_argument("--out", required=True, help="output folder; each map goes to OUT/<MAP>/")
    p.add_argument("--units-per-metre", type=float, default=DEFAULT_UNITS_PER_METRE,
                   help=f"Doom units per metre (default {DEFAULT_UNITS_PER_METRE:g}: the 56-unit player is 1.75 m)")
    p.add_argument("--textures-from", action="append", default=[], metavar="IWAD",
                   help="a WAD whose TEXTURE1/2 lumps give mid-texture heights (for a PWAD using IWAD textures)")
    p.add_argument("--no-analysis", action="store_true",
                   help="skip the free-space analysis (floor space, navigation complexity) in meta.json")
    p.add_argument("--grid-cell", type=float, default=0.1,
                   help="free-space grid cell for the analysis, metres (default 0.1)")
    p.set_defaults(handler=run_import_wad, on_interrupt="the maps imported so far are kept")
    return p


def run_import_wad(args) -> int:
    """Handler: 0 when every selected map imported, 1 when some failed, 2 for a file-level error."""
    from nbp.io import output_folder
    from nbp.progress import progress_bar

    maps = [m.strip() for m in args.maps.split(",") if m.strip()] if args.maps is not None else None
    bar = None
    # Settings of the whole run are checked once here, not reported as a failure of every map.
    try:
        if maps is not None and not maps:
            raise NbpError(f"--maps {args.maps!r} names no map")
        if not args.units_per_metre > 0:
            raise NbpError(f"--units-per-metre must be positive, got {args.units_per_metre}")
        if not args.grid_cell > 0:
            raise NbpError(f"--grid-cell must be positive, got {args.grid_cell}")
        output_folder(args.out)
    except NbpError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    def progress(result):
        if bar is not None:
            bar.set_postfix_str(result.name)
            bar.update(1)
        msgs = [f"error: {args.wad} {result.name}: {result.message}"] if not result.ok else []
        msgs += [f"warning: {args.wad} {result.name}: {w}" for w in (result.meta or {}).get("warnings", [])]
        for msg in msgs:
            (bar.write(msg, file=sys.stderr) if bar is not None else print(msg, file=sys.stderr))

    try:
        from nbp.scenes.wad.importer import select_maps
        from nbp.scenes.wad.reader import open_wad

        wad = open_wad(args.wad)
        total = len(select_maps(wad, maps))
        bar = progress_bar(total=total, unit="map", desc="import-wad", file=sys.stderr)
        results = import_wad(wad, args.out, maps=maps, units_per_metre=args.units_per_metre,
                             analyse_free_space=not args.no_analysis, grid_cell=args.grid_cell,
                             extra_textures=args.textures_from, progress=progress)
    except NbpError as exc:
        if bar is not None:
            bar.close()
        print(f"error: {exc}", file=sys.stderr)
        return 2
    bar.close()
    failed = [r for r in results if not r.ok]
    print(f"imported {len(results) - len(failed)} of {len(results)} maps into {args.out}"
          + (f"; failed: {', '.join(r.name for r in failed)}" if failed else ""))
    return 1 if failed else 0
