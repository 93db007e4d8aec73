"""The report's text: HTML escaping and relative links, the Markdown tables of :mod:`nbp.eval.report`
as HTML, and a results folder's configuration, summary and per-scene tables."""

from __future__ import annotations

import html
import re
import urllib.parse
from pathlib import Path

from nbp.eval.html.folder import ResultsFolder


def escape(text) -> str:
    """``text`` for HTML text and attribute values."""
    return html.escape(str(text), quote=True)


def note_html(text: str) -> str:
    """``text`` escaped for HTML, with the spans between backticks set as ``<code>``."""
    return re.sub(r"`([^`]+)`", r"<code>\1</code>", escape(text))


def url(relative: Path | str) -> str:
    """A relative path as an ``src`` / ``href`` (each part percent-encoded: scene names may hold
    characters a URL reserves)."""
    return "/".join(urllib.parse.quote(part) for part in Path(relative).parts)


def safe_name(text: str) -> str:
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
        lines = ["<table>", "<tr>" + "".join(f"<th>{escape(c)}</th>" for c in head) + "</tr>"]
        for r in body:
            lines.append("<tr>" + "".join(
                f'<td class="num">{escape(c)}</td>' if re.fullmatch(r"[-+]?[\d.]+( ± [\d.]+| \(.*\)| / \d+| of \d+)?", c)
                else f"<td>{escape(c)}</td>" for c in r) + "</tr>")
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
            out.append(f"<h4>{escape(line.lstrip('#').strip())}</h4>")
        else:
            out.append(f'<p class="note">{escape(line)}</p>')
    flush()
    return "\n".join(out)


def config_table(folder: ResultsFolder) -> str:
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
    return ('<table class="config">\n' + "\n".join(f"<tr><th>{escape(k)}</th><td>{escape(v)}</td></tr>" for k, v in rows)
            + "\n</table>")


def summary_tables(folder: ResultsFolder) -> str:
    """The summary and paired tables, with the text of the folder's summary.md."""
    from nbp.eval.report import markdown_table, paired_markdown

    s = folder.summary
    text = markdown_table(s["policies"], s["epsilon"], s["step_budget"])
    if s["paired"]:
        text += "\n" + paired_markdown(s["paired"])
    return markdown_to_html(text)


def scene_table(folder: ResultsFolder, scene: str) -> str:
    from nbp.eval.report import markdown_table, summarize

    rows = folder.summary["per_scene"].get(scene)
    if not isinstance(rows, list) or not rows:
        rows = summarize([r for r in folder.episodes if r["scene"] == scene], folder.policies)
    return markdown_to_html(markdown_table(rows, folder.summary["epsilon"], folder.summary["step_budget"]),
                            tables_only=True)

