"""Benchmark tables (Markdown, CSV, JSON): ``mean +- std`` per policy in the paper's form, and paired
differences to a reference policy over the episodes both ran from the same scene and start pose."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from nbp.io import atomic_write_text, write_json

ROW_FIELDS = ["scene", "policy", "trajectory_index", "seed", "epsilon", "steps", "final_coverage", "auc",
              "comp_ratio", "comp_distance_m", "blocked_moves", "seconds"]


def summarize(results: list[dict], policies: list[str], oracles=()) -> list[dict]:
    """One row per policy (in the given order): episode count, mean and sample standard deviation
    (``ddof=1``; ``None`` for a single episode) of the metrics;
    ``oracle`` says whether the policy is among ``oracles`` (given the scene's ground truth)."""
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
            row[f"{key}_std"] = float(vals.std(ddof=1)) if len(vals) > 1 else None  # sample std; none of one
        row["oracle"] = pol in oracles
        counters = sorted({k for r in rs for k in (r.get("policy_stats") or {})})
        if counters:  # the policy's own per-episode counters (e.g. NBP's decisions), as means
            row["policy_stats_mean"] = {k: float(np.mean([(r.get("policy_stats") or {}).get(k, 0) for r in rs]))
                                        for k in counters}
        rows.append(row)
    return rows


def default_reference(policies: list[str]) -> str | None:
    """The policy the others are paired against: FBE when it was evaluated (the baseline to beat),
    else the first one; ``None`` for a single policy."""
    if len(policies) < 2:
        return None
    return "fbe" if "fbe" in policies else policies[0]


def paired_differences(results: list[dict], policies: list[str], reference: str, oracles=()) -> list[dict]:
    """One row per policy other than ``reference``: over the (scene, start pose) pairs both ran, the mean
    difference ``policy - reference`` of final coverage and AUC with its standard error (sample std /
    sqrt(pairs); ``None`` for one pair), the episodes where the policy's final coverage is higher / lower, and
    the scenes where its mean over the scene's starts is higher; ``oracle`` as in :func:`summarize`.

    With several starts on a scene the pairs of one scene are not independent (its layout helps or hurts
    both starts alike), so ``*_diff_se_scenes`` is the standard error over scenes: the sample std of the
    per-scene mean differences / sqrt(scenes) (``None`` when no scene has two pairs, or one scene only)."""
    def by_pair(pol):
        return {(r["scene"], r["trajectory_index"]): r for r in results if r["policy"] == pol}

    ref = by_pair(reference)
    rows = []
    for pol in policies:
        if pol == reference:
            continue
        mine = by_pair(pol)
        keys = sorted(set(mine) & set(ref))
        if not keys:
            continue
        scene_of = np.array([k[0] for k in keys])
        scenes = sorted(set(scene_of))
        clustered = 1 < len(scenes) < len(keys)
        row = {"policy": pol, "reference": reference, "pairs": len(keys), "scenes": len(scenes)}
        scene_means = {}
        for key in ("final_coverage", "auc"):
            d = np.array([mine[k][key] - ref[k][key] for k in keys], dtype=np.float64)
            means = scene_means[key] = np.array([d[scene_of == s].mean() for s in scenes])
            row[f"{key}_diff_mean"] = float(d.mean())
            row[f"{key}_diff_se"] = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else None
            row[f"{key}_diff_se_scenes"] = float(means.std(ddof=1) / np.sqrt(len(means))) if clustered else None
            if key == "final_coverage":
                row["episodes_higher"], row["episodes_lower"] = int((d > 0).sum()), int((d < 0).sum())
        row["scenes_higher"] = int((scene_means["final_coverage"] > 0).sum())
        row["oracle"] = pol in oracles
        rows.append(row)
    return rows


def paired_markdown(paired: list[dict]) -> str:
    if not paired:
        return ""
    ref = paired[0]["reference"]
    by_scene = any(r.get("final_coverage_diff_se_scenes") is not None for r in paired)
    lines = [f"Paired against {ref} (same scene and start pose): mean difference (standard error over the pairs"
             + ("; over the scenes, whose starts are not independent" if by_scene else "")
             + f"); episodes and scenes where the policy's final coverage is higher than {ref}'s.", "",
             "| Policy | Pairs | Final Cov. - ref | AUC - ref | Episodes higher / lower | Scenes higher |",
             "|---|---|---|---|---|---|"]
    for r in paired:
        lines.append(f"| {_label(r)} | {r['pairs']} | {r['final_coverage_diff_mean']:+.3f} "
                     f"({se_text(r['final_coverage_diff_se'], r['final_coverage_diff_se_scenes']) or 'n/a'}) | "
                     f"{r['auc_diff_mean']:+.3f} ({se_text(r['auc_diff_se'], r['auc_diff_se_scenes']) or 'n/a'}) | "
                     f"{r['episodes_higher']} / {r['episodes_lower']} | {r['scenes_higher']} of {r['scenes']} |")
    return "\n".join(lines) + "\n"


def se_text(se: float | None, se_scenes: float | None = None) -> str:
    """A paired difference's standard errors as the tables print them: ``"0.007"``, ``"0.007; 0.009"``
    with the one over scenes (:func:`paired_differences`), ``""`` without any."""
    return "; ".join(f"{v:.3f}" for v in (se, se_scenes) if v is not None)


def _label(row: dict) -> str:
    return f"{row['policy']} (oracle)" if row.get("oracle") else row["policy"]


def _oracle_note(rows: list[dict]) -> str:
    if not any(r.get("oracle") for r in rows):
        return "\n"
    return ("\n\n(oracle): the policy is given the scene's ground truth (e.g. its free space), which no agent "
            "exploring an unseen scene has: a diagnostic bound, not an entry to compare with the others.\n")


def markdown_table(summary: list[dict], epsilon: float, budget: int, title: str | None = None) -> str:
    def pm(row, key, scale=1.0, digits=3):
        m, s = row.get(f"{key}_mean"), row.get(f"{key}_std")
        if m is None:
            return "-"
        if s is None:  # one episode: no spread to give
            return f"{m * scale:.{digits}f}"
        return f"{m * scale:.{digits}f} ± {s * scale:.{digits}f}"

    completeness = any(r.get("comp_ratio_mean") is not None for r in summary)
    lines = []
    if title:
        lines += [f"### {title}", ""]
    heading = f"Coverage threshold epsilon = {epsilon:g} m; step budget {budget}; mean ± sample std over episodes"
    if completeness:
        heading += "; Comp. = share of ground-truth points within 5 cm / mean distance to the reconstruction"
    lines += [heading + ".", ""]
    if completeness:
        lines += ["| Policy | Episodes | Final Cov. | AUC | Comp. (%) | Comp. (cm) |", "|---|---|---|---|---|---|"]
    else:
        lines += ["| Policy | Episodes | Final Cov. | AUC |", "|---|---|---|---|"]
    for r in summary:
        row = f"| {_label(r)} | {r['episodes']} | {pm(r, 'final_coverage')} | {pm(r, 'auc')} |"
        if completeness:
            row += f" {pm(r, 'comp_ratio', 100, 2)} | {pm(r, 'comp_distance_m', 100, 2)} |"
        lines.append(row)
    return "\n".join(lines) + _oracle_note(summary)


def _csv_text(rows: list[dict], fields: list[str]) -> str:
    """``rows`` as CSV with a header of ``fields`` (other keys left out)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def write_reports(out: Path, results: list[dict], policies: list[str], epsilon: float, budget: int,
                  reference: str | None = None, oracles=()) -> str:
    """Write episodes.{csv,json}, summary.{md,csv,json} and (two policies or more) paired.csv; return the
    Markdown tables. ``reference``: the policy the others are paired against (default:
    :func:`default_reference`). ``oracles``: the policies given the scene's ground truth, marked
    in every table."""
    results = sorted(results, key=lambda r: (r["scene"], r["trajectory_index"], policies.index(r["policy"])
                                             if r["policy"] in policies else 99))
    atomic_write_text(out / "episodes.csv", _csv_text(results, ROW_FIELDS))
    atomic_write_text(out / "episodes.json", json.dumps([{k: r.get(k) for k in ROW_FIELDS} for r in results]))
    summary = summarize(results, policies, oracles)
    per_scene = {}
    for scene in sorted({r["scene"] for r in results}):
        per_scene[scene] = summarize([r for r in results if r["scene"] == scene], policies, oracles)
    reference = reference or default_reference(policies)
    paired = paired_differences(results, policies, reference, oracles) if reference else []
    write_json(out / "summary.json", {"epsilon": epsilon, "step_budget": budget, "policies": summary,
                                      "paired": paired, "per_scene": per_scene})
    if paired:
        atomic_write_text(out / "paired.csv", _csv_text(paired, list(paired[0])))
    else:  # an earlier run's table would no longer match summary.json
        (out / "paired.csv").unlink(missing_ok=True)
    # the flat columns; the policies' own counters are in summary.json
    atomic_write_text(out / "summary.csv", _csv_text(summary, [k for k in summary[0] if k != "policy_stats_mean"])
                      if summary else "")
    table = markdown_table(summary, epsilon, budget)
    if paired:
        table += "\n" + paired_markdown(paired)
    atomic_write_text(out / "summary.md", table)
    return table


def write_coverage_plot(out: Path, results: list[dict], policies: list[str], budget: int, title: str) -> None:
    """``out/coverage.png`` (and ``.pdf``): each policy's mean coverage over the ``budget`` steps."""
    from nbp.eval.metrics import padded_curve
    from nbp.viz.topdown import coverage_plot

    curves = {p: [padded_curve(r["coverage_curve"], budget) for r in results if r["policy"] == p] for p in policies}
    coverage_plot({k: v for k, v in curves.items() if v}, out / "coverage.png", title=title)
