"""``nbp report``: one static HTML page over results folders of ``nbp evaluate`` (or ``nbp compare``).

The page (``index.html``) and everything it shows lie in one folder and are linked by relative
paths, with the style and the one script inline: it opens from the file system (``file://``), with
no server and no network, and can be moved or zipped whole. Per results folder it shows:

- its configuration (simulator preset, step budget, policies, scenes, the nbp code that ran it);
- the summary table (mean ± sample std of final coverage and AUC per policy) and the paired
  differences against the reference policy (FBE when evaluated), as in the folder's summary.md;
- the coverage curves (the folder's coverage.png, or drawn from its episodes when it has none);
- per scene, a small table of its policies, and for the first ``picture_scenes`` scenes a top-down
  picture of each policy's episode from the first start pose: the episode files hold the poses,
  which are replayed through the simulator (deterministic) to colour the surface covered / missed.

No reconstruction viewer: a results folder stores no point clouds, and one per pictured episode
(about 1 MB each) would make the page heavy; each picture says how ``nbp explore`` replays the
episode with its ``reconstruction.ply``.

The page checks itself when it loads (a small inline script): every picture loaded, no script or
resource error; it writes the outcome into its ``#nbp-status`` element (also read by the tests
through a headless browser).
"""

from __future__ import annotations

import html
import json
import os
import re
import shutil
import time
import urllib.parse
import warnings
from pathlib import Path

from nbp.errors import NbpError, NbpWarning

#: Scenes of each results folder with top-down pictures, by default (sorted by name; each picture
#: replays one episode through the simulator, a few seconds each).
PICTURE_SCENES = 4

#: The small files of a results folder that the page links to (copied beside it).
LINKED_FILES = ("summary.md", "summary.csv", "paired.csv", "episodes.csv", "config.json")

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 1.5em auto; max-width: 1200px; padding: 0 1em; color: #222; }
h1 { font-size: 1.6em; } h2 { border-bottom: 2px solid #ccd; padding-bottom: .2em; margin-top: 2em; }
table { border-collapse: collapse; margin: .6em 0; font-size: .92em; }
th, td { border: 1px solid #ccd; padding: .25em .6em; text-align: left; }
th { background: #eef1f8; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
table.config th { width: 12em; }
p.note { color: #555; font-size: .9em; }
#nbp-status { padding: .4em .8em; border-radius: 4px; background: #eee; font-size: .9em; }
#nbp-status.ok { background: #e3f4e3; } #nbp-status.bad { background: #fbe3e3; }
.pictures { display: flex; flex-wrap: wrap; gap: 1em; }
figure { margin: 0; width: 360px; } figure img { width: 100%; border: 1px solid #ccd; }
figcaption { font-size: .82em; color: #444; }
img.curve { max-width: 700px; width: 100%; }
code { background: #f3f3f3; padding: 0 .2em; }
"""

# Runs before the body is parsed, so that its capturing listener sees every picture that fails to
# load (their error events do not bubble) and every script error; on load it checks each picture
# and writes the outcome into #nbp-status (data-* attributes for the tests, a line for the reader).
_CHECK_SCRIPT = """
(function () {
  var problems = [];
  window.addEventListener("error", function (e) {
    var t = e.target;
    problems.push(t && t.getAttribute && t.getAttribute("src") ? "not loaded: " + t.getAttribute("src")
                  : "script error: " + e.message);
  }, true);
  window.addEventListener("load", function () {
    var images = Array.prototype.slice.call(document.images);
    var broken = images.filter(function (i) { return !(i.complete && i.naturalWidth > 0); });
    broken.forEach(function (i) {
      var m = "not loaded: " + i.getAttribute("src");
      if (problems.indexOf(m) < 0) { problems.push(m); }
    });
    var status = document.getElementById("nbp-status");
    status.setAttribute("data-images", String(images.length));
    status.setAttribute("data-loaded", String(images.length - broken.length));
    status.setAttribute("data-tables", String(document.querySelectorAll("table").length));
    status.setAttribute("data-problems", String(problems.length));
    status.className = problems.length ? "bad" : "ok";
    status.textContent = problems.length
      ? "Page check: " + problems.length + " problem(s): " + problems.join("; ")
      : "Page check: all " + images.length + " pictures loaded, no errors.";
  });
})();
"""


# -- reading a results folder ------------------------------------------------------------------
class _Folder:
    """What the page shows of one results folder (read by :func:`_read_folder`)."""

    def __init__(self, path: Path, config: dict, episodes: list[dict], summary: dict, damaged: int):
        self.path = path
        self.config = config
        self.episodes = episodes  # finished episodes with their curves and poses ([] for a compare folder)
        self.summary = summary  # as summary.json: epsilon, step_budget, policies, paired, per_scene
        self.damaged = damaged  # episode files left out (unreadable or not an episode)

    @property
    def policies(self) -> list[str]:
        return [r["policy"] for r in self.summary["policies"]]


def _read_folder(path: Path) -> _Folder:
    """Read a results folder of ``nbp evaluate`` or ``nbp compare``; a one-line ``NbpError`` when it
    is none (missing, a file, no config.json, no finished episode) or cannot be read."""
    from nbp.io import read_json_object

    if not path.exists():
        raise NbpError(f"{path}: no such folder")
    if not path.is_dir():
        raise NbpError(f"{path} is a file, not a results folder of nbp evaluate")
    if not os.access(path, os.R_OK | os.X_OK):
        raise NbpError(f"cannot read {path}: permission denied")
    config = read_json_object(path / "config.json", "is it a results folder of nbp evaluate?")
    if not isinstance(config.get("sim"), dict) or not isinstance(config["sim"].get("max_steps"), int):
        raise NbpError(f"{path / 'config.json'} holds no simulator settings: is it a results folder of nbp evaluate?")
    episodes, damaged = _episodes(path)
    summary = _summary(path, config, episodes)
    if not summary["policies"]:
        raise NbpError(f"{path} holds no finished episode")
    return _Folder(path, config, episodes, summary, damaged)


def _episodes(path: Path) -> tuple[list[dict], int]:
    """The finished episodes in ``path/episodes/<scene>/<policy>__<k>.json`` and the number of
    files there that are none (damaged, foreign)."""
    from nbp.eval.benchmark import valid_episode

    rows, damaged = [], 0
    for f in sorted((path / "episodes").glob("*/*.json")):
        try:
            d = json.loads(f.read_text())
        except (OSError, ValueError):
            d = None
        if valid_episode(d):
            rows.append(d)
        else:
            damaged += 1
    return rows, damaged


def _summary(path: Path, config: dict, episodes: list[dict]) -> dict:
    """The folder's summary.json when it is readable and whole (it holds the run's choice of
    reference and its oracle marks); else the same tables computed from its episode files (a run
    stopped before it wrote them, a damaged file)."""
    from nbp.eval.report import default_reference, paired_differences, summarize
    from nbp.policies.registry import is_oracle

    epsilon = (config["sim"].get("coverage") or {}).get("epsilon")
    try:
        summary = json.loads((path / "summary.json").read_text())
    except (OSError, ValueError):
        summary = None
    if isinstance(summary, dict):
        summary.setdefault("epsilon", epsilon)
        summary.setdefault("step_budget", config["sim"]["max_steps"])
        summary.setdefault("paired", [])
        summary.setdefault("per_scene", {})
        if _renders(summary):
            return summary
    listed = [p for p in config.get("policies") or [] if isinstance(p, str)]
    policies = list(dict.fromkeys(listed + [r["policy"] for r in episodes]))
    oracles = [p for p in policies if is_oracle(p)]
    reference = default_reference(policies)
    return {"epsilon": epsilon, "step_budget": config["sim"]["max_steps"],
            "policies": summarize(episodes, policies, oracles),
            "paired": paired_differences(episodes, policies, reference, oracles) if reference else [],
            "per_scene": {s: summarize([r for r in episodes if r["scene"] == s], policies, oracles)
                          for s in sorted({r["scene"] for r in episodes})}}


def _renders(summary: dict) -> bool:
    """Whether the tables of ``summary`` (as summary.json) can be written: a file edited by hand or
    cut short is no summary (the tables are computed from the episodes instead)."""
    from nbp.eval.report import markdown_table, paired_markdown

    try:
        if not summary["policies"] or not all(isinstance(r["policy"], str) for r in summary["policies"]):
            return False
        markdown_table(summary["policies"], float(summary["epsilon"]), int(summary["step_budget"]))
        paired_markdown(summary["paired"])
        for rows in summary["per_scene"].values():
            markdown_table(rows, float(summary["epsilon"]), int(summary["step_budget"]))
    except (KeyError, TypeError, ValueError, AttributeError, IndexError):
        return False
    return True


# -- HTML pieces ---------------------------------------------------------------------------------
def _e(text) -> str:
    return html.escape(str(text), quote=True)


def _note(text: str) -> str:
    """``text`` escaped for HTML, with the spans between backticks set as ``<code>``."""
    return re.sub(r"`([^`]+)`", r"<code>\1</code>", _e(text))


def _url(relative: Path | str) -> str:
    """A relative path as an ``src`` / ``href`` (each part percent-encoded: scene names may hold
    characters a URL reserves)."""
    return "/".join(urllib.parse.quote(part) for part in Path(relative).parts)


def _safe_name(text: str) -> str:
    """``text`` as a file name of letters, digits, ``.``, ``_`` and ``-`` only."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._") or "x"


def markdown_to_html(text: str, tables_only: bool = False) -> str:
    """The Markdown of :mod:`nbp.eval.report` (pipe tables, ``###`` headings, paragraphs) as HTML;
    ``tables_only`` keeps only the tables. Numbers are right-aligned."""
    out, rows = [], []

    def flush():
        if not rows:
            return
        head, body = rows[0], [r for r in rows[1:] if not all(set(c) <= set("-: ") for c in r)]
        lines = ["<table>", "<tr>" + "".join(f"<th>{_e(c)}</th>" for c in head) + "</tr>"]
        for r in body:
            lines.append("<tr>" + "".join(
                f'<td class="num">{_e(c)}</td>' if re.fullmatch(r"[-+]?[\d.]+( ± [\d.]+| \(.*\)| / \d+| of \d+)?", c)
                else f"<td>{_e(c)}</td>" for c in r) + "</tr>")
        out.append("\n".join(lines + ["</table>"]))
        rows.clear()

    for line in text.splitlines():
        line = line.strip()
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip("|").split("|")])
            continue
        flush()
        if not line or tables_only:
            continue
        if line.startswith("#"):
            out.append(f"<h4>{_e(line.lstrip('#').strip())}</h4>")
        else:
            out.append(f'<p class="note">{_e(line)}</p>')
    flush()
    return "\n".join(out)


def _config_table(folder: _Folder) -> str:
    """The folder's settings that decide its numbers, as a two-column table."""
    c, sim = folder.config, folder.config["sim"]
    cam, agent, cov = (sim.get(k) if isinstance(sim.get(k), dict) else {} for k in ("camera", "agent", "coverage"))
    scenes = sorted({r["scene"] for r in folder.episodes}) or sorted(folder.summary.get("per_scene") or {})
    code = c.get("nbp") if isinstance(c.get("nbp"), dict) else {}
    sources = {}
    for r in folder.episodes:
        sources[r.get("nbp_source") or "unrecorded"] = sources.get(r.get("nbp_source") or "unrecorded", 0) + 1
    rows = [
        ("simulator preset", f"{sim.get('name', '?')}: camera {cam.get('width', '?')}x{cam.get('height', '?')} px, "
                             f"move step {agent.get('move_step', '?')} m, {agent.get('n_headings', '?')} headings, "
                             f"backend {sim.get('backend', '?')}"),
        ("step budget", sim.get("max_steps")),
        ("coverage threshold", f"epsilon {cov.get('epsilon', '?')} m"),
        ("policies", ", ".join(folder.policies)),
    ]
    if c.get("compared"):
        rows.append(("compared folders", ", ".join(map(str, c["compared"]))))
    else:
        rows.append(("scenes", f"{len(scenes)} from {c.get('scenes', '?')}"
                               + (f" (split {c['split']})" if c.get("split") else "")))
        rows.append(("start poses", f"{c.get('trajectories', '?')} a scene, seed {c.get('seed', '?')}"))
    if c.get("checkpoint"):
        rows.append(("checkpoint", c["checkpoint"]))
    if c.get("policy_options"):
        rows.append(("policy options", ", ".join(map(str, c["policy_options"]))))
    source = str(code.get("source_sha256", "?"))[:16]
    rows.append(("code (last run)", f"nbp {code.get('version', '?')}, source {source}"))
    if sources:
        rows.append(("code (episodes)", ", ".join(f"{k}: {n}" for k, n in sorted(sources.items()))))
    if folder.damaged:
        rows.append(("left out", f"{folder.damaged} damaged episode file(s)"))
    counted = sum(r["episodes"] for r in folder.summary["policies"] if isinstance(r.get("episodes"), int))
    if folder.episodes and counted != len(folder.episodes):  # e.g. a resumed run stopped before its tables
        rows.append(("note", f"the tables (summary.json) count {counted} episodes, the folder holds "
                             f"{len(folder.episodes)} finished episode files: nbp evaluate on the folder again "
                             "updates its tables"))
    return ('<table class="config">\n' + "\n".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in rows)
            + "\n</table>")


def _tables(folder: _Folder) -> str:
    """The summary and paired tables, with the text of the folder's summary.md."""
    from nbp.eval.report import markdown_table, paired_markdown

    s = folder.summary
    text = markdown_table(s["policies"], s["epsilon"], s["step_budget"])
    if s["paired"]:
        text += "\n" + paired_markdown(s["paired"])
    return markdown_to_html(text)


def _scene_table(folder: _Folder, scene: str) -> str:
    from nbp.eval.report import markdown_table, summarize

    rows = folder.summary["per_scene"].get(scene)
    if not isinstance(rows, list) or not rows:
        rows = summarize([r for r in folder.episodes if r["scene"] == scene], folder.policies)
    return markdown_to_html(markdown_table(rows, folder.summary["epsilon"], folder.summary["step_budget"]),
                            tables_only=True)


# -- pictures ------------------------------------------------------------------------------------
def _scene_paths(folder: _Folder) -> dict[str, Path]:
    """Scene name in the episode files -> its mesh path, found below the folder's ``--scenes``
    (as given, relative to the working directory) or its own ``scenes`` folder (the demo's)."""
    from nbp.eval.benchmark import discover_scenes, scene_key

    found: dict[str, Path] = {}
    roots = [Path(folder.config["scenes"])] if isinstance(folder.config.get("scenes"), str) else []
    roots.append(folder.path / "scenes")
    for root in roots:
        if not root.exists():
            continue
        try:
            split = folder.config.get("split") if isinstance(folder.config.get("split"), str) else None
            for p in discover_scenes(root, split):
                found.setdefault(scene_key(p, root), p)
        except (NbpError, OSError):
            continue
    return found


def _pictured(folder: _Folder, picture_scenes: int) -> dict[str, list[dict]]:
    """Scene -> the episodes to draw: of the first ``picture_scenes`` scenes (by name), each
    policy's episode from the lowest start index that every policy of the scene ran (the same
    start across the policies), else each policy's lowest."""
    by_scene: dict[str, list[dict]] = {}
    for r in folder.episodes:
        by_scene.setdefault(r["scene"], []).append(r)
    chosen = {}
    for scene in sorted(by_scene)[:max(picture_scenes, 0)]:
        rows = by_scene[scene]
        present = {r["policy"] for r in rows}
        policies = [p for p in folder.policies if p in present] + sorted(present - set(folder.policies))
        common = set.intersection(*({r["trajectory_index"] for r in rows if r["policy"] == p} for p in policies))
        picks = []
        for p in policies:
            mine = sorted((r for r in rows if r["policy"] == p), key=lambda r: r["trajectory_index"])
            first = min(common) if common else mine[0]["trajectory_index"]
            picks.append(next(r for r in mine if r["trajectory_index"] == first))
        chosen[scene] = picks
    return chosen


def replay_episode(env, episode: dict):
    """Replay ``episode`` (an episode file's dict: ``start``, ``trajectory`` ``[[x, z, heading], ...]``
    in metres and heading indices) in ``env`` by its poses: each step's move is the lattice move
    between two consecutive poses (a refused move kept the pose: replayed as staying, which the
    simulator renders alike). Returns ``(covered (N,) bool over the scene's ground-truth points,
    the largest difference of the replayed coverage curve from the recorded one)``."""
    import numpy as np

    from nbp.pose import Pose
    from nbp.sim.motion import move_between

    n = env.config.agent.n_headings
    s = episode["start"]
    env.reset(start=Pose(float(s["x"]), env.scene.camera_y, float(s["z"]), int(s["heading"]), n))
    poses = episode["trajectory"]
    for a, b in zip(poses[:-1], poses[1:]):
        if env.step_count >= env.config.max_steps:
            break
        move = move_between(np.asarray(a[:2], dtype=np.float64), np.asarray(b[:2], dtype=np.float64),
                            env.config.agent.move_step)
        env.step((move, int(b[2]) % n))
    recorded, replayed = episode["coverage_curve"], env.coverage_curve
    gap = max((abs(x - y) for x, y in zip(recorded, replayed)), default=0.0)
    if len(recorded) != len(replayed):
        gap = max(gap, 1.0)
    return env.coverage.covered.copy(), float(gap)


def _draw_pictures(folder: _Folder, section: Path, out: Path, picture_scenes: int, bar) -> tuple[dict, list[str]]:
    """Draw the top-down pictures of :func:`_pictured` into ``section/topdown``; returns (scene ->
    [(episode, picture path relative to ``out`` or None, caption)], notes for the page)."""
    from nbp.config import SimConfig
    from nbp.scenes.scene import load_scene
    from nbp.sim.env import ExplorationEnv
    from nbp.viz.topdown import episode_picture

    chosen = _pictured(folder, picture_scenes)
    notes = []
    if not chosen:
        return {}, notes
    try:
        sim = SimConfig.from_dict(folder.config["sim"])
    except (NbpError, TypeError, ValueError) as exc:
        return {}, [f"no top-down pictures: the folder's simulator settings do not load ({exc})"]
    paths = _scene_paths(folder)
    missing = [s for s in chosen if s not in paths]
    if missing:
        notes.append(f"no top-down pictures of {', '.join(missing)}: its scene files were not found below "
                     f"{folder.config.get('scenes', '?')} (relative to the working directory) or "
                     f"{folder.path / 'scenes'}")
    drawn: dict[str, list] = {}
    mesh = {k: folder.config[k] for k in ("up", "scale") if folder.config.get(k) is not None}
    for scene_name, episodes in chosen.items():
        if scene_name not in paths:
            bar.update(len(episodes))
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", NbpWarning)  # said when the episodes ran
                scene = load_scene(paths[scene_name], sim.agent, sim.coverage, **mesh)
                env = ExplorationEnv(scene, sim)
        except (NbpError, OSError, ValueError) as exc:
            notes.append(f"no top-down pictures of {scene_name}: the scene does not load ({exc})")
            bar.update(len(episodes))
            continue
        for ep in episodes:
            k, policy = ep["trajectory_index"], ep["policy"]
            rel = section.relative_to(out) / picture_name(scene_name, policy, k)
            caption = (f"{policy}, start {k}: final coverage {ep['final_coverage']:.3f}, AUC {ep['auc']:.3f}, "
                       f"{len(ep['trajectory']) - 1} steps, {ep.get('blocked_moves', 0)} refused")
            try:
                covered, gap = replay_episode(env, ep)
                if gap > 1e-6:  # another ray-casting back-end or code than the run's: the colours are approximate
                    caption += f" (replayed coverage differs from the recorded by up to {gap:.3f})"
                episode_picture(scene, ep["trajectory"], covered, out / rel, n_headings=sim.agent.n_headings,
                                title=f"{policy} on {scene_name}, start {k}: coverage {ep['final_coverage']:.3f}")
                drawn.setdefault(scene_name, []).append((ep, rel, caption))
            except (NbpError, ValueError, TypeError, IndexError) as exc:  # no lattice path: an edited file
                drawn.setdefault(scene_name, []).append((ep, None, f"{caption}; not drawn: {exc}"))
            bar.update(1)
    return drawn, notes


def _coverage_picture(folder: _Folder, section: Path, out: Path) -> Path | None:
    """The folder's coverage.png copied into ``section``, or drawn there from its episodes' curves;
    its path relative to ``out`` (None when there is neither)."""
    target = section / "coverage.png"
    if (folder.path / "coverage.png").is_file():
        shutil.copyfile(folder.path / "coverage.png", target)
        return target.relative_to(out)
    if not folder.episodes:
        return None
    from nbp.eval.metrics import padded_curve
    from nbp.viz.topdown import coverage_plot

    budget = folder.summary["step_budget"]
    curves = {p: [padded_curve(r["coverage_curve"], budget) for r in folder.episodes if r["policy"] == p]
              for p in folder.policies}
    coverage_plot({k: v for k, v in curves.items() if v}, target,
                  title=f"{len({r['scene'] for r in folder.episodes})} scene(s), {budget} steps")
    return target.relative_to(out)


def section_name(index: int, results_dir: str | Path) -> str:
    """The anchor of the ``index``-th (from 0) results folder's section, and the name of the folder
    of its files beside index.html."""
    return f"r{index + 1}-{_safe_name(Path(results_dir).resolve().name)}"


def picture_name(scene: str, policy: str, trajectory_index: int) -> str:
    """Where an episode's top-down picture lies in its section's folder."""
    return f"topdown/{_safe_name(scene)}__{_safe_name(policy)}__{trajectory_index}.png"


def _section(index: int, folder: _Folder, out: Path, picture_scenes: int, bar) -> tuple[str, str]:
    """The HTML of one results folder's section and its anchor id; its files go to ``out/<id>/``."""
    anchor = section_name(index, folder.path)
    section = out / anchor
    section.mkdir(parents=True, exist_ok=True)
    parts = [f'<section id="{_e(anchor)}">', f"<h2>{index + 1}. {_e(folder.path.resolve().name)}</h2>",
             f'<p class="note">Results folder <code>{_e(folder.path.resolve())}</code>.</p>',
             "<h3>Configuration</h3>", _config_table(folder), "<h3>Summary</h3>", _tables(folder)]
    curve = _coverage_picture(folder, section, out)
    parts.append("<h3>Coverage over steps</h3>")
    parts.append(f'<a href="{_url(curve)}"><img class="curve" src="{_url(curve)}" alt="coverage curves"></a>' if curve
                 else '<p class="note">No coverage curves: the folder has no coverage.png and no episode files.</p>')
    drawn, notes = _draw_pictures(folder, section, out, picture_scenes, bar)
    scenes = sorted(folder.summary["per_scene"]) or sorted({r["scene"] for r in folder.episodes})
    parts.append("<h3>Scenes</h3>")
    if not folder.episodes:
        notes.insert(0, "No top-down pictures: the folder holds no episode files (a folder of nbp compare: they are "
                        "in the folders it compared).")
    elif picture_scenes == 0:
        notes.insert(0, "No top-down pictures (nbp report --picture-scenes 0).")
    elif len(scenes) > picture_scenes:
        notes.insert(0, f"Top-down pictures of the first {min(picture_scenes, len(scenes))} of the {len(scenes)} "
                        "scenes (by name), from the first start pose of each (nbp report --picture-scenes sets how "
                        "many); the others have their table only.")
    else:
        notes.insert(0, "Top-down pictures of every scene, from its first start pose.")
    if drawn:
        notes.append("Each picture replays the episode's poses in the simulator: floor plan, path coloured by move, "
                     "the surface near the camera's height covered (green) or missed (red). No reconstruction "
                     "viewer: `nbp explore --scene SCENE --policy POLICY --seed SEED --start-index K` with the "
                     "folder's simulator settings replays an episode and writes its reconstruction.ply.")
    parts += [f'<p class="note">{_note(n)}</p>' for n in notes]
    for scene in scenes:
        parts += [f"<h4>{_e(scene)}</h4>", _scene_table(folder, scene)]
        figures = []
        for ep, rel, caption in drawn.get(scene, []):
            img = (f'<a href="{_url(rel)}"><img src="{_url(rel)}" alt="{_e(ep["policy"])} on {_e(scene)}"></a>'
                   if rel is not None else "")
            figures.append(f"<figure>{img}<figcaption>{_e(caption)}</figcaption></figure>")
        if figures:
            parts.append('<div class="pictures">' + "\n".join(figures) + "</div>")
    links = []
    for name in LINKED_FILES:
        if (folder.path / name).is_file():
            shutil.copyfile(folder.path / name, section / name)
            links.append(f'<a href="{_url(section.relative_to(out) / name)}">{_e(name)}</a>')
    if links:
        parts.append(f'<p class="note">The folder\'s tables (copied): {" · ".join(links)}</p>')
    parts.append("</section>")
    return "\n".join(parts), anchor


# -- the page ------------------------------------------------------------------------------------
def write_report(results_dirs: list[str | Path], out: str | Path, picture_scenes: int = PICTURE_SCENES,
                 progress: bool = True) -> Path:
    """Write ``out/index.html`` over ``results_dirs`` (results folders of ``nbp evaluate`` or
    ``nbp compare``), one section each, with the pictures it shows in ``out/r<i>-<name>/``; return
    the page's path. ``picture_scenes``: scenes of each folder with top-down pictures (one per policy,
    from the first start; 0: none). ``progress``: a bar while the pictures are drawn.

    ``NbpError`` (one line) when a folder is no results folder (missing, a file, empty, no finished
    episode, unreadable), is given twice, or is ``out`` itself; every folder is read before
    anything is written."""
    from tqdm import tqdm

    from nbp import __version__
    from nbp.io import atomic_write_text, output_folder

    if not results_dirs:
        raise NbpError("report needs one results folder or more")
    if picture_scenes < 0:
        raise NbpError(f"--picture-scenes must be >= 0, got {picture_scenes}")
    paths = [Path(p) for p in results_dirs]
    out = Path(out)
    resolved = [p.resolve() for p in paths]
    if len(set(resolved)) < len(resolved):
        raise NbpError("a results folder is given twice")
    if out.resolve() in resolved:
        raise NbpError("--out must be a folder of its own (e.g. RESULTS/report), not a results folder")
    if (out / "config.json").is_file() or (out / "episodes").is_dir():
        raise NbpError(f"{out} is a results folder: choose another --out")
    folders = [_read_folder(p) for p in paths]
    out = output_folder(out)
    total = sum(len(eps) for f in folders for eps in _pictured(f, picture_scenes).values())
    bar = tqdm(total=total, desc="pictures", unit="pic", disable=not progress or total == 0)
    sections = []
    try:
        for i, folder in enumerate(folders):
            sections.append(_section(i, folder, out, picture_scenes, bar))
    finally:
        bar.close()
    contents = "".join(f'<li><a href="#{_e(a)}">{_e(f.path.resolve().name)}</a></li>'
                       for f, (_, a) in zip(folders, sections))
    page = "\n".join([
        "<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>nbp report: {_e(', '.join(f.path.resolve().name for f in folders))}</title>",
        f"<style>{_STYLE}</style>", f"<script>{_CHECK_SCRIPT}</script>", "</head>", "<body>",
        "<h1>nbp results report</h1>",
        f'<p class="note">Written {_e(time.strftime("%Y-%m-%d %H:%M"))} by nbp {_e(__version__)} from '
        f"{len(folders)} results folder(s). Coverage is the share of the scene's ground-truth surface points "
        "within epsilon of a depth point seen; AUC its mean over the steps.</p>",
        '<p id="nbp-status">Page check: running (it needs JavaScript).</p>',
        f"<ul>{contents}</ul>", *(s for s, _ in sections), "</body>", "</html>", ""])
    index = out / "index.html"
    atomic_write_text(index, page)
    return index


# -- command line --------------------------------------------------------------------------------
def register(sub) -> None:
    """Add ``nbp report`` to the sub-command parsers ``sub`` of :func:`nbp.cli.build_parser`."""
    p = sub.add_parser("report", help="a static HTML page of results folders (tables, curves, top-down pictures)",
                       description="Write one self-contained folder (index.html and its pictures, relative links, "
                       "nothing from the network: it opens from the file system) over results folders of nbp "
                       "evaluate or nbp compare: configuration, summary and paired tables, coverage curves, per "
                       "scene a table and top-down pictures of each policy from its first start pose (replayed "
                       "from the episode files).")
    p.add_argument("folders", nargs="+", metavar="RESULTS", help="results folders (one section each)")
    p.add_argument("--out", required=True, help="folder for index.html and its pictures")
    p.add_argument("--picture-scenes", type=int, default=PICTURE_SCENES, metavar="N",
                   help="scenes of each folder with top-down pictures, first by name (0: none) "
                   f"[default: {PICTURE_SCENES}]")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (e.g. in logs)")
    p.set_defaults(handler=_cmd_report, on_interrupt="the page was not written")


def _cmd_report(args) -> int:
    index = write_report(args.folders, args.out, picture_scenes=args.picture_scenes, progress=not args.no_progress)
    print(f"report in {index} (open it in a browser: file://{index.resolve()})")
    return 0
