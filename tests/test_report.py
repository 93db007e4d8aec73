import json

import pytest

from nbp.eval.report import default_reference, paired_differences, write_reports


def _row(scene, k, policy, cov, auc, stats=None):
    return {"scene": scene, "trajectory_index": k, "policy": policy, "final_coverage": cov, "auc": auc,
            "seed": 0, "epsilon": 0.5, "steps": 10, "comp_ratio": None, "comp_distance_m": None,
            "blocked_moves": 0, "seconds": 1.0, "policy_stats": stats or {}}


def test_paired_differences_by_hand():
    rows = [_row("a", 0, "fbe", 0.5, 0.3), _row("a", 0, "nbp", 0.7, 0.4),
            _row("a", 1, "fbe", 0.6, 0.3), _row("a", 1, "nbp", 0.5, 0.3),
            _row("b", 0, "fbe", 0.4, 0.2), _row("b", 0, "nbp", 0.5, 0.1),
            _row("b", 1, "nbp", 0.9, 0.9)]  # no fbe episode from this start: not a pair
    (r,) = paired_differences(rows, ["fbe", "nbp"], "fbe")
    assert r["pairs"] == 3 and r["scenes"] == 2
    # differences +0.2, -0.1, +0.1: mean 0.0667, sample std 0.1528, se 0.0882
    assert r["final_coverage_diff_mean"] == pytest.approx(0.2 / 3)
    assert r["final_coverage_diff_se"] == pytest.approx(0.15275252 / 3 ** 0.5)
    assert r["auc_diff_mean"] == pytest.approx(0.0)
    assert (r["episodes_higher"], r["episodes_lower"]) == (2, 1)
    assert r["scenes_higher"] == 2  # a: mean +0.05, b: +0.1
    # over scenes (a's two starts are one sample): scene means +0.05 and +0.1; AUC +0.05 and -0.1
    assert r["final_coverage_diff_se_scenes"] == pytest.approx(0.05 / 2 ** 0.5 / 2 ** 0.5)
    assert r["auc_diff_se_scenes"] == pytest.approx(0.15 / 2 ** 0.5 / 2 ** 0.5)
    one_start = [x for x in rows if x["trajectory_index"] == 0]
    (r,) = paired_differences(one_start, ["fbe", "nbp"], "fbe")
    assert r["final_coverage_diff_se_scenes"] is None and r["final_coverage_diff_se"] is not None


def test_the_paired_table_gives_the_standard_error_over_scenes_when_a_scene_has_several_starts(tmp_path):
    rows = [_row(sc, k, pol, cov + (0.1 if pol == "nbp" else 0) + 0.05 * k, 0.2)
            for sc, cov in (("a", 0.4), ("b", 0.5), ("c", 0.45)) for k in (0, 1) for pol in ("fbe", "nbp")]
    rows[-1]["final_coverage"] += 0.1  # c, start 1: nbp +0.2
    md = write_reports(tmp_path, rows, ["fbe", "nbp"], 0.5, 10)
    assert "over the scenes, whose starts are not independent" in md
    # differences +0.1 x 5 and +0.2: se over pairs 0.0167; scene means 0.1, 0.1, 0.15: se 0.0167 as well
    assert "| nbp | 6 | +0.117 (0.017; 0.017) |" in md


def test_default_reference():
    assert default_reference(["random", "fbe", "nbp"]) == "fbe"
    assert default_reference(["random", "nbp"]) == "random"
    assert default_reference(["nbp"]) is None


def test_reports_hold_the_paired_table_and_policy_counters(tmp_path):
    rows = [_row("a", 0, "random", 0.2, 0.1), _row("a", 0, "fbe", 0.5, 0.3),
            _row("a", 0, "nbp", 0.6, 0.35, {"decisions": 4}), _row("b", 0, "random", 0.3, 0.2),
            _row("b", 0, "fbe", 0.4, 0.2), _row("b", 0, "nbp", 0.35, 0.25, {"decisions": 6})]
    md = write_reports(tmp_path, rows, ["random", "fbe", "nbp"], 0.5, 10)
    assert "Paired against fbe" in md and "| nbp | 2 | +0.025 (0.075) |" in md and "| random | 2 |" in md
    assert "over the scenes" not in md  # one start a scene: the pairs are the scenes
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [p["policy"] for p in summary["paired"]] == ["random", "nbp"]
    assert summary["policies"][2]["policy_stats_mean"] == {"decisions": 5.0}
    assert (tmp_path / "paired.csv").read_text().startswith("policy,reference,pairs")
    assert "policy_stats" not in (tmp_path / "summary.csv").read_text()
    single = write_reports(tmp_path / "one", rows[:1], ["random"], 0.5, 10)
    assert "Paired" not in single and not (tmp_path / "one" / "paired.csv").exists()


def test_oracle_policies_are_marked_in_every_table(tmp_path):
    from nbp.policies.registry import is_oracle

    assert is_oracle("nbp-oracle-obstacles") and not is_oracle("nbp") and not is_oracle("fbe")
    rows = [_row("a", 0, "fbe", 0.5, 0.3), _row("a", 0, "nbp-oracle-obstacles", 0.7, 0.4),
            _row("a", 0, "nbp", 0.6, 0.35)]
    md = write_reports(tmp_path, rows, ["fbe", "nbp-oracle-obstacles", "nbp"], 0.5, 10,
                       oracles=["nbp-oracle-obstacles"])
    assert md.count("| nbp-oracle-obstacles (oracle) |") == 2 and "| nbp |" in md
    assert "(oracle): the policy is given the scene's ground truth" in md
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [p["oracle"] for p in summary["policies"]] == [False, True, False]
    assert "oracle" in (tmp_path / "summary.csv").read_text().splitlines()[0].split(",")
    assert "(oracle)" not in write_reports(tmp_path / "plain", rows, ["fbe", "nbp"], 0.5, 10)


def test_topdown_heading_arrows_follow_the_downward_z_axis(small_scene, tmp_path, monkeypatch):
    import matplotlib.pyplot as plt
    from matplotlib.quiver import Quiver

    from nbp.viz.topdown import episode_picture

    figures = []
    monkeypatch.setattr(plt, "close", figures.append)  # keep the figure to look at it
    start = small_scene.start_poses(1, 0)[0]
    episode_picture(small_scene, [[start.x, start.z, 2]], None, tmp_path / "t.png")  # heading 2 = +Z
    ax = figures[0].axes[0]
    (arrows,) = [c for c in ax.collections if isinstance(c, Quiver)]
    assert ax.yaxis_inverted()  # z runs downwards in every top-down picture
    # on screen the arrow must point down, as +Z does; "uv" angles would draw it upwards
    x0, y0 = ax.transData.transform((start.x, start.z))
    x1, y1 = ax.transData.transform((start.x + arrows.U[0], start.z + arrows.V[0]))
    assert arrows.angles == "xy" and y1 < y0 and abs(x1 - x0) < 1e-6
