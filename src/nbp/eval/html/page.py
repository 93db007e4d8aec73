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

import shutil
import time
from pathlib import Path

from nbp.errors import NbpError
from nbp.eval.html.folder import ResultsFolder, read_folder
from nbp.eval.html.pictures import coverage_picture, draw_pictures, pictured
from nbp.eval.html.tables import config_table, escape, note_html, safe_name, scene_table, summary_tables, url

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


def section_name(index: int, results_dir: str | Path) -> str:
    """The anchor of the ``index``-th (from 0) results folder's section, and the name of the folder
    of its files beside index.html."""
    return f"r{index + 1}-{safe_name(Path(results_dir).resolve().name)}"


def _section(index: int, folder: ResultsFolder, out: Path, picture_scenes: int, bar) -> tuple[str, str]:
    """The HTML of one results folder's section and its anchor id; its files go to ``out/<id>/``."""
    anchor = section_name(index, folder.path)
    section = out / anchor
    section.mkdir(parents=True, exist_ok=True)
    parts = [f'<section id="{escape(anchor)}">', f"<h2>{index + 1}. {escape(folder.path.resolve().name)}</h2>",
             f'<p class="note">Results folder <code>{escape(folder.path.resolve())}</code>.</p>',
             "<h3>Configuration</h3>", config_table(folder), "<h3>Summary</h3>", summary_tables(folder)]
    curve = coverage_picture(folder, section, out)
    parts.append("<h3>Coverage over steps</h3>")
    parts.append(f'<a href="{url(curve)}"><img class="curve" src="{url(curve)}" alt="coverage curves"></a>' if curve
                 else '<p class="note">No coverage curves: the folder has no coverage.png and no episode files.</p>')
    drawn, notes = draw_pictures(folder, section, out, picture_scenes, bar)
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
    parts += [f'<p class="note">{note_html(n)}</p>' for n in notes]
    for scene in scenes:
        parts += [f"<h4>{escape(scene)}</h4>", scene_table(folder, scene)]
        figures = []
        for ep, rel, caption in drawn.get(scene, []):
            img = (f'<a href="{url(rel)}"><img src="{url(rel)}" alt="{escape(ep["policy"])} on {escape(scene)}"></a>'
                   if rel is not None else "")
            figures.append(f"<figure>{img}<figcaption>{escape(caption)}</figcaption></figure>")
        if figures:
            parts.append('<div class="pictures">' + "\n".join(figures) + "</div>")
    links = []
    for name in LINKED_FILES:
        if (folder.path / name).is_file():
            shutil.copyfile(folder.path / name, section / name)
            links.append(f'<a href="{url(section.relative_to(out) / name)}">{escape(name)}</a>')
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
    folders = [read_folder(p) for p in paths]
    out = output_folder(out)
    total = sum(len(eps) for f in folders for eps in pictured(f, picture_scenes).values())
    bar = tqdm(total=total, desc="pictures", unit="pic", disable=not progress or total == 0)
    sections = []
    try:
        for i, folder in enumerate(folders):
            sections.append(_section(i, folder, out, picture_scenes, bar))
    finally:
        bar.close()
    contents = "".join(f'<li><a href="#{escape(a)}">{escape(f.path.resolve().name)}</a></li>'
                       for f, (_, a) in zip(folders, sections))
    page = "\n".join([
        "<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>nbp report: {escape(', '.join(f.path.resolve().name for f in folders))}</title>",
        f"<style>{_STYLE}</style>", f"<script>{_CHECK_SCRIPT}</script>", "</head>", "<body>",
        "<h1>nbp results report</h1>",
        f'<p class="note">Written {escape(time.strftime("%Y-%m-%d %H:%M"))} by nbp {escape(__version__)} from '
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
