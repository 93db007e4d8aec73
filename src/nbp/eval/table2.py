"""Table 2 of the paper (with the "seen" columns of its Tables 7-8) on our generated AiMDoom-style levels.

:func:`reproduce` runs, for every level, ``nbp evaluate`` on the level's test split (and, with
``seen``, its train split) into ``OUT/<level>-test`` / ``OUT/<level>-train`` with the level's
shipped checkpoint, generating the level's 100 maps first when the dataset lacks them; every folder
is resumable as ``nbp evaluate``'s are. :func:`write_table` then reads those folders'
``summary.json`` and writes ``OUT/table2.md``, ``table2.csv`` and ``table2.json``: mean ± sample std
of Final Cov. and AUC per policy and level, the paper's figures beside ours, the paired difference to
FBE with its standard error, the ratio to FBE, and links to each level's coverage curves.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from nbp.errors import NbpError
from nbp.eval.report import se_text
from nbp.io import atomic_write_text, write_json

LEVELS = ("simple", "normal", "hard", "insane")

#: Final Cov. / AUC (mean, std) of the paper: Table 2 (unseen = the test split) and Tables 7-8 (seen =
#: the training maps). policy -> level -> split -> (final mean, final std, auc mean, auc std).
PAPER = {
    "random": {"simple": {"test": (0.323, 0.156, 0.270, 0.135), "train": (0.362, 0.175, 0.306, 0.156)},
               "normal": {"test": (0.190, 0.124, 0.152, 0.103), "train": (0.198, 0.125, 0.159, 0.104)},
               "hard": {"test": (0.124, 0.082, 0.088, 0.060), "train": (0.121, 0.081, 0.086, 0.062)},
               "insane": {"test": (0.074, 0.048, 0.050, 0.035), "train": (0.070, 0.049, 0.048, 0.038)}},
    "fbe": {"simple": {"test": (0.760, 0.174, 0.605, 0.171), "train": (0.770, 0.163, 0.628, 0.147)},
            "normal": {"test": (0.565, 0.139, 0.415, 0.109), "train": (0.564, 0.171, 0.423, 0.127)},
            "hard": {"test": (0.425, 0.114, 0.311, 0.080), "train": (0.426, 0.119, 0.310, 0.091)},
            "insane": {"test": (0.330, 0.097, 0.239, 0.079), "train": (0.313, 0.082, 0.226, 0.066)}},
    "scone": {"simple": {"test": (0.577, 0.173, 0.483, 0.138), "train": (0.597, 0.177, 0.482, 0.158)},
              "normal": {"test": (0.412, 0.114, 0.313, 0.087), "train": (0.421, 0.138, 0.315, 0.102)},
              "hard": {"test": (0.290, 0.093, 0.210, 0.072), "train": (0.271, 0.100, 0.199, 0.172)},
              "insane": {"test": (0.196, 0.079, 0.140, 0.060), "train": (0.204, 0.069, 0.146, 0.052)}},
    "macarons": {"simple": {"test": (0.599, 0.200, 0.479, 0.172), "train": (0.600, 0.176, 0.483, 0.145)},
                 "normal": {"test": (0.418, 0.120, 0.314, 0.088), "train": (0.442, 0.135, 0.332, 0.104)},
                 "hard": {"test": (0.302, 0.097, 0.218, 0.070), "train": (0.316, 0.106, 0.202, 0.074)},
                 "insane": {"test": (0.192, 0.078, 0.139, 0.058), "train": (0.201, 0.068, 0.143, 0.051)}},
    "nbp": {"simple": {"test": (0.879, 0.142, 0.692, 0.156), "train": (0.870, 0.121, 0.697, 0.134)},
            "normal": {"test": (0.734, 0.142, 0.526, 0.112), "train": (0.746, 0.152, 0.538, 0.142)},
            "hard": {"test": (0.618, 0.153, 0.432, 0.115), "train": (0.627, None, 0.430, None)},
            "insane": {"test": (0.472, 0.095, 0.312, 0.073), "train": (0.486, None, 0.315, None)}},
}

#: random, FBE, the paper's rule and the policy chosen on validation maps (docs/nbp.md)
DEFAULT_POLICIES = ("random", "fbe", "nbp", "nbp-rate-gain-headings-frontier")


def folder(out: Path, level: str, split: str) -> Path:
    return Path(out) / f"{level}-{split}"


def levels_of_table(out: str | Path, levels) -> list[str]:
    """The levels a table of ``out`` shows, in the paper's order: those asked for and those
    already evaluated into it (a run of one more level keeps the others in the table)."""
    return [lv for lv in LEVELS if lv in levels or (folder(Path(out), lv, "test") / "summary.json").is_file()]


def reproduce(out: str | Path, data: str | Path, levels=LEVELS, policies=DEFAULT_POLICIES, trajectories: int = 5,
              seen: bool = False, seen_trajectories: int = 1, workers: int | None = None, checkpoints: dict | None = None,
              progress: bool = True, preset: str | None = None, steps: int | None = None, sets=()) -> Path:
    """Evaluate ``policies`` on every level's test split (and train split with ``seen``) of the dataset
    ``data`` (``<data>/<level>/{train,test}``; a level without maps is generated: 100 maps from seed
    0, 70 train and 30 test), then write the tables (:func:`write_table`). ``checkpoints``: level ->
    checkpoint path of the learned policies (default: the level's shipped checkpoint; a level
    without one is an error when a learned policy is asked for). ``preset``, ``steps``, ``sets``
    (``key=value`` strings): the simulator settings of every evaluation, as ``nbp evaluate``'s
    ``--sim-preset``, ``--steps``, ``--set`` (default: the aimdoom preset, each level's budget). Each
    level's folder is :func:`nbp.eval.run.run_evaluate`'s. Returns ``out``."""
    from nbp.config import SimOptions
    from nbp.eval.run import run_evaluate
    from nbp.model.checkpoint import shipped_checkpoint, stand_in_note
    from nbp.policies.registry import policy_class
    from nbp.workers import current_executor

    executor = current_executor()  # the evaluations' (nbp.workers.use_executor); maps are generated here
    out, data = Path(out), Path(data)
    unknown = sorted(set(levels) - set(LEVELS))
    if unknown:
        raise NbpError(f"unknown level(s) {', '.join(unknown)} (choose from {', '.join(LEVELS)})")
    learned = [p for p in policies if getattr(policy_class(p), "needs_checkpoint", False)]
    sim = SimOptions(preset=preset or "aimdoom", steps=steps, sets=tuple(sets))
    for level in levels:
        ckpt = (checkpoints or {}).get(level)
        if learned and ckpt is None:
            ckpt = shipped_checkpoint(level)
            if not ckpt.is_file():
                raise NbpError(f"no checkpoint for level {level} (none is shipped): give one, or leave out "
                               f"{', '.join(learned)}")
            if ckpt != shipped_checkpoint(level, fallback=False):
                print(stand_in_note(level, ckpt) + "; --checkpoint LEVEL=PATH chooses another")
        _ensure_level(data, level, workers if executor.is_local else None, progress)  # --workers: the cluster's
        runs = [("test", trajectories)] + ([("train", seen_trajectories)] if seen else [])
        for split, n in runs:
            argv = ["evaluate", "--scenes", str(data / level), "--split", split, "--policies", ",".join(policies),
                    "--starts", str(n), "--seed", "0", "--out", str(folder(out, level, split))]
            argv += ["--checkpoint", str(ckpt)] if learned else []
            argv += ["--workers", str(workers)] if workers is not None else []
            argv += [] if executor.is_local else ["--executor", executor.kind]
            argv += ["--ray-address", executor.address] if executor.address else []
            argv += [] if progress else ["--no-progress"]
            argv += ["--steps", str(steps)] if steps is not None else []
            argv += ["--sim-preset", preset] if preset is not None else []
            argv += [a for item in sets for a in ("--set", item)]
            print(f"== {level} {split}: {' '.join(argv)}")  # the run as an nbp command
            try:
                run_evaluate(data / level, folder(out, level, split), list(policies), sim, split=split, trajectories=n,
                             seed=0, workers=workers, checkpoint=str(ckpt) if learned else None, progress=progress)
            except NbpError as exc:
                raise NbpError(f"nbp evaluate failed on {level} {split}: {exc}") from None
    write_table(out, levels_of_table(out, levels))
    return out


def _ensure_level(data: Path, level: str, workers: int | None, progress: bool) -> None:
    if (data / level / "test").is_dir() and any((data / level / "test").iterdir()):
        return
    from nbp.scenes.generator.dataset import generate_dataset, plan_dataset

    print(f"generating the {level} maps into {data} (100 maps, seed 0)")
    generate_dataset(plan_dataset(level, 100, 0, data, split=0.7), workers=workers, progress=progress)


def _summary(path: Path) -> dict | None:
    f = path / "summary.json"
    if not f.is_file():
        return None
    try:
        return json.loads(f.read_text())
    except (OSError, ValueError) as exc:
        raise NbpError(f"cannot read {f}: {exc}") from None


def table_rows(out: Path, levels) -> list[dict]:
    """One row per (policy, level, split) found in ``out``'s folders, with the paper's figures."""
    rows = []
    for level in levels:
        for split in ("test", "train"):
            summary = _summary(folder(out, level, split))
            if summary is None:
                continue
            paired = {p["policy"]: p for p in summary.get("paired", []) if p.get("reference") == "fbe"}
            fbe = next((p for p in summary["policies"] if p["policy"] == "fbe"), None)
            for p in summary["policies"]:
                paper = PAPER.get(p["policy"], {}).get(level, {}).get(split)
                d = paired.get(p["policy"], {})
                rows.append({
                    "level": level, "split": split, "policy": p["policy"], "oracle": p.get("oracle", False),
                    "episodes": p["episodes"], "scenes": p["scenes"], "steps": summary.get("step_budget"),
                    "final_mean": p["final_coverage_mean"], "final_std": p["final_coverage_std"],
                    "auc_mean": p["auc_mean"], "auc_std": p["auc_std"],
                    "final_minus_fbe": d.get("final_coverage_diff_mean"), "final_minus_fbe_se": d.get("final_coverage_diff_se"),
                    "final_minus_fbe_se_scenes": d.get("final_coverage_diff_se_scenes"),
                    "auc_minus_fbe": d.get("auc_diff_mean"), "auc_minus_fbe_se": d.get("auc_diff_se"),
                    "auc_minus_fbe_se_scenes": d.get("auc_diff_se_scenes"),
                    "ratio_to_fbe": p["final_coverage_mean"] / fbe["final_coverage_mean"] if fbe else None,
                    "paper_final": paper[0] if paper else None, "paper_auc": paper[2] if paper else None,
                    "paper_ratio_to_fbe": (paper[0] / PAPER["fbe"][level][split][0]) if paper else None,
                })
    return rows


def _ms(mean, std) -> str:
    if mean is None:
        return ""
    return f"{mean:.3f}" + (f" ± {std:.3f}" if std is not None else "")


def _diff(mean, se, se_scenes) -> str:
    if mean is None:
        return ""
    ses = se_text(se, se_scenes)
    return f"{mean:+.3f}" + (f" ({ses})" if ses else "")


def _num(x, fmt: str = ".2f") -> str:
    return "" if x is None else format(x, fmt)


def write_table(out: str | Path, levels=LEVELS) -> str:
    """Write ``table2.md/csv/json`` in ``out`` from its level folders; returns the Markdown."""
    out = Path(out)
    rows = table_rows(out, levels)
    if not rows:
        raise NbpError(f"{out} holds no level results (<level>-test/summary.json): run nbp reproduce table2 first")
    md = ["# Table 2 on generated AiMDoom-style levels",
          "",
          "Ours: mean ± sample std over the episodes (maps x starts); the paper's figures (Table 2 for test = unseen "
          "maps, Tables 7-8 for train = seen maps) beside. Paired: our policy minus FBE on the same map and start, "
          "mean (standard error; with several starts a map, then the standard error over maps, whose starts are not "
          "independent). Ratio: our final coverage over our FBE's; the paper's ratio over its FBE.", ""]
    for level in levels:
        for split in ("test", "train"):
            rs = [r for r in rows if r["level"] == level and r["split"] == split]
            if not rs:
                continue
            md += [f"## {level}, {split} split ({rs[0]['scenes']} maps, {rs[0]['steps']} steps)", "",
                   "| Policy | Episodes | Final Cov. | AUC | paper Final Cov. | paper AUC | Final - FBE (se) | "
                   "AUC - FBE (se) | ratio to FBE | paper ratio |",
                   "|---|---|---|---|---|---|---|---|---|---|"]
            for r in rs:
                name = r["policy"] + (" (oracle)" if r["oracle"] else "")
                md.append(f"| {name} | {r['episodes']} | {_ms(r['final_mean'], r['final_std'])} | "
                          f"{_ms(r['auc_mean'], r['auc_std'])} | {_ms(r['paper_final'], None)} | "
                          f"{_ms(r['paper_auc'], None)} | "
                          f"{_diff(r['final_minus_fbe'], r['final_minus_fbe_se'], r['final_minus_fbe_se_scenes'])} | "
                          f"{_diff(r['auc_minus_fbe'], r['auc_minus_fbe_se'], r['auc_minus_fbe_se_scenes'])} | "
                          f"{_num(r['ratio_to_fbe'])} | {_num(r['paper_ratio_to_fbe'])} |")
            md += ["", f"Coverage curves: [{level}-{split}/coverage.png]({level}-{split}/coverage.png)", ""]
    text = "\n".join(md) + "\n"
    atomic_write_text(out / "table2.md", text)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(out / "table2.csv", buf.getvalue())
    write_json(out / "table2.json", {"rows": rows})
    return text


_KEPT_NOTE = ("*Kept from the earlier version of this page: the results folder it was last written from had no "
              "episodes of this level and split.*")


def _doc_sections(text: str) -> dict:
    """The ``## <level>, <split> split ...`` sections of a results page or table, (level, split) -> text."""
    sections, key, lines = {}, None, []
    for line in text.splitlines():
        if line.startswith("## "):
            if key:
                sections[key] = "\n".join(lines).rstrip() + "\n"
            head = line[3:].split(",", 1)
            split = head[1].split()[0] if len(head) == 2 and head[1].split() else ""
            key = (head[0], split) if head[0] in LEVELS and split in ("test", "train") else None
            lines = [line]
        elif key:
            lines.append(line)
    if key:
        sections[key] = "\n".join(lines).rstrip() + "\n"
    return sections


def write_docs(out: str | Path, doc: str | Path, levels=LEVELS, preamble: str = "") -> Path:
    """Write the results document ``doc`` (e.g. docs/results.md) from the table folder ``out``:
    ``preamble`` (how the runs were made), then :func:`write_table`'s tables, with each level's
    coverage curves copied beside the document (``<doc folder>/figures/table2-<level>-<split>.png``).
    A level and split that ``doc`` already shows but ``out`` has no results of (a results folder of
    another machine, or of one level only) keeps its section of ``doc``, marked as kept, so that
    the page can grow one level at a time; a section of ``out`` replaces the one of ``doc``."""
    import shutil

    out, doc = Path(out), Path(doc)
    text = write_table(out, levels)
    figures = doc.parent / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    for level in levels:
        for split in ("test", "train"):
            src = folder(out, level, split) / "coverage.png"
            if src.is_file():
                shutil.copyfile(src, figures / f"table2-{level}-{split}.png")
                text = text.replace(f"[{level}-{split}/coverage.png]({level}-{split}/coverage.png)",
                                    f"![{level} {split}](figures/table2-{level}-{split}.png)")
    fresh = _doc_sections(text)
    kept = {k: v for k, v in _doc_sections(doc.read_text()).items() if k not in fresh} if doc.is_file() else {}
    for key, section in kept.items():
        if _KEPT_NOTE not in section:
            head, _, rest = section.partition("\n")
            kept[key] = f"{head}\n\n{_KEPT_NOTE}\n{rest}"
    intro = text.split("\n## ", 1)[0]
    intro = intro.split("\n", 1)[1] if intro.startswith("# ") else intro
    body = "\n".join(fresh.get(k) or kept[k] for k in [(lv, sp) for lv in LEVELS for sp in ("test", "train")]
                     if k in fresh or k in kept)
    atomic_write_text(doc, "# Results\n\n" + (preamble.strip() + "\n\n" if preamble else "")
                      + "This page is generated by `nbp reproduce table2 ... --docs` from the results folder; do not "
                      "edit the tables by hand.\n" + intro.rstrip() + "\n\n" + body)
    return doc


def register(sub) -> None:
    """Add ``nbp reproduce table2`` to the sub-command parsers ``sub`` of :func:`nbp.cli.build_parser`."""
    p = sub.add_parser("reproduce", help="the paper's tables on generated data, one command each")
    rsub = p.add_subparsers(dest="reproduce_command", metavar="TABLE")
    t = rsub.add_parser("table2", help="Table 2 (and the seen columns of Tables 7-8) on the four levels",
                        description="For every level: generate its 100 maps into --data if missing (seed 0, 70 "
                        "train, 30 test), run nbp evaluate of --policies on the test split (and the train split "
                        "with --seen) with the level's shipped checkpoint into OUT/<level>-test (-train), then "
                        "write OUT/table2.md/csv/json with the paper's figures beside ours, the paired "
                        "difference to FBE and the ratio to FBE. Parallel and resumable like nbp evaluate: run "
                        "the same command again after a kill; --levels and --policies can grow it.")
    t.add_argument("--out", required=True, help="results folder of the table")
    t.add_argument("--data", default="data/aimdoom", help="dataset folder [default: data/aimdoom]")
    t.add_argument("--levels", default=",".join(LEVELS), help=f"comma-separated levels to evaluate (the table also keeps the levels already in --out) "
                        f"[default: {','.join(LEVELS)}]")
    t.add_argument("--policies", default=",".join(DEFAULT_POLICIES),
                   help=f"comma-separated policies [default: {','.join(DEFAULT_POLICIES)}; add oracle for the ceiling]")
    from nbp.cli_options import add_set, add_sim_preset, add_starts

    add_starts(t, "--starts", "--trajectories", "starts", 5, "start poses per test map [default: 5]")
    t.add_argument("--seen", action="store_true", help="also the train split (the paper's seen columns)")
    add_starts(t, "--seen-starts", "--seen-trajectories", "seen_starts", 1, "start poses per train map [default: 1]")
    t.add_argument("--checkpoint", action="append", default=[], metavar="LEVEL=PATH",
                   help="checkpoint of a level's learned policies [default: the level's shipped one]")
    t.add_argument("--workers", type=int, default=None, help="worker processes [default and 0: one per core]")
    from nbp.cli_options import add_executor

    add_executor(t, "evaluations' episodes (maps are generated on this machine)")
    add_sim_preset(t, default=None)
    t.add_argument("--steps", type=int, default=None, help="step budget [default: each level's, 100/200/400/500]")
    add_set(t, ("sim",), "coverage.epsilon=0.1 (for every evaluation, as in nbp evaluate)")
    t.add_argument("--docs", default=None, metavar="FILE.md",
                   help="also write this results document from the tables (figures copied beside it)")
    t.add_argument("--preamble", default=None, metavar="FILE",
                   help="text put at the top of --docs (how the runs were made)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar (e.g. in logs)")
    t.set_defaults(handler=_cmd_table2, on_interrupt="finished episodes are kept; run the same command again to "
                   "resume")
    p.set_defaults(handler=lambda a, parser=p: (parser.print_help(), 2)[1])


def _cmd_table2(args) -> int:
    levels = [lv.strip() for lv in args.levels.split(",") if lv.strip()]
    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    if not levels or not policies:
        raise NbpError("--levels and --policies must name at least one each")
    from nbp.cli_options import scoped_sets, spelled

    for dest, flag in (("starts", "--starts"), ("seen_starts", "--seen-starts")):
        if getattr(args, dest) < 1:
            raise NbpError(f"{spelled(args, dest, flag)} must be >= 1, got {getattr(args, dest)}")
    sets = scoped_sets(args.set, ("sim",), "nbp reproduce table2")["sim"]
    checkpoints = {}
    for item in args.checkpoint:
        level, sep, path = item.partition("=")
        if not sep or level.strip() not in LEVELS:
            raise NbpError(f"--checkpoint {item!r} is not LEVEL=PATH with LEVEL one of {', '.join(LEVELS)}")
        if not Path(path).is_file():
            raise NbpError(f"--checkpoint {item!r}: no such file")
        checkpoints[level.strip()] = path
    from nbp.cli_options import executor_from_args
    from nbp.workers import use_executor

    with use_executor(executor_from_args(args)):
        out = reproduce(args.out, args.data, levels, policies, args.starts, args.seen, args.seen_starts,
                        args.workers, checkpoints, progress=not args.no_progress, preset=args.sim_preset,
                        steps=args.steps, sets=sets)
    if args.docs:
        preamble = Path(args.preamble).read_text() if args.preamble else ""
        print(f"results document {write_docs(out, args.docs, levels_of_table(out, levels), preamble)}")
    print((out / "table2.md").read_text())
    print(f"tables in {out}/ (table2.md/csv/json; each level's folder has its own tables and coverage.png)")
    return 0
