"""The scone policy (docs/baselines.md): nbv-ig's views and rays, each unknown voxel weighed by a
learned surface-occupancy field; the field's labels, model preset, checkpoint family and training."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from nbp.config import sim_preset
from nbp.errors import NbpError
from nbp.mapping.occupancy import FREE, OCCUPIED, UNKNOWN
from nbp.mapping.projection import surface_cells, window_index
from nbp.model import NbpNet, preset, save_checkpoint
from nbp.model import checkpoint as ckpt_module
from nbp.model.config import TrainConfig, check_labels, replace
from nbp.policies.base import EpisodeContext
from nbp.pose import Pose
from nbp.sim.env import ExplorationEnv
from nbp.train.labels import dense_value_target, surface_labels
from test_macarons import _scenes  # a one-map dataset folder of a level
from test_train import _write_scene, assert_same_training, kill_in_iteration_2_training


def _tiny_surface_model(p: float | None = 0.5, seed: int = 0) -> NbpNet:
    """A tiny model of a 4-slice surface head; ``p``: its field is that probability everywhere."""
    torch.manual_seed(seed)
    model = NbpNet(replace(preset("tiny")[0], surface_slices=4))
    if p is not None:
        with torch.no_grad():
            model.value_out.weight.zero_()
            model.value_out.bias.fill_(p * model.cfg.value_scale)
    return model


# -- the field's labels and preset ----------------------------------------------------------------
def test_surface_labels_mark_the_field_cells_that_hold_ground_truth_surface(small_scene, tiny_sim):
    cfg = replace(preset("tiny")[0], surface_slices=4)
    here, cam_y, cam_h = np.array([10.0, 4.0]), small_scene.camera_y, tiny_sim.agent.camera_height
    flat, val = surface_labels(small_scene.gt_points, here, cam_y, cam_h, cfg)
    expect = set()  # brute force: each point's cell and slice, one at a time
    floor = cam_y - cam_h
    for x, y, z in small_scene.gt_points:
        k = int(np.floor((y - (floor + cfg.slice_lo)) / ((cfg.slice_hi - cfg.slice_lo) / 4)))
        ix = int(np.floor((x - here[0] + 0.5 * cfg.extent) / (cfg.extent / cfg.value_size)))
        iz = int(np.floor((z - here[1] + 0.5 * cfg.extent) / (cfg.extent / cfg.value_size)))
        if 0 <= k < 4 and 0 <= ix < cfg.value_size and 0 <= iz < cfg.value_size:
            expect.add((k * cfg.value_size + iz) * cfg.value_size + ix)
    assert set(flat.tolist()) == expect and len(flat) == len(expect) > 20
    assert (val == cfg.value_scale).all()
    # Read dense: every cell labelled, 1 x scale where the surface is, 0 elsewhere.
    target, mask = dense_value_target((flat, val), 4, cfg.value_size, dense=True)
    assert mask.all() and target.sum() == pytest.approx(len(expect) * cfg.value_scale)
    assert surface_cells(np.array([[here[0], floor + 100.0, here[1]]]), here, cam_y, cam_h, cfg)[0] == -1


def test_the_scone_preset_and_its_label_source():
    from nbp.policies.registry import learned_policy_names

    mcfg, tcfg = preset("scone")
    cpu_m, cpu_t = preset("cpu")
    assert mcfg.preset == "scone" and mcfg.surface_slices == 8 and mcfg.value_channels == 8 and mcfg.value_size == 64
    assert (mcfg.channels, mcfg.input_size, mcfg.obstacle_size, mcfg.norm) == \
        (cpu_m.channels, cpu_m.input_size, cpu_m.obstacle_size, cpu_m.norm)
    assert tcfg.value_labels == "surface" and tcfg.select_policy == "scone" and tcfg.sim_overrides == cpu_t.sim_overrides
    assert "scone" in learned_policy_names() and NbpNet(mcfg).value_out.out_channels == 8
    assert preset("cpu")[0].value_channels == 8 and preset("cpu")[0].surface_slices == 0
    check_labels(mcfg, tcfg)
    for m, t in ((mcfg, cpu_t), (cpu_m, tcfg)):  # a surface head learns surface labels only, and only it
        with pytest.raises(NbpError, match="surface_slices"):
            check_labels(m, t)
    with pytest.raises(NbpError, match="surface_slices"):
        replace(mcfg, surface_slices=-1)
    assert TrainConfig.from_dict(tcfg.to_dict()) == tcfg


# -- the gain -------------------------------------------------------------------------------------
def _rays_voxels(vmap, position: np.ndarray, directions: np.ndarray, t_end: float, step: float) -> set:
    """The obvious walk: each ray in steps of ``step`` of z-depth from ``position``, up to the first
    point in an occupied voxel or outside the map; the unknown voxels on the way, each once."""
    shape = np.array(vmap.state.shape)
    found = set()
    for d in directions:
        idx = vmap.index(position + np.arange(0.0, t_end, step)[:, None] * d)
        out = np.flatnonzero(np.any((idx < 0) | (idx >= shape), axis=1))
        idx = idx[:out[0]] if len(out) else idx
        hit = np.flatnonzero(vmap.state[idx[:, 0], idx[:, 1], idx[:, 2]] == OCCUPIED)
        idx = idx[:hit[0]] if len(hit) else idx
        found.update(map(tuple, idx[vmap.state[idx[:, 0], idx[:, 1], idx[:, 2]] == UNKNOWN]))
    return found


def test_a_views_weighted_gain_is_the_brute_force_sum_of_the_field_over_its_rays_unknown_voxels(tiny_sim):
    from nbp.policies.scone import SconePolicy

    sim = tiny_sim
    start = Pose(0.0, sim.agent.camera_height, 0.0, 0, sim.agent.n_headings)
    policy = SconePolicy(model=_tiny_surface_model(None), extent=24.0, gain_rays=100, gain_range=6.0, min_gain=0)
    policy.reset(EpisodeContext(config=sim, start=start, seed=0))
    cfg, vmap = policy.mcfg, policy.views.map
    rng = np.random.default_rng(5)
    field = rng.random((cfg.surface_slices, cfg.value_size, cfg.value_size)).astype(np.float32)
    policy.predict = lambda pose: field  # a field of many values: each voxel must take its own cell's
    # A hand-made map: walls 4 m out with a doorway, known free space around the agent, a random mix beyond.
    iy, iz, ix = np.indices(vmap.state.shape)
    centres = vmap.corner + (np.stack([ix, iy, iz], axis=-1) + 0.5) * vmap.voxel
    x, z = centres[..., 0], centres[..., 2]
    vmap.state[:] = np.where(rng.random(vmap.state.shape) < 0.6, UNKNOWN, FREE)
    vmap.state[np.hypot(x, z) < 2.0] = FREE
    wall = (np.abs(np.maximum(np.abs(x), np.abs(z)) - 4.0) < 0.13) & ~((np.abs(z) < 0.6) & (x > 0))
    vmap.state[wall | (centres[..., 1] < 0.0)] = OCCUPIED
    grid = policy.fbe.grid  # the plan map: known free around the agent, so that there are candidates
    i0, j0 = grid.frame.to_index(np.array([-4.5, -4.5]))
    i1, j1 = grid.frame.to_index(np.array([4.5, 4.5]))
    grid.state[i0:i1, j0:j1] = FREE
    policy.choose(start)
    nodes = sorted(policy.last_gains)
    assert len(nodes) == 13
    # the weight of a voxel, the other way round: its centre's field cell (-1: outside the window, 0)
    flat_field = field.ravel()
    cells = surface_cells(centres.reshape(-1, 3), start.xz, start.y, sim.agent.camera_height, cfg)
    weight = np.where(cells >= 0, flat_field[np.maximum(cells, 0)], 0.0).reshape(vmap.state.shape)
    assert np.allclose(policy.weights, weight)
    for node, heading in [(nodes[0], 3), (policy.lattice.node_of(start.xz), 1), (nodes[-1], 6), (nodes[5], 4)]:
        position = np.array([policy.lattice.xz[node, 0], start.y, policy.lattice.xz[node, 1]])
        voxels = _rays_voxels(vmap, position, policy.views.directions[heading], policy.views.gain_range, 1e-4)
        expected = sum(float(weight[v]) for v in voxels)
        assert len(voxels) > 0 and policy.last_gains[node][heading] == pytest.approx(expected, rel=1e-5)
    # nbv-ig's own gains: the counts, as before (no weights)
    counts = vmap.gains(np.array([[0.0, start.y, 0.0]]), policy.views.directions, policy.views.gain_range)
    assert counts.dtype == np.int64
    assert counts[0, 1] == len(_rays_voxels(vmap, np.array([0.0, start.y, 0.0]), policy.views.directions[1],
                                            policy.views.gain_range, 1e-4))


# -- the policy -----------------------------------------------------------------------------------
def test_scone_runs_an_episode_on_a_tiny_scene(tmp_path, small_scene):
    from nbp.eval.episode import run_episode
    from nbp.policies.registry import make_policy, policy_class

    torch.set_num_threads(1)
    sim = sim_preset("tiny", max_steps=8)
    path = tmp_path / "scone.pt"
    save_checkpoint(path, _tiny_surface_model(0.5))
    policy = make_policy("scone", checkpoint=str(path), device="cpu", min_gain="20")
    assert policy.cfg.min_gain == 20.0 and policy_class("scone").needs_checkpoint
    env = ExplorationEnv(small_scene, sim)
    start = small_scene.start_poses(1, 0, sim.agent.n_headings, sim.agent.move_step)[0]
    res = run_episode(env, policy, start, seed=0, completeness_metrics=False)
    st = policy.stats
    assert res.steps == sim.max_steps and res.final_coverage > 0.05 and res.blocked_moves == 0
    assert st["decisions"] == sim.max_steps and st["fallbacks"] < sim.max_steps and st["best_gain_sum"] > 0
    assert policy.last_field.shape == (4, 16, 16) and np.allclose(policy.last_field, 0.5)
    assert set(np.unique(policy.weights)) <= {0.0, 0.5} and (policy.weights == 0.5).any()
    # A model of a coverage-gain head is refused by scone, and a surface head by the NBP policies.
    gain = tmp_path / "gain.pt"
    save_checkpoint(gain, NbpNet(preset("tiny")[0]))
    with pytest.raises(NbpError, match="surface-occupancy head"):
        make_policy("scone", checkpoint=str(gain), device="cpu")
    with pytest.raises(NbpError, match="coverage-gain map"):
        make_policy("nbp", checkpoint=str(path), device="cpu")


def test_without_a_scone_checkpoint_evaluate_says_how_to_train_one(tmp_path, monkeypatch, capsys):
    from nbp.cli import main
    from nbp.eval.run import level_checkpoint
    from nbp.policies.registry import make_policy

    shipped = Path(ckpt_module.__file__).parents[1] / "checkpoints" / "nbp_cpu_simple.pt"
    monkeypatch.setattr(ckpt_module, "CHECKPOINTS", tmp_path / "ck")  # the nbp family's, none of scone
    (tmp_path / "ck").mkdir()
    shutil.copy(shipped, tmp_path / "ck" / "nbp_cpu_simple.pt")
    scenes = _scenes(tmp_path / "data")
    for policies in ("scone", "fbe,nbp,scone"):
        out = tmp_path / f"ev-{len(policies)}"
        assert main(["evaluate", "--scenes", str(scenes), "--policies", policies, "--starts", "1", "--sim-preset",
                     "tiny", "--steps", "2", "--workers", "1", "--no-progress", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: no scone checkpoint is shipped") and "\n" not in err, err
        assert "nbp train --model-preset scone" in err and "--checkpoint" in err and "Traceback" not in err
        assert not (out / "episodes").exists()
    with pytest.raises(NbpError, match="no scone checkpoint is shipped.*nbp train --model-preset scone"):
        make_policy("scone")
    save_checkpoint(tmp_path / "ck" / "scone_cpu_simple.pt", _tiny_surface_model())  # one shipped: taken
    assert level_checkpoint(None, ["scone"], {"normal"}) is None  # the Simple one, said in a note


# -- training -------------------------------------------------------------------------------------
#: `nbp train --model-preset scone` at the tiny preset's sizes and schedule (seconds, not hours)
TINY = ["--set", "model.input_size=32", "--set", "model.extent=20", "--set", "model.channels=[4,8,16]",
        "--set", "model.value_size=16", "--set", "model.obstacle_size=32", "--set", "model.surface_slices=4",
        "--set", "train.iterations=2", "--set", "train.easy_skip_steps=2", "--set", "train.episode_steps=10",
        "--set", "train.batch_size=8", "--set", "train.accum_steps=2", "--set", "train.epochs=2",
        "--set", "train.val_samples=6", "--set", "train.save_every=1", "--set", "train.lr=3e-3",
        "--set", "train.threads=1", "--set", "train.autocast=off", "--set", "train.sim_overrides=[]",
        "--workers", "0", "--sim-preset", "tiny", "--no-progress"]


def test_nbp_train_model_preset_scone_runs_two_tiny_iterations_and_resumes(tmp_path, monkeypatch):
    from nbp.cli import main
    from nbp.model.checkpoint import read_checkpoint
    from nbp.train.memory import ReplayMemory

    _write_scene(tmp_path / "scenes" / "a", False)
    _write_scene(tmp_path / "scenes" / "b", True)
    args = ["train", "--model-preset", "scone", "--scenes", str(tmp_path / "scenes"), *TINY]
    full = tmp_path / "full"
    assert main([*args, "--out", str(full)]) == 0
    state = json.loads((full / "state.json").read_text())
    assert state["done"] and state["iteration"] == 3
    config = json.loads((full / "config.json").read_text())
    assert config["train"]["value_labels"] == "surface" and config["model"]["surface_slices"] == 4
    payload = read_checkpoint(full / "final.pt")
    assert payload["preset"] == "scone" and payload["model_config"]["surface_slices"] == 4
    index = json.loads((full / "memory" / "index.json").read_text())
    assert index["sizes"]["surface_slices"] == 4 and len(index["shards"]) == 4
    mem = ReplayMemory(full / "memory", index["sizes"])
    shard = mem.load(index["shards"][0]["name"])
    assert len(shard["label_index"]) and (shard["label_index"] < 4 * 16 * 16).all() and (shard["label_value"] == 1).all()

    # The same run killed in the middle of iteration 2's training (after its first saved step), then resumed.
    part = tmp_path / "part"
    restore = kill_in_iteration_2_training(monkeypatch, part)
    assert main([*args, "--out", str(part)]) == 130
    restore()
    assert not (part / "final.pt").exists()
    assert main(["train", "--out", str(part), "--resume", "--no-progress"]) == 0
    assert_same_training(full, part)


def test_scone_drives_a_robot_through_the_planner(tiny_sim):
    """Frames from outside the simulator (nbp.planner.Planner): a depth image, then world points."""
    from nbp.planner import Planner
    from nbp.pose import camera_to_world

    sim = tiny_sim
    planner = Planner("scone", sim, model=_tiny_surface_model(0.5), horizon=1, min_gain=0)
    start = Pose(0.0, sim.agent.camera_height, 0.0, 0, sim.agent.n_headings)
    planner.reset(start)
    depth = np.full((sim.camera.height, sim.camera.width), 6.0, dtype=np.float32)  # a wall 6 m ahead
    planner.observe(depth, camera_to_world(start.position, start.yaw))
    target = planner.next_pose()
    assert isinstance(target, Pose) and np.abs(target.xz - start.xz).sum() <= sim.agent.move_step + 1e-9
    planner.observe(points=np.array([[0.0, 1.0, 5.0], [1.0, 1.5, -4.0]]),
                    cam_to_world=camera_to_world(target.position, target.yaw))
    assert isinstance(planner.next_pose(), Pose) and planner.policy.stats["decisions"] == 2
    assert planner.policy.last_field is not None
