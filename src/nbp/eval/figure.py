"""``nbp figure greedy-trap``: the paper's Figure 4, episodes of several policies from the same start
on one scene drawn side by side from above (:func:`nbp.viz.topdown.episodes_side_by_side`).

The episodes are run here (``--scene PATH``), or taken from a results folder of ``nbp evaluate``
(``--results DIR``) and replayed from their poses through the simulator to colour the surface
covered and missed (:func:`nbp.eval.html.pictures.replay_episode`, as the HTML report does). In a
results folder :func:`rank_starts` finds a telling start by a stated rule (``--pick``): the first
policy (the greedy one) against the second, on the same scene and start.
"""

from __future__ import annotations

import argparse
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nbp.errors import NbpError, NbpWarning

#: The policies drawn when none are named: the greedy next-best view and the learned planner.
DEFAULT_POLICIES = ("nbv-ig", "nbp")

#: A coverage curve has flattened at the first step after which it gains less than this (a share of
#: the surface) up to the end of the budget (:func:`flat_step`).
FLAT_GAIN = 0.02

#: How ``--pick`` ranks the starts of a results folder, ``{a}`` the first policy (the greedy one) and
#: ``{b}`` the second, on the same scene and start (:func:`rank_starts`, :func:`rule_statement`).
PICK_RULES = {
    "gap": "the start with the largest final-coverage gap {b} - {a} (ties: the larger AUC gap)",
    "stall": "among the starts where {a} ends below {b}, the one where {a}'s coverage curve flattens earliest "
             f"(the first step after which it gains less than {FLAT_GAIN:g} of the surface up to the end of the "
             "budget; ties: the larger final-coverage gap)",
}


def rule_statement(rule: str, a: str = "A", b: str = "B") -> str:
    """What ``--pick rule`` chooses, in words, for the policies ``a`` and ``b``."""
    return PICK_RULES[rule].format(a=a, b=b)


def flat_step(curve, budget: int, gain: float = FLAT_GAIN) -> int:
    """The first step ``t`` after which ``curve`` (padded to ``budget``) rises by less than ``gain``
    up to its end: where an episode stopped finding surface."""
    from nbp.eval.metrics import padded_curve

    c = padded_curve(curve, budget)
    return int(np.flatnonzero(c[-1] - c < gain)[0])


@dataclass
class Candidate:
    """One scene and start of a results folder with an episode of every drawn policy."""

    scene: str
    start: int
    episodes: list  # the episode dicts, in the order of the policies
    budget: int

    @property
    def gap(self) -> float:
        return self.episodes[1]["final_coverage"] - self.episodes[0]["final_coverage"]

    @property
    def auc_gap(self) -> float:
        return self.episodes[1]["auc"] - self.episodes[0]["auc"]

    @property
    def flat(self) -> int:
        return flat_step(self.episodes[0]["coverage_curve"], self.budget)

    def line(self) -> str:
        covs = ", ".join(f"{e['policy']} {e['final_coverage']:.3f}" for e in self.episodes)
        return (f"{self.scene} start {self.start}: {covs}; gap {self.gap:+.3f}, {self.episodes[0]['policy']} "
                f"flat from step {self.flat}")


def candidates(episodes: list[dict], policies: list[str], budget: int, scene: str | None = None) -> list[Candidate]:
    """The (scene, start) pairs of ``episodes`` (a results folder's) where every one of ``policies``
    has an episode, optionally of one ``scene`` only."""
    by_key: dict[tuple, dict] = {}
    for e in episodes:
        if e["policy"] in policies and (scene is None or e["scene"] == scene):
            by_key.setdefault((e["scene"], e["trajectory_index"]), {})[e["policy"]] = e
    return [Candidate(s, k, [got[p] for p in policies], budget) for (s, k), got in sorted(by_key.items())
            if all(p in got for p in policies)]


def rank_starts(found: list[Candidate], rule: str) -> tuple[list[Candidate], str]:
    """``found`` best first by ``rule`` (:data:`PICK_RULES`), and a note when the rule had to widen
    (no start where the first policy ends below the second: ``stall`` then ranks them all)."""
    if rule not in PICK_RULES:
        raise NbpError(f"--pick {rule!r} is not a rule (choose from {', '.join(PICK_RULES)})")
    note = ""
    if rule == "gap":
        return sorted(found, key=lambda c: (-c.gap, -c.auc_gap, c.scene, c.start)), note
    pool = [c for c in found if c.gap > 0]
    if not pool:
        pool, note = list(found), "no start where the first policy ends below the second: ranked over all"
    return sorted(pool, key=lambda c: (c.flat, -c.gap, c.scene, c.start)), note


def match_scene(name: str, scenes: list[str]) -> str:
    """The scene of a results folder called ``name``, or the one whose name ends with ``name``
    (``simple_000070`` for ``test__simple_000070``); one-line error otherwise."""
    if name in scenes:
        return name
    hits = [s for s in scenes if s.endswith(name)]
    if len(hits) == 1:
        return hits[0]
    shown = ", ".join(scenes[:5]) + (", ..." if len(scenes) > 5 else "")
    if not hits:
        raise NbpError(f"no scene {name!r} in the results folder (it holds {shown})")
    raise NbpError(f"scene {name!r} is ambiguous in the results folder: {', '.join(hits[:5])}")


def check_out(out: str | Path) -> Path:
    from nbp.viz.topdown import FIGURE_SUFFIXES

    out = Path(out)
    if out.suffix.lower() not in FIGURE_SUFFIXES:
        raise NbpError(f"--out {out}: name a picture file ending in {', '.join(FIGURE_SUFFIXES)} (the suffix "
                       "decides the type)")
    if out.is_dir():
        raise NbpError(f"--out {out} is a folder: name the picture file")
    return out


def _check_policies(policies: list[str]) -> list[str]:
    if len(policies) < 2:
        raise NbpError(f"--policies names {len(policies)} polic(ies): the figure sets two or more side by side")
    if len(set(policies)) != len(policies):
        raise NbpError(f"--policies names a policy more than once ({','.join(policies)})")
    return policies


def _panel_title(ep: dict) -> str:
    return f"{ep['policy']}: coverage {ep['final_coverage']:.3f} (AUC {ep['auc']:.3f})"


def _figure_title(scene_name: str, start_index: int, start: dict, budget: int) -> str:
    return (f"{scene_name}, start {start_index} (x {start['x']:g}, z {start['z']:g}, heading {start['heading']}): "
            f"{budget} steps")


# -- from a results folder -----------------------------------------------------------------------
def figure_from_results(results: str | Path, out: str | Path, policies: list[str], scene: str | None = None,
                        start_index: int | None = None, pick: str | None = None, show: int = 5) -> Path:
    """The figure of the episodes of ``policies`` from one start of a results folder: ``scene`` and
    ``start_index``, or the best start by the rule ``pick`` (of ``scene`` only when given). Prints
    the ranking's first ``show`` starts. Returns ``out``."""
    from nbp.config import SimConfig
    from nbp.eval.html.folder import read_folder
    from nbp.eval.html.pictures import replay_episode, scene_paths
    from nbp.scenes.scene import load_scene
    from nbp.sim.env import ExplorationEnv
    from nbp.viz.topdown import episodes_side_by_side

    out = check_out(out)
    policies = list(policies)
    _check_policies(policies)
    if pick is None and scene is None:
        raise NbpError("--results needs --scene NAME (and --start-index K), or --pick RULE "
                       f"({', '.join(PICK_RULES)}) to choose the start")
    if pick is not None and pick not in PICK_RULES:
        raise NbpError(f"--pick {pick!r} is not a rule (choose from {', '.join(PICK_RULES)})")
    folder = read_folder(Path(results))
    missing = [p for p in policies if p not in folder.policies]
    if missing:
        raise NbpError(f"{results} holds no episodes of {', '.join(missing)} (it holds {', '.join(folder.policies)})")
    budget = int(folder.config["sim"]["max_steps"])
    scenes = sorted({e["scene"] for e in folder.episodes})
    if scene is not None:
        scene = match_scene(scene, scenes)
    found = candidates(folder.episodes, policies, budget, scene)
    if pick is None:
        k = 0 if start_index is None else start_index
        chosen = next((c for c in found if c.start == k), None)
        if chosen is None:
            have = sorted(c.start for c in found)
            raise NbpError(f"{scene} has no start {k} with episodes of all of {', '.join(policies)}"
                           + (f" (starts: {', '.join(map(str, have))})" if have else ""))
        rule_text = f"chosen by hand: {scene}, start {k}"
    else:
        if start_index is not None:
            raise NbpError("--pick chooses the start: give --start-index without --pick")
        if not found:
            raise NbpError(f"{results}: no start with episodes of all of {', '.join(policies)}")
        ranked, note = rank_starts(found, pick)
        statement = rule_statement(pick, policies[0], policies[1])
        print(f"--pick {pick}: {statement}; over {len(found)} start(s)" + (f" of {scene}" if scene else "")
              + (f" ({note})" if note else ""))
        for i, c in enumerate(ranked[:show]):
            print(f"  {i + 1}. {c.line()}")
        chosen = ranked[0]
        rule_text = f"picked by --pick {pick} over {len(found)} start(s): {statement}"
    try:
        sim = SimConfig.from_dict(folder.config["sim"])
    except (TypeError, ValueError) as exc:
        raise NbpError(f"{results}/config.json: the simulator settings do not load ({exc})") from None
    paths = scene_paths(folder)
    if chosen.scene not in paths:
        raise NbpError(f"the scene files of {chosen.scene} were not found below {folder.config.get('scenes', '?')} "
                       f"(relative to the working directory) or {folder.path / 'scenes'}")
    mesh = {k: folder.config[k] for k in ("up", "scale") if folder.config.get(k) is not None}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NbpWarning)  # said when the episodes ran
        loaded = load_scene(paths[chosen.scene], sim.agent, sim.coverage, **mesh)
        env = ExplorationEnv(loaded, sim)
    panels, gaps = [], []
    for ep in chosen.episodes:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", NbpWarning)
                covered, gap = replay_episode(env, ep)
        except ValueError as exc:  # poses that are no lattice moves: an edited file
            raise NbpError(f"{ep['policy']} on {chosen.scene}, start {chosen.start}: cannot replay ({exc})") from None
        if gap > 1e-6:
            gaps.append(f"{ep['policy']} {gap:.3f}")
        panels.append((ep["trajectory"], covered, _panel_title(ep)))
    note = f"{results}: {rule_text}; {policies[0]} flat from step {chosen.flat} (gains < {FLAT_GAIN:g} after it)"
    if gaps:
        note += "; replayed coverage differs from the recorded by up to " + ", ".join(gaps)
        print(f"note: the replayed coverage differs from the recorded ({', '.join(gaps)}): another ray-casting "
              "back-end or code than the run's; the colours are approximate")
    episodes_side_by_side(loaded, panels, out, title=_figure_title(chosen.scene, chosen.start, chosen.episodes[0]["start"],
                                                                   budget),
                          n_headings=sim.agent.n_headings, move_step=sim.agent.move_step, note=note)
    print(f"{chosen.line()}")
    print(f"figure in {out}")
    return out


# -- running the episodes ------------------------------------------------------------------------
def figure_from_runs(scene_path: str | Path, out: str | Path, policies: list[str], sim_options, seed: int = 0,
                     start_index: int = 0, checkpoint: str | None = None, policy_options: list[str] = (),
                     policy_modules: list[str] = (), up: str | None = None, scale: float | None = None,
                     progress: bool = True) -> Path:
    """Run ``policies`` from start ``start_index`` of ``seed`` on the scene (episode ``start_index``
    of ``nbp evaluate --seed seed``, as ``nbp explore`` runs it) and draw them side by side.
    Returns ``out``."""
    from nbp.eval.benchmark import episode_seed
    from nbp.eval.episode import run_episode
    from nbp.eval.run import level_checkpoint, load_policy_modules, policy_kwargs
    from nbp.policies.registry import make_policy, policy_class
    from nbp.scenes.scene import load_scene
    from nbp.sim.env import ExplorationEnv
    from nbp.viz.topdown import episodes_side_by_side

    out = check_out(out)
    policies = list(policies)
    _check_policies(policies)
    load_policy_modules(policy_modules)
    for name in policies:
        policy_class(name)  # an unknown name: one line, before the scene loads
    if seed < 0:
        raise NbpError("--seed must be non-negative")
    if start_index < 0:
        raise NbpError(f"--start-index must be >= 0, got {start_index}")
    sim = sim_options.config()
    kwargs = policy_kwargs(policies, policy_options, checkpoint)  # bad options: before the scene loads
    scene = load_scene(scene_path, sim.agent, sim.coverage, up=up, scale=scale)
    level = scene.meta.get("level")
    kwargs = policy_kwargs(policies, policy_options, level_checkpoint(checkpoint, policies, {level}))
    sim = sim_options.for_levels(sim, {level})
    env = ExplorationEnv(scene, sim)
    start = scene.start_poses(start_index + 1, seed, sim.agent.n_headings, sim.agent.move_step)[start_index]
    panels, results = [], []
    for name in policies:
        policy = make_policy(name, **kwargs.get(name, {}))
        r = run_episode(env, policy, start, seed=episode_seed(seed, start_index), progress=progress)
        print(f"{name} on {scene.name}: final coverage {r.final_coverage:.3f}, AUC {r.auc:.3f} ({r.steps} steps, "
              f"{r.seconds:.1f} s)")
        results.append(r)
        panels.append((r.trajectory, env.coverage.covered.copy(), _panel_title(r.to_dict())))
    flat = flat_step(results[0].coverage_curve, sim.max_steps)
    note = (f"{scene_path}: seed {seed}, start {start_index}; {policies[0]} flat from step {flat} "
            f"(gains < {FLAT_GAIN:g} after it)")
    episodes_side_by_side(scene, panels, out, title=_figure_title(scene.name, start_index, start.to_dict(),
                                                                  sim.max_steps),
                          n_headings=sim.agent.n_headings, move_step=sim.agent.move_step, note=note)
    print(f"figure in {out}")
    return out


# -- command line --------------------------------------------------------------------------------
def register(sub) -> None:
    """Add ``nbp figure greedy-trap`` to the sub-command parsers ``sub`` of :func:`nbp.cli.build_parser`."""
    from nbp.cli_options import add_mesh_options, add_set, add_sim_preset
    from nbp.policies.registry import policy_names

    p = sub.add_parser("figure", help="the paper's figures drawn from episodes, one command each")
    fsub = p.add_subparsers(dest="figure_command", metavar="FIGURE")
    g = fsub.add_parser(
        "greedy-trap", help="Figure 4: a greedy NBV episode beside a learned one from the same start, from above",
        description="Episodes of two or more policies from the same start on one scene, side by side on the same "
        "axes from above: the floor plan, each path coloured by move, the surface near the agent's height covered "
        "(green) or missed (red), the start, and each policy's final coverage in its panel's title (the paper's "
        "Figure 4: a greedy next-best-view agent stuck in a room beside NBP). Either run the episodes (--scene "
        "PATH, as nbp explore runs them) or take them from a results folder of nbp evaluate (--results DIR, "
        "cheaper: each episode is replayed from its poses) with --scene NAME --start-index K, or with --pick "
        "RULE to choose the start that shows the first policy (A, the greedy one) worst against the second (B): "
        + "; ".join(f"{k}: {rule_statement(k, 'A', 'B')}" for k in PICK_RULES) + ". The ranking's first starts are printed, "
        "and the figure states its rule under the legend.",
        epilog="examples:\n"
        "  nbp figure greedy-trap --results results/table2/simple-test --pick gap --out fig.png\n"
        "  nbp figure greedy-trap --results results/table2/simple-test --scene simple_000070 --start-index 0 "
        "--out fig.pdf\n"
        "  nbp figure greedy-trap --scene data/aimdoom/simple/test/simple_000070 --policies nbv-ig,nbp "
        "--out fig.png",
        formatter_class=_Formatter)
    g.add_argument("--out", required=True, metavar="FILE", help="the picture: .png, .pdf or .svg (by the suffix)")
    g.add_argument("--policies", default=",".join(DEFAULT_POLICIES),
                   help="comma-separated, one panel each in this order, two or more; the first is the one --pick "
                   f"looks at (the greedy one), the second its opponent: {', '.join(policy_names())} "
                   f"[default: {','.join(DEFAULT_POLICIES)}]")
    g.add_argument("--results", default=None, metavar="DIR", help="take the episodes from this results folder of "
                   "nbp evaluate instead of running them (its simulator settings and scene files)")
    g.add_argument("--scene", default=None, help="without --results: the mesh file or scene folder to run on; with "
                   "--results: the scene's name in the folder (or its end, e.g. simple_000070)")
    g.add_argument("--start-index", type=int, default=None, metavar="K", help="which start pose of the scene (episode K of nbp "
                   "evaluate) [default: 0]")
    g.add_argument("--pick", default=None, choices=list(PICK_RULES), help="with --results: choose the start by this "
                   "rule, over every scene (or the --scene's starts)")
    g.add_argument("--seed", type=int, default=0, help="without --results: the seed of the episodes and of start "
                   "poses beyond the scene's recorded ones, as nbp evaluate's [default: 0]")
    add_sim_preset(g)
    g.add_argument("--steps", type=int, default=None, help="without --results: the step budget [default: the "
                   "scene's level's, else the preset's]")
    add_set(g, ("sim",), "agent.move_step=1.0")
    g.add_argument("--checkpoint", default=None, help="without --results: model checkpoint of the learned policies "
                   "[default: the shipped one of the scene's level]")
    g.add_argument("--policy-option", action="append", default=[], metavar="KEY=VALUE",
                   help="without --results: an option of the policies that have it, or POLICY:KEY=VALUE (as nbp evaluate's)")
    g.add_argument("--policy-module", action="append", default=[], metavar="FILE.py|MODULE",
                   help="a Python file or module defining policies of your own; repeatable")
    add_mesh_options(g)
    g.add_argument("--no-progress", action="store_true", help="no progress bar (e.g. in logs)")
    g.set_defaults(handler=_cmd_greedy_trap, on_interrupt="the figure was not written")
    p.set_defaults(handler=lambda a, parser=p: (parser.print_help(), 2)[1])


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Wraps the description (argparse's default) but keeps the examples' lines as written."""

    def _fill_text(self, text, width, indent):
        if text.startswith("examples:"):
            return super()._fill_text(text, width, indent)
        return argparse.HelpFormatter._fill_text(self, text, width, indent)


def _cmd_greedy_trap(args) -> int:
    from nbp.cli_options import scoped_sets
    from nbp.config import SimOptions

    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    if args.results is not None:
        given = [flag for flag, value in (("--seed", args.seed != 0), ("--steps", args.steps is not None),
                                          ("--set", bool(args.set)), ("--checkpoint", args.checkpoint),
                                          ("--policy-option", bool(args.policy_option)),
                                          ("--up", args.up), ("--scale", args.scale is not None),
                                          ("--sim-preset", args.sim_preset != "aimdoom")) if value]
        if given:
            raise NbpError(f"{', '.join(given)}: the episodes of --results were run with the folder's settings; "
                           "leave them out (or run the episodes with --scene PATH)")
        from nbp.eval.run import load_policy_modules

        load_policy_modules(args.policy_module)
        figure_from_results(args.results, args.out, policies, scene=args.scene, start_index=args.start_index,
                            pick=args.pick)
        return 0
    if args.pick is not None:
        raise NbpError("--pick ranks the episodes of a results folder: give --results DIR")
    if args.scene is None:
        raise NbpError("give --scene PATH (a mesh file or scene folder) to run the episodes, or --results DIR")
    if not Path(args.scene).exists():
        raise NbpError(f"--scene {args.scene}: no such file or folder")
    sets = scoped_sets(args.set, ("sim",), "nbp figure greedy-trap")["sim"]
    options = SimOptions(preset=args.sim_preset, sets=tuple(sets), steps=args.steps)
    figure_from_runs(args.scene, args.out, policies, options, seed=args.seed,
                     start_index=0 if args.start_index is None else args.start_index, checkpoint=args.checkpoint,
                     policy_options=args.policy_option, policy_modules=args.policy_module, up=args.up,
                     scale=args.scale, progress=not args.no_progress)
    return 0
