"""Policies of the user's own files in nbp explore / nbp evaluate (--policy-module)."""

import json

import pytest

from nbp.cli import main
from nbp.errors import NbpError
from nbp.policies.registry import USER_POLICIES, load_policy_module, make_policy

TINY = ["--preset", "tiny", "--steps", "6"]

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
            "--policy-module", str(policy_file), "--trajectories", "2", "--workers", "2", "--out", str(out)] + TINY
    assert main(args) == 0
    rows = [json.loads(p.read_text()) for p in out.glob("episodes/*/first-allowed__*.json")]
    assert len(rows) == 2 and all(r["policy"] == "first-allowed" and len(r["trajectory"]) == 7 for r in rows)
    assert "first-allowed" in (out / "summary.md").read_text()
    assert json.loads((out / "config.json").read_text())["policy_modules"] == [str(policy_file.resolve())]
    USER_POLICIES.clear()  # a new process: the folder's config names the file, nothing else does
    assert main(["evaluate", "--scenes", str(small_scene_dir.parent), "--policies", "random", "--trajectories", "2",
                 "--workers", "1", "--out", str(out)] + TINY) == 0
    assert "first-allowed" in (out / "summary.md").read_text()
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
    ("from nbp.policies.base import Policy\nclass F(Policy):\n    name = 'fbe'\n", "name of a built-in"),
    ("from nbp.policies.base import Policy\nclass F(Policy):\n    pass\n", "needs a class attribute `name`"),
    ("from nbp.policies.base import Policy\nclass F(Policy):\n    name = 'a/b'\n", "needs a class attribute `name`"),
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
