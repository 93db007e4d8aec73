"""``nbp figure greedy-trap``: episodes of two policies from the same start side by side (the paper's
Figure 4), run on a tiny scene or replayed from a results folder, and the rules of ``--pick``."""

import pytest

from nbp.cli import main
from nbp.eval.figure import Candidate, candidates, flat_step, match_scene, rank_starts
from nbp.errors import NbpError

TINY = ["--sim-preset", "tiny", "--steps", "4", "--no-progress"]
PNG = b"\x89PNG\r\n\x1a\n"


def _panels(path) -> list[str]:
    """The panel titles of a figure written as SVG (matplotlib writes each text as a comment too)."""
    import re

    return re.findall(r"<!-- ([\w-]+): coverage [01]\.\d{3} \(AUC [01]\.\d{3}\) -->", path.read_text())


def test_runs_two_policies_into_a_two_panel_png(small_scene_dir, tmp_path, capsys):
    out = tmp_path / "fig.png"
    args = ["figure", "greedy-trap", "--scene", str(small_scene_dir), "--policies", "nbv-ig,random"] + TINY
    assert main(args + ["--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "nbv-ig on small: final coverage" in printed and "random on small: final coverage" in printed
    assert out.read_bytes().startswith(PNG) and out.stat().st_size > 10_000
    from matplotlib.image import imread

    h, w = imread(out).shape[:2]
    assert w > 1.6 * h  # two map panels side by side (the small scene is 12 m x 9 m)
    svg = tmp_path / "fig.svg"  # the suffix chooses the type; an SVG shows its panels
    assert main(args + ["--out", str(svg)]) == 0
    assert _panels(svg) == ["nbv-ig", "random"]  # in the order of --policies, each with its final coverage


def test_replays_a_results_folder_and_picks_by_a_stated_rule(small_scene_dir, tmp_path, capsys):
    res = tmp_path / "res"
    assert main(["evaluate", "--scenes", str(small_scene_dir.parent), "--policies", "random,fbe", "--starts", "2",
                 "--out", str(res), "--workers", "1"] + TINY) == 0
    capsys.readouterr()
    out = tmp_path / "picked.png"
    assert main(["figure", "greedy-trap", "--results", str(res), "--policies", "random,fbe", "--pick", "gap",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "--pick gap: the start with the largest final-coverage gap fbe - random" in printed
    assert "over 2 start(s)" in printed and out.read_bytes().startswith(PNG)
    # by hand: the scene's name, or its end, and a start
    assert main(["figure", "greedy-trap", "--results", str(res), "--policies", "random,fbe", "--scene", "mall",
                 "--start-index", "1", "--out", str(tmp_path / "hand.svg")]) == 0
    assert _panels(tmp_path / "hand.svg") == ["random", "fbe"]


@pytest.mark.parametrize("extra, message", [
    (["--scene", "/no/such/scene"], "no such file or folder"),
    (["--policies", "nbv-ig,teleport"], "unknown policy 'teleport'"),
    (["--policies", "nbv-ig"], "two or more side by side"),
    (["--out", "fig.jpg"], "ending in .png, .pdf, .svg"),
    (["--pick", "gap"], "--pick ranks the episodes of a results folder"),
])
def test_bad_input_is_one_line(small_scene_dir, tmp_path, capsys, extra, message):
    args = ["figure", "greedy-trap", "--scene", str(small_scene_dir), "--policies", "nbv-ig,random",
            "--out", str(tmp_path / "fig.png")] + TINY
    assert main(args + extra) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err and "Traceback" not in err
    assert not (tmp_path / "fig.png").exists()


def test_bad_results_folder_is_one_line(tmp_path, capsys):
    (tmp_path / "res").mkdir()
    for extra, message in ((["--results", str(tmp_path / "none"), "--pick", "gap"], "no such folder"),
                           (["--results", str(tmp_path / "res"), "--pick", "gap"], "config.json"),
                           (["--results", str(tmp_path / "res")], "needs --scene NAME"),
                           (["--results", str(tmp_path / "res"), "--pick", "gap", "--steps", "5"], "--steps")):
        assert main(["figure", "greedy-trap", "--out", str(tmp_path / "f.png")] + extra) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and message in err and "\n" not in err


def _episode(scene, policy, k, curve):
    return {"scene": scene, "policy": policy, "trajectory_index": k, "final_coverage": curve[-1],
            "auc": sum(curve) / len(curve), "coverage_curve": curve}


def test_pick_rules():
    # A = the greedy policy, B its opponent; scene s1 start 0: A flattens at step 1 and ends below B
    eps = [_episode("s1", "A", 0, [0.1, 0.5, 0.51, 0.51]), _episode("s1", "B", 0, [0.1, 0.3, 0.5, 0.6]),
           _episode("s2", "A", 0, [0.1, 0.2, 0.4, 0.6]), _episode("s2", "B", 0, [0.1, 0.3, 0.6, 0.8]),
           _episode("s3", "A", 0, [0.1, 0.9, 0.9, 0.9]), _episode("s3", "B", 0, [0.1, 0.2, 0.3, 0.4]),
           _episode("s4", "A", 0, [0.1, 0.2, 0.3, 0.4])]  # no B: not a candidate
    found = candidates(eps, ["A", "B"], budget=3)
    assert [(c.scene, c.start) for c in found] == [("s1", 0), ("s2", 0), ("s3", 0)]
    assert [c.scene for c in rank_starts(found, "gap")[0]] == ["s2", "s1", "s3"]
    ranked, note = rank_starts(found, "stall")  # s3 flattens earliest, but A ends above B there
    assert [c.scene for c in ranked] == ["s1", "s2"] and not note
    assert flat_step([0.1, 0.5, 0.51, 0.51], 3) == 1 and flat_step([0.1, 0.2], 3) == 1  # padded with its last value
    only_a_ahead = [c for c in found if c.scene == "s3"]
    assert rank_starts(only_a_ahead, "stall")[1].startswith("no start where the first policy ends below")
    with pytest.raises(NbpError, match="not a rule"):
        rank_starts(found, "best")
    assert isinstance(found[0], Candidate) and "s1 start 0: A 0.510, B 0.600; gap +0.090" in found[0].line()


def test_match_scene():
    scenes = ["test__simple_000070", "test__simple_000071", "train__simple_000070"]
    assert match_scene("test__simple_000071", scenes) == "test__simple_000071"
    assert match_scene("000071", scenes) == "test__simple_000071"
    with pytest.raises(NbpError, match="ambiguous"):
        match_scene("simple_000070", scenes)
    with pytest.raises(NbpError, match="no scene 'x'"):
        match_scene("x", scenes)


def test_help_explains_the_rules(capsys):
    with pytest.raises(SystemExit):
        main(["figure", "greedy-trap", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for words in ("the paper's Figure 4", "--results DIR", "gap: the start with the largest final-coverage gap B - A",
                  "stall: among the starts where A ends below B", "examples:"):
        assert words in text
