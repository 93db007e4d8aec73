"""Benchmark tables (Markdown, CSV, JSON) in the paper's form: ``mean +- std`` per policy."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from nbp.io import atomic_write_text, write_json

ROW_FIELDS = ["scene", "policy", "trajectory_index", "seed", "epsilon", "steps", "final_coverage", "auc",
              "comp_ratio", "comp_distance_m", "blocked_moves", "seconds"]


def summarize(results: list[dict], policies: list[str]) -> list[dict]:
    """One row per policy (in the given order): episode count, mean and std of the metrics."""
    rows = []
    for pol in policies:
        rs = [r for r in results if r["policy"] == pol]
        if not rs:
            continue
        row = {"policy": pol, "episodes": len(rs), "scenes": len({r["scene"] for r in rs})}
        for key in ("final_coverage", "auc", "comp_ratio", "comp_distance_m"):
            vals = np.array([r[key] for r in rs if r.get(key) is not None], dtype=np.float64)
            vals = vals[np.isfinite(vals)]
            row[f"{key}_mean"] = float(vals.mean()) if len(vals) else None
            row[f"{key}_std"] = float(vals.std()) if len(vals) else None
        rows.append(row)
    return rows


def markdown_table(summary: list[dict], epsilon: float, budget: int, title: str | None = None) -> str:
    def pm(row, key, scale=1.0, digits=3):
        m, s = row.get(f"{key}_mean"), row.get(f"{key}_std")
        if m is None:
            return "-"
        return f"{m * scale:.{digits}f} ± {s * scale:.{digits}f}"

    lines = []
    if title:
        lines += [f"### {title}", ""]
    lines += [f"Coverage threshold epsilon = {epsilon:g} m; step budget {budget}; Comp. = share of ground-truth "
              "points within 5 cm / mean distance to the reconstruction.", ""]
    lines += ["| Policy | Episodes | Final Cov. | AUC | Comp. (%) | Comp. (cm) |", "|---|---|---|---|---|---|"]
    for r in summary:
        lines.append(f"| {r['policy']} | {r['episodes']} | {pm(r, 'final_coverage')} | {pm(r, 'auc')} | "
                     f"{pm(r, 'comp_ratio', 100, 2)} | {pm(r, 'comp_distance_m', 100, 2)} |")
    return "\n".join(lines) + "\n"


def write_reports(out: Path, results: list[dict], policies: list[str], epsilon: float, budget: int) -> str:
    """Write episodes.{csv,json} and summary.{md,csv,json}; return the Markdown table."""
    results = sorted(results, key=lambda r: (r["scene"], r["trajectory_index"], policies.index(r["policy"])
                                             if r["policy"] in policies else 99))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=ROW_FIELDS, extrasaction="ignore")
    w.writeheader()
    for r in results:
        w.writerow(r)
    atomic_write_text(out / "episodes.csv", buf.getvalue())
    atomic_write_text(out / "episodes.json", json.dumps([{k: r.get(k) for k in ROW_FIELDS} for r in results]))
    summary = summarize(results, policies)
    per_scene = {}
    for scene in sorted({r["scene"] for r in results}):
        per_scene[scene] = summarize([r for r in results if r["scene"] == scene], policies)
    write_json(out / "summary.json", {"epsilon": epsilon, "step_budget": budget, "policies": summary,
                                      "per_scene": per_scene})
    buf = io.StringIO()
    if summary:
        w = csv.DictWriter(buf, fieldnames=list(summary[0]))
        w.writeheader()
        w.writerows(summary)
    atomic_write_text(out / "summary.csv", buf.getvalue())
    table = markdown_table(summary, epsilon, budget)
    atomic_write_text(out / "summary.md", table)
    return table
