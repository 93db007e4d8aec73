"""Policies of the user's own files in nbp explore / nbp evaluate (--policy-module)."""

import json

import pytest

from nbp.cli import main
from nbp.errors import NbpError
from nbp.policies.registry import USER_POLICIES, load_policy_module, make_policy

TINY = ["--sim-preset", "tiny", "--steps", "6"]

POLICY = '''
import numpy as np
from nbp.policies.base import Policy


class FirstAllowed(Policy):
    """Always the first allowed move, turning one heading a step."""
    name = "first-allowed"

    def act(self, obs, info):
        moves = np.flatnonzero(info["allowed_moves"][1:]) + 1
        n = self.context.config.agent.n_headings
        return (int(moves[0]) if len(moves) else 0), (obs["pose"].heading + 1) % n
'''


@pytest.fixture()
def policy_file(tmp_path):
    path = tmp_path / "my_policy.py"
    path.write_text(POLICY)
    yield path
    USER_POLICIES.clear()


def test_a_policy_file_is_benchmarked_like_a_built_in_one(small_scene_dir, policy_file, tmp_path, capsys):
    """Two worker processes (spawned: they load the file themselves), results beside FBE's, the
    file remembered by the results folder for its resumption, an edit of the file noticed."""
    out = tmp_path / "res"
    args = ["evaluate", "--scenes", str(small_scene_dir.parent), "--policies", "fbe,first-allowed",
            "--policy-module", str(policy_file), "--starts", "2", "--workers", "2", "--out", str(out)] + TINY
    assert main(args) == 0
    rows = [json.loads(p.read_text()) for p in out.glob("episodes/*/first-allowed__*.json")]
    assert len(rows) == 2 and all(r["policy"] == "first-allowed" and len(r["trajectory"]) == 7 for r in rows)
    assert "first-allowed" in (out / "summary.md").read_text()
    assert json.loads((out / "config.json").read_text())["policy_modules"] == {
        "first-allowed": str(policy_file.resolve())}
    USER_POLICIES.clear()  # a new process: the folder's config names the file, nothing else does
    assert main(["evaluate", "--scenes", str(small_scene_dir.parent), "--policies", "random", "--starts", "2",
                 "--workers", "1", "--out", str(out)] + TINY) == 0
    assert "first-allowed" in (out / "summary.md").read_text()
    USER_POLICIES.clear()  # the folder's own policy named again, without its file: found from the folder
    assert main(["evaluate", "--scenes", str(small_scene_dir.parent), "--policies", "first-allowed",
                 "--starts", "2", "--workers", "1", "--out", str(out)] + TINY) == 0
    capsys.readouterr()
    policy_file.write_text(POLICY.replace("+ 1) % n", "+ 2) % n"))
    assert main(args) == 2
    assert "another version of the policy's file" in capsys.readouterr().err


def test_explore_runs_a_policy_file(small_scene_dir, policy_file, tmp_path):
    out = tmp_path / "run"
    assert main(["explore", "--scene", str(small_scene_dir), "--policy-module", str(policy_file),
                 "--policy", "first-allowed", "--out", str(out)] + TINY) == 0
    assert json.loads((out / "trajectory.json").read_text())["policy"] == "first-allowed"


@pytest.mark.parametrize("source, message", [
    ("def broken(:\n", "could not be imported: SyntaxError"),
    ("raise RuntimeError('no GPU')\n", "could not be imported: RuntimeError: no GPU"),
    ("x = 1\n", "defines no subclass"),
    ("from nbp.policies.base import Policy\nclass F(Policy):\n    name = 'fbe'\n", "are taken; rename it"),
    ("from nbp.policies.base import Policy\nclass F(Policy):\n    name = 'nbp-mine'\n", "are taken; rename it"),
    ("from nbp.policies.base import Policy\nclass F(Policy):\n    pass\n", "with a `name` of its own"),
    ("from nbp.policies.base import Policy\nclass F(Policy):\n    name = 'a/b'\n", "needs a `name`"),
    ("from nbp.policies.base import Policy\nclass A(Policy):\n    name = 'x'\nclass B(A):\n    name = 'x'\n",
     "two policy classes 'x'"),
])
def test_bad_policy_files_are_one_line_errors(tmp_path, source, message):
    path = tmp_path / "p.py"
    path.write_text(source)
    with pytest.raises(NbpError, match=message):
        load_policy_module(str(path))
    with pytest.raises(NbpError, match="no such file"):
        load_policy_module(str(tmp_path / "missing.py"))
    with pytest.raises(NbpError, match="No module named"):
        load_policy_module("no_such_module_here")
    with pytest.raises(NbpError, match="--policy-module"):
        make_policy("first-allowed")
    USER_POLICIES.clear()


def test_what_a_policy_file_defines_and_imports(tmp_path, monkeypatch):
    """A helper base class without a name of its own is skipped and its subclasses registered; the
    file imports a neighbour from any working directory; another file may not take a name."""
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "helpers.py").write_text("TURN = 3\n")
    (tmp_path / "pkg" / "pols.py").write_text(
        "from helpers import TURN\nfrom nbp.policies.base import Policy\nfrom nbp.policies.fbe import FrontierPolicy\n"
        "class Base(Policy):\n    def act(self, obs, info):\n        return 0, TURN\n"
        "class Alpha(Base):\n    name = 'alpha'\nclass Beta(Base):\n    name = 'beta'\n")
    (tmp_path / "other.py").write_text("from nbp.policies.base import Policy\nclass A(Policy):\n    name = 'alpha'\n")
    monkeypatch.chdir(tmp_path.parent)
    assert sorted(load_policy_module(str(tmp_path / "pkg" / "pols.py"))) == ["alpha", "beta"]
    assert make_policy("alpha").act({}, {}) == (0, 3)
    assert "fbe" not in USER_POLICIES  # imported, not defined there
    with pytest.raises(NbpError, match="defined by both"):
        load_policy_module(str(tmp_path / "other.py"))
    assert load_policy_module(str(tmp_path / "pkg" / "pols.py"))  # the same file again (a worker) is fine
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(NbpError, match="not a Python source file"):
        load_policy_module(str(tmp_path / "notes.txt"))
    with pytest.raises(NbpError, match="is a folder"):
        load_policy_module(str(tmp_path / "pkg"))
    USER_POLICIES.clear()


def test_a_policy_bug_fails_its_episodes_only_and_says_where(small_scene_dir, tmp_path, capsys):
    path = tmp_path / "bad.py"
    path.write_text("from nbp.policies.base import Policy\n"
                    "class OutOfRange(Policy):\n    name = 'oor'\n    def act(self, obs, info):\n        return 7, 0\n"
                    "class Crash(Policy):\n    name = 'crash'\n    def act(self, obs, info):\n        return {}['x']\n")
    out = tmp_path / "res"
    args = ["evaluate", "--scenes", str(small_scene_dir.parent), "--policy-module", str(path), "--policies",
            "fbe,oor,crash", "--starts", "1", "--workers", "1", "--out", str(out)] + TINY
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "2 episode(s) failed" in err and "returned (7, 0) at step 0" in err
    assert any((out / "episodes").rglob("fbe__0.json"))  # the other policies' episodes ran and are kept
    args[args.index("fbe,oor,crash")] = "crash"
    args[args.index(str(out))] = str(tmp_path / "res2")
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "KeyError: 'x' at bad.py:9" in err and "--start-index 0" in err
    USER_POLICIES.clear()


def test_a_moved_policy_file_is_named_with_the_folder(small_scene_dir, policy_file, tmp_path, capsys):
    out = tmp_path / "res"
    base = ["evaluate", "--scenes", str(small_scene_dir.parent), "--starts", "1", "--workers", "1",
            "--out", str(out)] + TINY
    assert main(base + ["--policies", "first-allowed", "--policy-module", str(policy_file)]) == 0
    moved = tmp_path / "elsewhere.py"
    policy_file.rename(moved)
    USER_POLICIES.clear()
    capsys.readouterr()
    assert main(base + ["--policies", "fbe"]) == 2
    assert "came from there (its config.json)" in capsys.readouterr().err
    assert main(base + ["--policies", "fbe", "--policy-module", str(moved)]) == 0  # same content: accepted
    assert json.loads((out / "config.json").read_text())["policy_modules"] == {"first-allowed": str(moved)}
