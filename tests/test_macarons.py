"""The macarons policy (docs/baselines.md): self-supervised value labels counted on the agent's own
reconstruction, the neighbour goal rule, its checkpoint family, training with self labels."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from nbp.config import sim_preset
from nbp.errors import NbpError, NbpWarning
from nbp.mapping.projection import window_index
from nbp.model import NbpNet, preset, save_checkpoint
from nbp.model import checkpoint as ckpt_module
from nbp.model.config import TrainConfig, replace
from nbp.model.planning import map_graph, plan_greedy, window_lattice
from nbp.scenes.builtin import rooms_mesh
from nbp.sim.env import ExplorationEnv
from nbp.train.collect import path_labels
from test_train import _write_scene, assert_same_training, kill_in_iteration_2_training  # the training tests' scenes and resume check


# -- labels ---------------------------------------------------------------------------------------
def test_self_labels_are_the_new_voxel_counts_of_the_agents_reconstruction(small_scene, tiny_sim):
    env = ExplorationEnv(small_scene, tiny_sim)
    step = tiny_sim.agent.move_step
    start = small_scene.start_poses(1, 0, tiny_sim.agent.n_headings, step)[0]
    obs, info = env.reset(start=start)
    counts, sizes = [info["new_voxels"]], [len(env.reconstruction)]
    assert isinstance(info["new_voxels"], int) and info["new_voxels"] == len(env.reconstruction) > 0
    pos, head = [env.pose.xz], [env.pose.heading]
    # A hand-made path: the first allowed move three times, turning a little each step.
    for k in range(3):
        move = int(np.flatnonzero(info["allowed_moves"][1:])[0]) + 1
        obs, _, _, _, info = env.step((move, (start.heading + k + 1) % tiny_sim.agent.n_headings))
        counts.append(info["new_voxels"])
        sizes.append(len(env.reconstruction))
        pos.append(env.pose.xz)
        head.append(env.pose.heading)
    assert counts[1:] == np.diff(sizes).tolist()  # the voxels the step's frames opened, nothing else
    mcfg, scale, norm = preset("tiny")[0], preset("tiny")[0].value_scale, 1234.0
    pos, head = np.array(pos), np.array(head)
    labels = path_labels(np.array(counts), [[0, 1, 2, 3]], pos, head, norm, mcfg)
    for i in range(4):  # brute force: every later pose of the path, the voxels opened on the way there
        expect = {}
        for j in range(i + 1, 4):
            idx = window_index(pos[j], pos[i], mcfg.extent, mcfg.value_size)
            if (idx >= 0).all() and (idx < mcfg.value_size).all():
                flat = (head[j] * mcfg.value_size + idx[0]) * mcfg.value_size + idx[1]
                expect[int(flat)] = sum(counts[i + 1:j + 1]) / norm * scale
        flat, val = labels[i]
        got = {int(f): float(v) for f, v in zip(flat, val)}
        assert got.keys() == expect.keys() and all(got[f] == pytest.approx(expect[f], rel=1e-6) for f in got)
    assert len(labels[0][0]) == 3 and labels[0][1][-1] == pytest.approx(sum(counts[1:]) / norm * scale)


def test_self_labels_are_a_train_setting_and_the_macarons_preset_uses_them():
    from nbp.policies.registry import learned_policy_names

    mcfg, tcfg = preset("macarons")
    cpu_m, cpu_t = preset("cpu")
    assert tcfg.value_labels == "self" and tcfg.heading_contrast == 0 and tcfg.select_policy == "macarons"
    assert tcfg.collect_moves == 1 and cpu_t.collect_moves is None  # on-policy collection, the rule's neighbours
    assert (mcfg.channels, mcfg.input_size, mcfg.value_size, mcfg.obstacle_size, mcfg.norm) == \
        (cpu_m.channels, cpu_m.input_size, cpu_m.value_size, cpu_m.obstacle_size, cpu_m.norm)
    assert mcfg.preset == "macarons" and tcfg.sim_overrides == cpu_t.sim_overrides
    assert "macarons" in learned_policy_names() and not any("oracle" in n for n in learned_policy_names())
    assert TrainConfig.from_dict(tcfg.to_dict()) == tcfg
    for bad in ({"value_labels": "selfie"}, {"self_label_voxels": 0}, {"self_label_voxels": float("inf")}):
        with pytest.raises(NbpError):
            replace(TrainConfig(), **bad)


# -- the neighbour goal ---------------------------------------------------------------------------
def _put(value, point, v, extent, heading=2):
    ij = window_index(np.asarray(point, dtype=float), np.zeros(2), extent, value.shape[1])
    value[heading, ij[0], ij[1]] = v


def test_neighbour_goal_stays_within_its_moves_on_the_planning_graph():
    extent, step = 20.0, 1.5
    lat = window_lattice(np.zeros(2), step, extent)
    clear = np.ones((40, 40), dtype=bool)
    clear[19:21, 21] = False  # a wall between (0, 0) and (1.5, 0): that neighbour is 3 moves away round it
    graph = map_graph(lat, clear, extent)
    value = np.zeros((8, 20, 20), dtype=np.float32)  # one lattice point per 1 m cell
    far, behind, two, one = (-7.5, 0.0), (1.5, 0.0), (0.0, -3.0), (-1.5, 0.0)
    for p, v in ((far, 10.0), (behind, 9.0), (two, 5.0), (one, 2.0)):
        _put(value, p, v, extent)
    assert np.allclose(plan_greedy(lat, graph, value, extent).positions[-1], far)  # the paper's rule
    for moves, goal in ((1, one), (2, two), (3, behind), (5, far)):
        plan = plan_greedy(lat, graph, value, extent, max_moves=moves)
        assert np.allclose(plan.positions[-1], goal), moves
        assert len(plan.positions) - 1 <= moves and plan.headings[-1] == 2 and plan.reachable > 4
    plan = plan_greedy(lat, graph, value, extent, max_moves=3)
    assert len(plan.positions) == 4  # the shortest way round the wall
    # Excluded (visited) neighbours: the others within reach first; all excluded: still a neighbour.
    near = np.linalg.norm(lat.xz - lat.xz[lat.node_of(np.array(one))], axis=1) < 1e-6
    plan = plan_greedy(lat, graph, value, extent, exclude=near, max_moves=1)
    assert np.linalg.norm(plan.positions[-1]) == pytest.approx(step) and not np.allclose(plan.positions[-1], one)
    plan = plan_greedy(lat, graph, value, extent, exclude=np.ones(len(lat.xz), dtype=bool), max_moves=1)
    assert np.allclose(plan.positions[-1], one)
    # Nothing reachable: turn on the spot to the best heading here.
    _put(value, (0.0, 0.0), 1.0, extent, heading=5)
    plan = plan_greedy(lat, map_graph(lat, np.zeros((40, 40), dtype=bool), extent), value, extent, 3, max_moves=1)
    assert plan.reachable == 0 and np.allclose(plan.positions, 0.0) and plan.headings.tolist() == [3, 5]
    with pytest.raises(ValueError):
        plan_greedy(lat, graph, value, extent, max_moves=0)


def test_collection_draws_among_the_neighbours_with_collect_moves():
    from nbp.model.planning import plan_boltzmann

    extent, step = 20.0, 1.5
    lat = window_lattice(np.zeros(2), step, extent)
    graph = map_graph(lat, np.ones((40, 40), dtype=bool), extent)
    value = np.zeros((8, 20, 20), dtype=np.float32)
    _put(value, (-7.5, 0.0), 50.0, extent)  # far and worth most: the whole window's draw takes it
    _put(value, (0.0, 1.5), 20.0, extent, heading=4)
    _put(value, (1.5, 0.0), 19.0, extent, heading=6)
    rng = np.random.default_rng(0)
    assert np.allclose(plan_boltzmann(lat, graph, value, extent, 0.5, 0.6, rng).positions[-1], (-7.5, 0.0))
    goals = [tuple(plan_boltzmann(lat, graph, value, extent, 0.5, 0.6, rng, max_moves=1).positions[-1])
             for _ in range(40)]
    assert set(goals) <= {(0.0, 1.5), (1.5, 0.0)} and goals.count((0.0, 1.5)) > goals.count((1.5, 0.0)) > 0
    visited = np.linalg.norm(lat.xz - np.array([0.0, 1.5]), axis=1) < 1e-6
    plan = plan_boltzmann(lat, graph, value, extent, 0.5, 0.6, rng, max_moves=1, exclude=visited)
    assert np.allclose(plan.positions[-1], (1.5, 0.0)) and plan.headings[-1] == 6 and len(plan.positions) == 2
    with pytest.raises(ValueError):
        plan_boltzmann(lat, graph, value, extent, 0.5, 0.6, rng, max_moves=0)
    for bad in (0, True, -2):
        with pytest.raises(NbpError, match="collect_moves"):
            replace(TrainConfig(), collect_moves=bad)


def test_on_policy_collection_walks_one_move_a_decision_to_unvisited_points(small_scene, tiny_sim):
    from nbp.train.collect import collect_trajectory

    mcfg, tcfg = preset("tiny")
    tcfg = replace(tcfg, value_labels="self", collect_moves=1, episode_steps=12)
    torch.manual_seed(0)
    model = NbpNet(mcfg).eval()
    env = ExplorationEnv(small_scene, tiny_sim)
    start = small_scene.start_poses(1, 0, tiny_sim.agent.n_headings, tiny_sim.agent.move_step)[0]
    samples, stats = collect_trajectory(env, model, mcfg, tcfg, start, np.random.default_rng(0))
    assert stats["steps"] == 12 and stats["decisions"] == 12  # one move a decision
    xz = np.array([[p.x, p.z] for p in env.trajectory])
    assert np.allclose(np.linalg.norm(np.diff(xz, axis=0), axis=1), tiny_sim.agent.move_step)
    # a point already stood on only when every neighbour was: the small scene's rooms are larger than 12 moves
    assert len({tuple(np.round(p / tiny_sim.agent.move_step).astype(int)) for p in xz}) >= 10
    # every sample but the last is labelled at the next pose only (a one-move path)
    assert [len(f) for f, _ in samples["labels"][:-1]] == [1] * 12 and len(samples["labels"][-1][0]) == 0


def test_neighbour_is_a_goal_part_and_macarons_a_config_of_parts():
    from nbp.policies.nbp import POLICY_CONFIGS, NBPConfig
    from nbp.policies.registry import make_policy, policy_class

    assert POLICY_CONFIGS["macarons"] == NBPConfig(goal="neighbour") and NBPConfig().neighbour_moves == 1
    for bad in (0, -1, 1.5, True):
        with pytest.raises(NbpError, match="neighbour_moves"):
            NBPConfig(goal="neighbour", neighbour_moves=bad)
    cls = policy_class("macarons")
    assert cls.__name__ == "MacaronsPolicy" and cls.checkpoint_family == "macarons" and cls.value_labels == "self"
    assert not cls.oracle and cls.needs_checkpoint
    assert policy_class("nbp-rate").__name__ == "NBPRatePolicy"  # the other names as before
    model = NbpNet(preset("tiny")[0])
    assert make_policy("macarons", model=model, neighbour_moves="2").nbp.neighbour_moves == 2
    assert make_policy("nbp", model=model, goal="neighbour").nbp.goal == "neighbour"


# -- the policy -----------------------------------------------------------------------------------
def _checkpoint(path, labels):
    torch.manual_seed(0)
    save_checkpoint(path, NbpNet(preset("tiny")[0]), meta={"config": {"value_labels": labels}} if labels else None)
    return str(path)


def test_macarons_runs_an_episode_with_a_tiny_checkpoint(tmp_path, small_scene, recwarn, monkeypatch):
    import nbp.policies.nbp as nbp_policy
    from nbp.eval.episode import run_episode
    from nbp.policies.registry import make_policy

    torch.set_num_threads(1)
    sim = sim_preset("tiny", max_steps=8)
    policy = make_policy("macarons", checkpoint=_checkpoint(tmp_path / "self.pt", "self"), device="cpu")
    assert not [w for w in recwarn if issubclass(w.category, NbpWarning)]
    plans, orig = [], nbp_policy.plan_greedy

    def recorded(*a, **k):
        plans.append((k.get("max_moves"), orig(*a, **k)))
        return plans[-1][1]

    monkeypatch.setattr(nbp_policy, "plan_greedy", recorded)
    env = ExplorationEnv(small_scene, sim)
    start = small_scene.start_poses(1, 0, sim.agent.n_headings, sim.agent.move_step)[0]
    res = run_episode(env, policy, start, seed=0, completeness_metrics=False)
    st = policy.stats
    assert res.steps == sim.max_steps and res.final_coverage > 0.05
    assert st["decisions"] == len(plans) >= sim.max_steps - 1  # a decision a step: every plan is one move
    assert all(moves == 1 and len(p.positions) == 2 for moves, p in plans)
    # A model of other labels: the rule runs on it, with a warning; one that records none: silently.
    with pytest.warns(NbpWarning, match="value_labels='self'.*'oracle'"):
        make_policy("macarons", checkpoint=_checkpoint(tmp_path / "oracle.pt", "oracle"), device="cpu")
    make_policy("macarons", checkpoint=_checkpoint(tmp_path / "none.pt", None), device="cpu")
    make_policy("nbp", checkpoint=str(tmp_path / "oracle.pt"), device="cpu")  # nbp takes any labels
    assert not [w for w in recwarn if issubclass(w.category, NbpWarning)]


# -- the checkpoint family ------------------------------------------------------------------------
def _scenes(root, level="simple"):
    mesh, meta = rooms_mesh("small")
    d = root / level / "test" / f"{level}_000000"
    d.mkdir(parents=True)
    mesh.export(d / "mesh.obj")
    (d / "meta.json").write_text(json.dumps({**meta, "level": level}))
    return root / level


def test_without_a_macarons_checkpoint_evaluate_says_how_to_train_one(tmp_path, monkeypatch, capsys):
    from nbp.cli import main
    from nbp.policies.registry import make_policy

    shipped = Path(ckpt_module.__file__).parents[1] / "checkpoints" / "nbp_cpu_simple.pt"
    monkeypatch.setattr(ckpt_module, "CHECKPOINTS", tmp_path / "ck")  # the nbp family's, none of macarons
    (tmp_path / "ck").mkdir()
    shutil.copy(shipped, tmp_path / "ck" / "nbp_cpu_simple.pt")
    scenes = _scenes(tmp_path / "data")
    for policies in ("macarons", "fbe,nbp,macarons"):
        out = tmp_path / f"ev-{len(policies)}"
        assert main(["evaluate", "--scenes", str(scenes), "--policies", policies, "--starts", "1", "--sim-preset",
                     "tiny", "--steps", "2", "--workers", "1", "--no-progress", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: no macarons checkpoint is shipped") and "\n" not in err, err
        assert "nbp train --model-preset macarons" in err and "--checkpoint" in err and "Traceback" not in err
        assert not (out / "episodes").exists()
    with pytest.raises(NbpError, match="no macarons checkpoint is shipped.*nbp train --model-preset macarons"):
        make_policy("macarons")


def test_macarons_takes_its_own_familys_checkpoint_of_the_level(tmp_path, monkeypatch):
    from nbp.eval.run import level_checkpoint, policy_kwargs
    from nbp.model.checkpoint import family_checkpoint, shipped_checkpoint, shipped_family

    ck = tmp_path / "ck"
    monkeypatch.setattr(ckpt_module, "CHECKPOINTS", ck)
    ck.mkdir()
    for name in ("nbp_cpu_simple", "nbp_cpu_normal", "macarons_cpu_simple", "macarons_cpu_normal"):
        _checkpoint(ck / f"{name}.pt", "self" if name.startswith("macarons") else "oracle")
    assert shipped_checkpoint("normal", family="macarons") == ck / "macarons_cpu_normal.pt"
    assert shipped_checkpoint("hard", family="macarons") == ck / "macarons_cpu_normal.pt"  # the nearest easier level's
    assert shipped_checkpoint(None, family="macarons") == ck / "macarons_cpu_simple.pt"
    assert shipped_checkpoint("hard", fallback=False, family="macarons") is None
    assert shipped_family(ck / "macarons_cpu_normal.pt") == ("macarons", "normal")
    assert shipped_family(tmp_path / "macarons_cpu_normal.pt") is None  # not shipped: a file of the user's
    with pytest.raises(NbpError, match="family"):
        shipped_checkpoint("simple", family="nope")
    # Alone, by level; beside nbp, nbp's level checkpoint stands for the level; a file of the user's is for all.
    assert level_checkpoint(None, ["macarons"], {"normal"}) == str(ck / "macarons_cpu_normal.pt")
    assert level_checkpoint(None, ["macarons"], {"insane"}) == str(ck / "macarons_cpu_normal.pt")
    ckpt = level_checkpoint(None, ["fbe", "nbp", "macarons"], {"normal"})
    assert ckpt == str(ck / "nbp_cpu_normal.pt")
    kwargs = policy_kwargs(["fbe", "nbp", "macarons"], [], ckpt)
    assert kwargs == {"nbp": {"checkpoint": ckpt}, "macarons": {"checkpoint": str(ck / "macarons_cpu_normal.pt")}}
    assert policy_kwargs(["macarons"], [], None)["macarons"]["checkpoint"] == str(ck / "macarons_cpu_simple.pt")
    mine = _checkpoint(tmp_path / "mine.pt", "self")
    assert policy_kwargs(["nbp", "macarons"], [], mine) == {"nbp": {"checkpoint": mine}, "macarons": {"checkpoint": mine}}
    assert family_checkpoint("nbp", ck / "macarons_cpu_simple.pt") == str(ck / "nbp_cpu_simple.pt")


# -- training -------------------------------------------------------------------------------------
def test_two_tiny_iterations_of_self_labels_train_and_resume(tmp_path, monkeypatch):
    from nbp.model.checkpoint import read_checkpoint
    from nbp.train.loop import train
    from nbp.train.memory import ReplayMemory

    scenes = [_write_scene(tmp_path / "scenes" / "a", False), _write_scene(tmp_path / "scenes" / "b", True)]
    sim = sim_preset("tiny")
    mcfg, tcfg = preset("tiny")
    tcfg = replace(tcfg, epochs=2, value_labels="self", self_label_voxels=2000.0, select_policy="macarons")
    full = tmp_path / "full"
    state = train(scenes, full, mcfg, tcfg, sim, device="cpu", progress=False)
    assert state["done"] and state["iteration"] == 3
    assert json.loads((full / "config.json").read_text())["train"]["value_labels"] == "self"
    assert read_checkpoint(full / "final.pt")["meta"]["config"]["value_labels"] == "self"  # what macarons checks
    mem = ReplayMemory(full / "memory", json.loads((full / "memory" / "index.json").read_text())["sizes"])
    assert len(mem.index["shards"]) == 4
    values = np.concatenate([mem.load(s["name"])["label_value"] for s in mem.index["shards"]])
    assert len(values) and (values >= 0).all() and values.max() > 0
    # Every trajectory starts on the lattice through its scene's first start, as the episodes do.
    from nbp.scenes.scene import load_scene

    for s in mem.index["shards"]:
        meta = json.loads(str(mem.load(s["name"])["meta"]))
        scene = load_scene(meta["scene"], sim.agent, sim.coverage)
        first = scene.start_poses(1, 0, sim.agent.n_headings, sim.agent.move_step)[0]
        offset = (np.array([meta["start"]["x"], meta["start"]["z"]]) - first.xz) / sim.agent.move_step
        assert np.allclose(offset, np.round(offset), atol=1e-6)

    # The same run killed in the middle of iteration 2's training (after its first saved step), then resumed.
    part = tmp_path / "part"
    restore = kill_in_iteration_2_training(monkeypatch, part)
    with pytest.raises(KeyboardInterrupt):
        train(scenes, part, mcfg, tcfg, sim, device="cpu", progress=False)
    restore()
    assert not (part / "final.pt").exists()
    state2 = train(scenes, part, mcfg, tcfg, sim, resume=True, device="cpu", progress=False)
    assert state2["done"] and state2["iteration"] == 3
    assert_same_training(full, part)
    mem2 = ReplayMemory(part / "memory", mem.sizes)
    for s, s2 in zip(mem.index["shards"], mem2.index["shards"]):  # the same self labels, collected once
        assert s["name"] == s2["name"]
        assert np.array_equal(mem.load(s["name"])["label_value"], mem2.load(s2["name"])["label_value"])
