"""The diagnostic bench scripts that drive NBP episodes still run (they hook NBPPolicy's decisions)."""

import json
import subprocess
import sys
from pathlib import Path

from test_train import _write_scene

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _run(script, *args):
    return subprocess.run([sys.executable, str(BENCH / script), *args], capture_output=True, text=True, timeout=300)


def test_planning_graph_and_obstacle_unseen_run_on_a_tiny_scene(tmp_path):
    _write_scene(tmp_path / "scenes" / "test" / "small", mirror=False)
    out = tmp_path / "graph.json"
    r = _run("planning_graph.py", "--scenes", str(tmp_path / "scenes"), "--steps", "4", "--json", str(out))
    assert r.returncode == 0, r.stderr
    records = json.loads(out.read_text())["records"]
    assert records and all(rec["both"] <= min(rec["true"], rec["planning"]) for rec in records)
    assert "goals truly reachable" in r.stdout
    r = _run("obstacle_unseen.py", "--scenes", str(tmp_path / "scenes"), "--steps", "4", "--checkpoints",
             str(BENCH.parent / "src" / "nbp" / "checkpoints" / "nbp_cpu_simple.pt"))
    assert r.returncode == 0, r.stderr
    assert "| checkpoint | cells |" in r.stdout
    r = _run("planning_graph.py", "--scenes", str(tmp_path / "scenes"), "--steps", "0")
    assert r.returncode == 2 and "--steps must be >= 1" in r.stderr
