"""The floor the move lattice reaches (issue 28, point 5): a doorway that no lattice line through the
start crosses is a wall to the agent; the share of the reachable floor the lattice reaches, the
warning at an episode's start when it is low, and the top-down picture's tint of the floor it misses."""

import dataclasses
import warnings

import numpy as np
import pytest
import trimesh

from nbp.config import SimConfig, parse_overrides, sim_preset
from nbp.errors import NbpError, NbpWarning
from nbp.pose import Pose
from nbp.scenes.builtin import _box, _wall_x, _wall_z
from nbp.scenes.scene import build_scene
from nbp.sim.env import ExplorationEnv

W, D, H, T = 9.0, 4.5, 2.6, 0.2  # the two rooms' inside (m), wall height and thickness
START = (1.5, 1.5)  # the 1.5 m lattice through it has lines at z = 1.5 and 3.0 and a node in the door's wall at x = 4.5
OFF_LATTICE = (1.75, 2.75)  # a 1.0 m door: the body's centre passes at z in (2.05, 2.45), between two lattice lines
ON_LATTICE = (2.5, 3.5)  # the same door around the line z = 3.0
SIM = sim_preset("tiny")


def two_rooms(door: tuple[float, float]) -> trimesh.Trimesh:
    """Rooms x 0-4.4 and 4.6-9 (z 0-4.5) on a floor slab, joined by a door in the wall at x = 4.5 that
    spans ``door`` in z (a lintel above the body)."""
    parts = [_box(-T, W + T, -T, 0, -T, D + T)]
    parts += _wall_x(-T / 2, -T, W + T, [], H, T) + _wall_x(D + T / 2, -T, W + T, [], H, T)
    parts += _wall_z(-T / 2, 0, D, [], H, T) + _wall_z(W + T / 2, 0, D, [], H, T)
    parts += _wall_z(4.5, 0, D, [door], H, T)
    return trimesh.util.concatenate(parts)


def scene_of(door: tuple[float, float], sim: SimConfig = SIM, name: str = "rooms"):
    return build_scene(two_rooms(door), sim.agent, dataclasses.replace(sim.coverage, gt_visible="off", gt_spacing=0.5),
                       meta={"start": [START[0], 0.0, START[1]]}, name=name)


def with_step(step: float) -> SimConfig:
    return SIM.replace(agent=dataclasses.replace(SIM.agent, move_step=step))


@pytest.fixture(scope="module")
def off_scene():
    return scene_of(OFF_LATTICE)


@pytest.fixture(scope="module")
def on_scene():
    return scene_of(ON_LATTICE)


def test_the_share_of_the_floor_the_lattice_reaches(off_scene, on_scene):
    off = off_scene.lattice_reach(np.array(START), 1.5)
    on = on_scene.lattice_reach(np.array(START), 1.5)
    # both rooms are one reachable free space; the lattice through the start enters the second only by the door on it
    assert off_scene.free.is_free(np.array([[7.5, 1.5]]))[0] and on_scene.free.is_free(np.array([[7.5, 1.5]]))[0]
    assert 0.4 < off.share < 0.7 and on.share > 0.99
    assert not off.floor[off_scene.free.frame.to_index(np.array([7.5, 1.5]))[0],
                         off_scene.free.frame.to_index(np.array([7.5, 1.5]))[1]]
    assert off.reached.sum() < len(off.nodes) and on.reached.all()
    assert np.all(on.floor <= on_scene.free.reachable)
    # half the step puts a lattice line through the off-lattice door
    assert off_scene.lattice_reach(np.array(START), 0.75).share > 0.99
    # another start on the same lattice and part of it: the same result, not computed again
    assert off_scene.lattice_reach(np.array([3.0, 3.0]), 1.5) is off


def test_the_warning_at_the_start_names_the_smaller_step(off_scene):
    env = ExplorationEnv(off_scene, SIM)
    with pytest.warns(NbpWarning, match=r"reaches \d+ % of the reachable floor .*--set agent\.move_step=0\.75\)$"):
        env.reset(start=Pose(START[0], off_scene.camera_y, START[1], 0))
    with warnings.catch_warnings():
        warnings.simplefilter("error", NbpWarning)  # once per scene and move step: neither again nor from elsewhere
        env.reset(start=Pose(START[0], off_scene.camera_y, START[1], 2))
        env.reset(start=Pose(3.0, off_scene.camera_y, 3.0, 0))


def test_no_warning_where_the_lattice_passes_the_door(on_scene):
    off_with_half_step = scene_of(OFF_LATTICE, with_step(0.75))
    quiet = SIM.replace(agent=dataclasses.replace(SIM.agent, lattice_reach_warn=0.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error", NbpWarning)
        ExplorationEnv(on_scene, SIM).reset(start=Pose(START[0], on_scene.camera_y, START[1], 0))
        ExplorationEnv(off_with_half_step, with_step(0.75)).reset(
            start=Pose(START[0], off_with_half_step.camera_y, START[1], 0))
        off = scene_of(OFF_LATTICE)
        assert off.check_lattice_reach(np.array(START), quiet.agent) is None  # 0: no check
        ExplorationEnv(off, quiet).reset(start=Pose(START[0], off.camera_y, START[1], 0))
    assert off.check_lattice_reach(np.array(START), SIM.agent) < 0.7  # the default checks (and warns)


def test_the_setting():
    assert parse_overrides(SIM, ["agent.lattice_reach_warn=0.5"]).agent.lattice_reach_warn == 0.5
    with pytest.raises(NbpError, match="lattice_reach_warn must be a share"):
        parse_overrides(SIM, ["agent.lattice_reach_warn=1.5"])
    # a warning's threshold shapes no episode: at its default a config.json is as before the setting existed
    assert "lattice_reach_warn" not in SIM.to_dict()["agent"]
    assert SimConfig.from_dict(SIM.to_dict()) == SIM
    changed = parse_overrides(SIM, ["agent.lattice_reach_warn=0.5"])
    assert SimConfig.from_dict(changed.to_dict()) == changed


def test_the_picture_tints_the_floor_off_the_lattice(off_scene, on_scene, tmp_path):
    import matplotlib.pyplot as plt

    from nbp.viz.topdown import FLOOR_COLOURS, _floor_plan, episode_picture

    missed_colour, missed_label = FLOOR_COLOURS[1]
    for scene, expect in ((off_scene, True), (on_scene, False)):
        fig, ax = plt.subplots()
        handles = _floor_plan(ax, scene, scene.lattice_reach(np.array(START), 1.5).floor)
        img = ax.images[0].get_array()
        iz, ix = scene.free.frame.to_index(np.array([7.5, 1.5]))
        assert np.allclose(img[iz, ix], missed_colour) == expect
        assert (missed_label in [h.get_label() for h in handles]) == expect
        plt.close(fig)
    episode_picture(off_scene, [[START[0], START[1], 0]], None, tmp_path / "t.png", move_step=1.5)
    assert (tmp_path / "t.png").stat().st_size > 0


def test_a_generated_map_warns_from_none_of_its_recorded_starts():
    from nbp.scenes.generator.level import generate_map
    from nbp.scenes.mesh import mesh_from_arrays

    level = generate_map("simple", 1300, stats=False)
    scene = build_scene(mesh_from_arrays(level.vertices, level.faces), SIM.agent,
                        dataclasses.replace(SIM.coverage, gt_spacing=1.0), level.meta, name="simple_001300")
    with warnings.catch_warnings():
        warnings.simplefilter("error", NbpWarning)
        for x, z, _ in level.meta["start_poses"]:
            assert scene.check_lattice_reach(np.array([x, z]), SIM.agent) == 1.0
    # its doorways are on the lattice of its starts: half a step off it, the agent stays in its room
    x, z, _ = level.meta["start_poses"][0]
    with pytest.warns(NbpWarning, match=rf"the lattice of the scene's recorded start \({x:.2f}, {z:.2f}\) reaches 100"):
        assert scene.check_lattice_reach(np.array([x + 0.75, z + 0.75]), SIM.agent) < 0.5
