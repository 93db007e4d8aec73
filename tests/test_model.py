"""Model, loss, checkpoints, projection and lattice planning of the next-best-path policy."""

import numpy as np
import pytest
import torch

from nbp.errors import NbpError
from nbp.mapping.projection import encode_inputs, window_centres, window_index
from nbp.model import ModelConfig, NbpNet, UncertaintyLoss, load_checkpoint, preset, save_checkpoint
from nbp.model.config import TrainConfig, replace
from nbp.model.loss import heading_contrast_mse
from nbp.model.planning import clear_segments, map_graph, path_is_clear, plan_boltzmann, plan_greedy, window_lattice


def _tiny():
    return preset("tiny")[0]


@pytest.mark.parametrize("name", ["tiny", "cpu", "paper"])
def test_preset_shapes_are_consistent(name):
    cfg, _ = preset(name)
    assert cfg.input_size % 2 ** (len(cfg.channels) - 1) == 0
    assert cfg.bottleneck_size * 2**cfg.value_ups == cfg.value_size
    assert cfg.bottleneck_size * 2**cfg.obstacle_ups == cfg.obstacle_size


def test_paper_preset_sizes():
    cfg, tc = preset("paper")
    assert (cfg.input_size, cfg.bottleneck_size, cfg.channels[-1]) == (256, 16, 1024)
    assert (cfg.value_size, cfg.obstacle_size, cfg.n_headings) == (64, 256, 8)
    assert (cfg.value_ups, cfg.obstacle_ups) == (2, 4)
    assert tc.effective_batch == 448


def test_every_tensor_shape_tiny_and_cpu():
    for cfg in (_tiny(), preset("cpu")[0]):
        net = NbpNet(cfg).eval()
        s = cfg.input_size
        x = torch.rand(2, cfg.in_channels, s, s)
        feats = net.encode(x)
        assert len(feats) == len(cfg.channels)
        for level, (f, c) in enumerate(zip(feats, cfg.channels)):
            assert f.shape == (2, c, s // 2**level, s // 2**level)
        with torch.no_grad():
            v, o = net(x)
        assert v.shape == (2, cfg.n_headings, cfg.value_size, cfg.value_size)
        assert o.shape == (2, 1, cfg.obstacle_size, cfg.obstacle_size)
        v2, p = net.predict(x)
        assert p.shape == (2, cfg.obstacle_size, cfg.obstacle_size)
        assert float(p.min()) >= 0 and float(p.max()) <= 1


def test_paper_model_shapes_without_running_it():
    cfg = preset("paper")[0]
    net = NbpNet(cfg)
    # Only the bottleneck and heads: run the decoders on a bottleneck-sized fake pyramid.
    feats = [torch.zeros(1, c, 256 // 2**i, 256 // 2**i) for i, c in enumerate(cfg.channels)]
    assert feats[-1].shape == (1, 1024, 16, 16)
    with torch.no_grad():
        v = net.value_out(net._decode(feats, net.value_ups))
    assert v.shape == (1, 8, 64, 64)


def test_bad_configs_raise():
    with pytest.raises(NbpError):
        ModelConfig(input_size=100)
    with pytest.raises(NbpError):
        ModelConfig(value_size=48)
    with pytest.raises(NbpError):
        ModelConfig(obstacle_size=256)  # above the input resolution
    with pytest.raises(NbpError):
        preset("nope")


def test_train_config_refuses_a_bad_contrast_weight_or_selection_policy():
    assert TrainConfig(heading_contrast=100.0, select_policy="nbp-rate").heading_contrast == 100.0
    with pytest.raises(NbpError, match="heading_contrast"):
        TrainConfig(heading_contrast=-1.0)
    with pytest.raises(NbpError, match="select_policy"):
        TrainConfig(select_policy="fbe")  # explores without the checkpoint
    with pytest.raises(NbpError, match="select_policy"):
        TrainConfig(select_policy="nbp-oracle-obstacles")  # sees the ground truth


def test_loss_masked_mse_and_bce_by_hand():
    loss = UncertaintyLoss()
    v = torch.zeros(1, 2, 2, 2)
    target = torch.zeros_like(v)
    target[0, 1, 0, 0] = 3.0
    target[0, 0, 1, 1] = 50.0  # not labelled: must not count
    mask = torch.zeros_like(v, dtype=torch.bool)
    mask[0, 1, 0, 0] = True
    logits = torch.zeros(1, 1, 2, 2)
    obst = torch.ones(1, 1, 2, 2)
    total, parts = loss(v, logits, target, mask, obst)
    assert parts["mse"] == pytest.approx(9.0)
    assert parts["bce"] == pytest.approx(np.log(2.0), rel=1e-5)
    # sigma = 1 at start: total = MSE / 2 + BCE.
    assert float(total.detach()) == pytest.approx(4.5 + np.log(2.0), rel=1e-5)
    with torch.no_grad():
        loss.log_sigma1.fill_(np.log(2.0))
        loss.log_sigma2.fill_(np.log(0.5))
    total, _ = loss(v, logits, target, mask, obst)
    expect = 9.0 / (2 * 4.0) + np.log(2.0) / 0.25 + np.log(2.0) + np.log(0.5)
    assert float(total.detach()) == pytest.approx(expect, rel=1e-5)


def test_heading_contrast_term_by_hand():
    # cell (0, 0): labelled for both headings, target (1, 3), prediction (5, 5): contrast error
    # (0 - (-1))^2 + (0 - 1)^2 over 2 headings = 1; cell (1, 1): one heading only, not counted.
    v = torch.zeros(1, 2, 2, 2)
    v[0, :, 0, 0] = 5.0
    target = torch.zeros_like(v)
    target[0, 0, 0, 0], target[0, 1, 0, 0] = 1.0, 3.0
    target[0, 0, 1, 1] = 40.0
    mask = torch.zeros_like(v, dtype=torch.bool)
    mask[0, :, 0, 0] = True
    mask[0, 0, 1, 1] = True
    assert float(heading_contrast_mse(v, target, mask)) == pytest.approx(1.0)
    shifted = target + 7.0  # a per-cell offset is not a heading contrast
    assert float(heading_contrast_mse(shifted, target, mask)) == pytest.approx(0.0, abs=1e-6)
    logits, obst = torch.zeros(1, 1, 2, 2), torch.ones(1, 1, 2, 2)
    plain, parts = UncertaintyLoss()(v, logits, target, mask, obst)
    weighted, _ = UncertaintyLoss(heading_contrast=10.0)(v, logits, target, mask, obst)
    assert parts["contrast"] == pytest.approx(1.0)
    assert float(weighted - plain) == pytest.approx(0.5 * 10.0 * 1.0, abs=1e-3)  # inside the 1 / (2 sigma_1^2)
    assert float(heading_contrast_mse(v, target, torch.zeros_like(mask))) == 0.0


def test_loss_without_labels_and_gradients_reach_sigmas():
    loss = UncertaintyLoss()
    v = torch.randn(2, 8, 4, 4, requires_grad=True)
    logits = torch.randn(2, 1, 8, 8, requires_grad=True)
    total, parts = loss(v, logits, torch.zeros_like(v), torch.zeros_like(v, dtype=torch.bool),
                        (torch.rand(2, 8, 8) > 0.5).float())
    assert parts["mse"] == 0.0 and parts["n_labels"] == 0
    total.backward()
    assert float(v.grad.abs().sum()) == 0.0
    assert loss.log_sigma1.grad is not None and loss.log_sigma2.grad is not None


def test_checkpoint_round_trip_and_errors(tmp_path):
    cfg = _tiny()
    net = NbpNet(cfg)
    loss = UncertaintyLoss()
    path = tmp_path / "m.pt"
    save_checkpoint(path, net, loss, meta={"iteration": 3})
    back, payload = load_checkpoint(path, preset="tiny", device="cpu")
    assert payload["meta"]["iteration"] == 3
    x = torch.rand(1, cfg.in_channels, cfg.input_size, cfg.input_size)
    net.eval()
    with torch.no_grad():
        assert torch.allclose(net(x)[0], back(x)[0])
    with pytest.raises(NbpError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(NbpError, match="corrupt"):
        load_checkpoint(tmp_path / "junk.pt")
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(path.read_bytes()[:200])
    with pytest.raises(NbpError):
        load_checkpoint(trunc)
    with pytest.raises(NbpError, match="preset"):
        load_checkpoint(path, preset="cpu")
    with pytest.raises(NbpError, match="does not fit"):
        load_checkpoint(path, config=replace(cfg, channels=(4, 8, 32)))
    torch.save({"weights": torch.zeros(2)}, tmp_path / "foreign.pt")
    with pytest.raises(NbpError, match="not an nbp checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")


def test_projection_slices_and_visits_by_hand():
    # Window 4 m, 4 x 4 cells of 1 m centred on (10, 20): cell (iz, ix) covers x in [8 + ix, 9 + ix).
    pts = np.array([
        [8.5, 0.1, 18.5],   # slice 0, cell (0, 0)
        [8.6, 0.2, 18.7],   # same cell
        [11.5, 1.9, 21.5],  # slice 1 (top), cell (3, 3)
        [10.2, 1.0, 19.1],  # slice 1 (y = 1.0 is the lower edge of slice 1), cell (1, 2)
        [12.5, 0.5, 20.0],  # outside the window in x
        [10.0, 2.5, 20.0],  # above the slices
    ], dtype=np.float32)
    past = np.array([[10.0, 20.0], [10.0, 20.0], [8.1, 21.9]])
    img = encode_inputs(pts, past, np.array([10.0, 20.0]), (0.0, 2.0), n_slices=2, size=4, extent=4.0)
    assert img.shape == (3, 4, 4) and img.dtype == np.float32
    assert img[0, 0, 0] == 2 and img[0].sum() == 2
    assert img[1, 3, 3] == 1 and img[1, 1, 2] == 1 and img[1].sum() == 2
    assert img[2, 2, 2] == 2 and img[2, 3, 0] == 1 and img[2].sum() == 3
    c = window_centres(np.array([10.0, 20.0]), 4.0, 4)
    assert np.allclose(c[0, 0], [8.5, 18.5]) and np.allclose(c[3, 1], [9.5, 21.5])
    assert (window_index(c, np.array([10.0, 20.0]), 4.0, 4) == np.stack(np.meshgrid(range(4), range(4), indexing="ij"), -1)).all()


def _corridor_map(size=40, extent=20.0):
    """A wall across x = 3 m east of the agent with a gap far north (z > +6 m)."""
    blocked = np.zeros((size, size), dtype=bool)
    c = window_centres(np.zeros(2), extent, size)
    wall = (np.abs(c[..., 0] - 3.0) < 0.5) & (c[..., 1] < 6.0)
    blocked[wall] = True
    return blocked


def test_planning_goes_around_an_obstacle():
    extent, step = 20.0, 1.5
    blocked = _corridor_map()
    lat = window_lattice(np.zeros(2), step, extent)
    graph = map_graph(lat, ~blocked, extent)
    value = np.zeros((8, 10, 10), dtype=np.float32)
    goal_cell = window_index(np.array([6.0, 0.0]), np.zeros(2), extent, 10)
    value[5, goal_cell[0], goal_cell[1]] = 10.0  # the best goal lies behind the wall
    plan = plan_greedy(lat, graph, value, extent)
    assert np.allclose(plan.positions[0], [0, 0]) and np.allclose(plan.positions[-1], [6.0, 0.0])
    assert plan.headings[-1] == 5
    steps = np.abs(np.diff(plan.positions, axis=0)).sum(axis=1)
    assert np.allclose(steps, step)  # 4-connected moves of one step
    for a, b in zip(plan.positions[:-1], plan.positions[1:]):  # never crosses the wall
        for t in np.linspace(0, 1, 11):
            ij = window_index(a + t * (b - a), np.zeros(2), extent, 40)
            assert not blocked[ij[0], ij[1]]
    assert plan.positions[:, 1].max() >= 6.0  # went through the gap
    assert path_is_clear(~blocked, np.zeros(2), extent, plan.positions)
    assert not path_is_clear(~blocked, np.zeros(2), extent, np.array([[0.0, 0.0], [6.0, 0.0]]))
    assert len(plan.positions) - 1 > 4  # longer than the straight line
    # A move found blocked is avoided on the next plan.
    first = (lat.node_of(plan.positions[0]), lat.node_of(plan.positions[1]))
    plan2 = plan_greedy(lat, map_graph(lat, ~blocked, extent, {first}), value, extent)
    assert not np.allclose(plan2.positions[1], plan.positions[1])
    assert np.allclose(plan2.positions[-1], [6.0, 0.0])
    # Clearing the wall cells on the straight line (e.g. the agent went there) opens the short way.
    clear = ~blocked
    clear_segments(clear, np.zeros(2), extent, np.array([[0.0, 0.0]]), np.array([[6.0, 0.0]]))
    plan3 = plan_greedy(lat, map_graph(lat, clear, extent), value, extent)
    assert len(plan3.positions) - 1 == 4


def test_boltzmann_plan_is_valid_and_seeded():
    extent = 20.0
    lat = window_lattice(np.zeros(2), 1.5, extent)
    graph = map_graph(lat, ~_corridor_map(), extent)
    value = np.random.default_rng(0).normal(size=(8, 10, 10)).astype(np.float32)
    a = plan_boltzmann(lat, graph, value, extent, beta=0.5, heading_random=0.6, rng=np.random.default_rng(1))
    b = plan_boltzmann(lat, graph, value, extent, beta=0.5, heading_random=0.6, rng=np.random.default_rng(1))
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.headings, b.headings)
    assert np.allclose(np.abs(np.diff(a.positions, axis=0)).sum(axis=1), 1.5)


def test_no_reachable_goal_turns_on_the_spot():
    extent = 20.0
    lat = window_lattice(np.zeros(2), 1.5, extent)
    value = np.zeros((8, 10, 10), dtype=np.float32)
    plan = plan_greedy(lat, map_graph(lat, np.zeros((40, 40), dtype=bool), extent), value, extent)
    assert len(plan.positions) == 2 and np.allclose(plan.positions[0], plan.positions[1])
