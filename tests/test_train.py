"""Labels, replay memory, collection and the online training loop (tiny end-to-end run, resume)."""

import json

import numpy as np
import pytest
import torch
import trimesh

from nbp.config import sim_preset
from nbp.errors import NbpError
from nbp.model import preset
from nbp.model.config import replace
from nbp.scenes.builtin import rooms_mesh
from nbp.train.labels import dense_value_target, first_cover_counts, obstacle_label, pair_gains, value_labels
from nbp.train.memory import ReplayMemory, pack_samples


def test_labels_by_hand():
    # Step 0 (reset) covers ids 0, 1, 2; step 1 covers 3, 4; step 2 lists 4 again and 5; step 3 nothing.
    counts = first_cover_counts([np.array([0, 1, 2]), np.array([3, 4]), np.array([4, 5]), np.array([], int)])
    assert counts.tolist() == [3, 2, 1, 0]
    g = pair_gains(counts, np.array([0, 1, 2, 3]), n_gt=10)
    expect = np.array([[0, 0.2, 0.3, 0.3], [0, 0, 0.1, 0.1], [0, 0, 0, 0], [0, 0, 0, 0]])
    assert np.allclose(g, expect)
    # A path that is a later part of the trajectory: steps 1..3.
    assert np.allclose(pair_gains(counts, np.array([1, 2, 3]), 10), [[0, 0.1, 0.1], [0, 0, 0], [0, 0, 0]])
    # Value labels: a path along +x from (0, 0) in 1.5 m steps, window 10 m with 4 cells of 2.5 m.
    pos = np.array([[0.0, 0.0], [1.5, 0.0], [3.0, 0.0], [4.5, 0.0]])
    head = np.array([0, 1, 2, 3])
    labels = value_labels(pos, head, g, extent=10.0, size=4, scale=100.0)
    # From c_0: c_1 at x = 1.5 -> column floor((1.5 + 5) / 2.5) = 2, row 2; c_2 (x = 3) and c_3 (x = 4.5) -> column 3.
    flat, val = labels[0]
    assert flat.tolist() == [1 * 16 + 2 * 4 + 2, 2 * 16 + 2 * 4 + 3, 3 * 16 + 2 * 4 + 3]
    assert np.allclose(val, [20.0, 30.0, 30.0])
    # From c_2 (x = 3): c_3 at +1.5 m -> column 2.
    assert labels[2][0].tolist() == [3 * 16 + 2 * 4 + 2] and np.allclose(labels[2][1], [0.0])
    assert len(labels[3][0]) == 0
    target, mask = dense_value_target(labels[0], 4, 4)
    assert mask.sum() == 3 and target[2, 2, 3] == pytest.approx(30.0)


def test_obstacle_label_from_free_space():
    from nbp.scenes.scene import build_scene

    sim = sim_preset("tiny")
    mesh, meta = rooms_mesh("small")
    scene = build_scene(mesh, sim.agent, sim.coverage, meta)
    lab = obstacle_label(scene.free, np.array([1.5, 1.5]), extent=8.0, size=16)
    # The room's corner (x, z < 0.3 m inside the wall) and everything outside the building block.
    assert lab[0, 0] and lab[0, 8] and lab[8, 0]
    assert not lab[8, 8] and not lab[10, 10]  # the agent's cell and open floor near it


def _fake_shard(n=5, s=8, v=4, o=8, seed=0):
    rng = np.random.default_rng(seed)
    inputs = rng.integers(0, 30, size=(n, 5, s, s)).astype(np.float32)
    obst = rng.random((n, o, o)) > 0.5
    labels = [(np.array([i, i + 1], np.int32), np.array([1.0, 2.0], np.float32)) for i in range(n)]
    return pack_samples(inputs, obst, labels, np.arange(n), {"k": 1}), inputs, obst


def test_memory_round_trip_and_validation(tmp_path):
    sizes = {"input_channels": 5, "input_size": 8, "value_size": 4, "n_headings": 8, "obstacle_size": 8}
    mem = ReplayMemory(tmp_path / "m", sizes)
    arrays, inputs, obst = _fake_shard()
    mem.commit("a", arrays, iteration=1, scene="s", trajectory=0, min_step=2)
    mem.commit("a", arrays, iteration=1, scene="s", trajectory=0, min_step=2)  # committed once only
    mem.commit("b", _fake_shard(seed=1)[0], iteration=2, scene="s", trajectory=0, min_step=0)
    assert mem.rows({1}) == [("a", 2), ("a", 3), ("a", 4)]
    assert len(mem) == 8  # the samples training can draw: not a's skipped steps 0, 1
    mem.set_validation({"b": [1, 3]})
    back = ReplayMemory(tmp_path / "m", sizes)  # reopened from disk
    assert [r for r in back.rows() if r[0] == "b"] == [("b", 0), ("b", 2), ("b", 4)] and len(back) == 6
    d = back.gather([("a", 3), ("b", 1)])
    assert np.array_equal(d["inputs"][0], inputs[3].astype(np.uint16)) and np.array_equal(d["obstacle"][0], obst[3])
    assert d["labels"][0][0].tolist() == [3, 4] and len(set(d["uid"].tolist())) == 2
    with pytest.raises(NbpError):
        ReplayMemory(tmp_path / "m", dict(sizes, input_size=16))


# -- tiny end-to-end training --------------------------------------------------------------------
def _write_scene(folder, mirror: bool):
    mesh, meta = rooms_mesh("small")
    if mirror:  # a second layout: the same rooms mirrored in x
        m = np.eye(4)
        m[0, 0] = -1
        mesh = mesh.copy()
        mesh.apply_transform(m)
        mesh.invert()
        mesh.apply_translation([12.0, 0, 0])
        meta = dict(meta, start=[12.0 - meta["start"][0], meta["start"][1], meta["start"][2]])
    folder.mkdir(parents=True)
    mesh.export(folder / "mesh.obj")
    (folder / "meta.json").write_text(json.dumps(meta))
    return str(folder)


def kill_in_iteration_2_training(monkeypatch, run):
    """Make the training pass raise KeyboardInterrupt, as a kill would, once run folder ``run`` has
    saved a step of iteration 2's training; returns the function that puts the pass back."""
    from nbp.model.loss import UncertaintyLoss

    orig = UncertaintyLoss.forward

    def dying(self, *a, **k):
        saved = json.loads((run / "state.json").read_text()) if (run / "state.json").is_file() else {}
        if (saved.get("iteration"), saved.get("phase")) == (2, "train") and saved.get("opt_step", 0) >= 1:
            raise KeyboardInterrupt
        return orig(self, *a, **k)

    monkeypatch.setattr(UncertaintyLoss, "forward", dying)
    return lambda: monkeypatch.setattr(UncertaintyLoss, "forward", orig)


def assert_same_training(full, part):
    """Run folder ``part`` (killed and resumed) ended with ``full``'s weights and optimiser steps."""
    a = torch.load(full / "final.pt", weights_only=True)["state_dict"]
    b = torch.load(part / "final.pt", weights_only=True)["state_dict"]
    # CPU convolutions are not bit-reproducible run to run (about 1e-4 here): compare loosely.
    assert all(torch.allclose(a[k].float(), b[k].float(), atol=5e-3) for k in a)
    steps = np.genfromtxt(full / "steps.csv", delimiter=",", names=True)
    steps2 = np.genfromtxt(part / "steps.csv", delimiter=",", names=True)
    key = ["iteration", "epoch", "opt_step"]
    assert [tuple(r[k] for k in key) for r in steps2] == [tuple(r[k] for k in key) for r in steps]


@pytest.fixture(scope="module")
def tiny_scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    return [_write_scene(root / "a", False), _write_scene(root / "b", True)]


def _tiny_cfg(**train):
    mcfg, tcfg = preset("tiny")
    return mcfg, replace(tcfg, **train)


def test_bf16_autocast_training_pass_matches_float32():
    from nbp.model import UncertaintyLoss
    from nbp.model.network import NbpNet
    from nbp.train.loop import use_bf16

    assert use_bf16("off", torch.device("cpu")) is False and use_bf16("bf16", torch.device("cpu")) is True
    with pytest.raises(NbpError, match="autocast"):
        replace(preset("tiny")[1], autocast="fp8")
    mcfg, _ = preset("tiny")
    torch.manual_seed(0)
    model, loss_fn = NbpNet(mcfg), UncertaintyLoss()
    x = torch.rand(4, mcfg.in_channels, mcfg.input_size, mcfg.input_size) * 5
    vt = torch.rand(4, mcfg.n_headings, mcfg.value_size, mcfg.value_size) * 10
    vm = torch.rand(vt.shape) < 0.1
    ot = (torch.rand(4, mcfg.obstacle_size, mcfg.obstacle_size) < 0.3).float()
    losses = []
    for bf16 in (False, True):
        model.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            v, o = model(x)
        assert v.dtype == (torch.bfloat16 if bf16 else torch.float32)
        total, _ = loss_fn(v.float(), o.float(), vt, vm, ot)
        total.backward()
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
        losses.append(float(total.detach()))
    assert losses[1] == pytest.approx(losses[0], rel=0.05)


def test_training_can_start_from_a_checkpoint(tmp_path, tiny_scenes):
    from nbp.model import NbpNet, UncertaintyLoss, save_checkpoint
    from nbp.model.checkpoint import load_checkpoint
    from nbp.train.loop import train

    sim = sim_preset("tiny")
    mcfg, tcfg = _tiny_cfg(iterations=1)
    torch.manual_seed(123)
    init, init_loss = NbpNet(mcfg), UncertaintyLoss()
    with torch.no_grad():
        init_loss.log_sigma1.fill_(0.5)
    save_checkpoint(tmp_path / "init.pt", init, init_loss)
    # A bad path is a one-line error and leaves no run behind.
    with pytest.raises(NbpError, match="missing.pt"):
        train(tiny_scenes, tmp_path / "bad", mcfg, replace(tcfg, init_checkpoint=str(tmp_path / "missing.pt")),
              sim, device="cpu", progress=False, max_iterations=0)
    assert not (tmp_path / "bad").exists()
    other = replace(mcfg, channels=(4, 8, 8))
    with pytest.raises(NbpError):
        train(tiny_scenes, tmp_path / "bad2", other, replace(tcfg, init_checkpoint=str(tmp_path / "init.pt")),
              sim, device="cpu", progress=False, max_iterations=0)
    run = tmp_path / "run"
    train(tiny_scenes, run, mcfg, replace(tcfg, init_checkpoint=str(tmp_path / "init.pt")), sim, device="cpu",
          progress=False, max_iterations=0)
    start, payload = load_checkpoint(run / "model_iter0.pt", device="cpu")
    for a, b in zip(start.state_dict().values(), init.state_dict().values()):
        assert torch.equal(a, b)
    assert float(payload["loss_state"]["log_sigma1"]) == pytest.approx(0.5)
    # what the init cost is recorded when the run begins (the file may be replaced later)
    assert json.loads((run / "state.json").read_text())["init"]["checkpoint"] == "init.pt"


def test_tiny_training_run_loss_goes_down_and_resume_is_exact(tmp_path, tiny_scenes, monkeypatch):
    from nbp.model.loss import UncertaintyLoss
    from nbp.train.loop import train

    sim = sim_preset("tiny")
    mcfg, tcfg = _tiny_cfg(epochs=2)
    state = train(tiny_scenes, tmp_path / "full", mcfg, tcfg, sim, device="cpu", progress=False)
    assert state["done"] and state["iteration"] == 3
    full = tmp_path / "full"
    for f in ("config.json", "log.csv", "steps.csv", "training.png", "model_iter2.pt", "best.pt", "final.pt"):
        assert (full / f).exists(), f
    from nbp.model.checkpoint import read_checkpoint

    thr = read_checkpoint(full / "best.pt")["meta"].get("obstacle_threshold")
    assert thr is not None and 0.0 < thr < 1.0  # calibrated on validation samples, shipped with the weights
    steps = np.genfromtxt(full / "steps.csv", delimiter=",", names=True)
    assert len(steps) == len(set(zip(steps["iteration"], steps["epoch"], steps["opt_step"])))
    for it in (1, 2):  # the loss goes down over the epochs of an iteration (same samples)
        st = steps[steps["iteration"] == it]
        assert st["loss"][st["epoch"] == 1].mean() < st["loss"][st["epoch"] == 0].mean()
    # ... and on the held-out samples, from the untrained model to the final one.
    from nbp.model import UncertaintyLoss, load_checkpoint
    from nbp.train.loop import evaluate

    val = ReplayMemory(full / "memory", json.loads((full / "memory" / "index.json").read_text())["sizes"])
    data = val.gather(val.val_rows())
    before = evaluate(load_checkpoint(full / "model_iter0.pt", device="cpu")[0], UncertaintyLoss(), data, mcfg, 8, "cpu")
    after = evaluate(load_checkpoint(full / "final.pt", device="cpu")[0], UncertaintyLoss(), data, mcfg, 8, "cpu")
    assert after["bce"] < before["bce"] and after["mse"] < before["mse"]
    mem = ReplayMemory(full / "memory", json.loads((full / "memory" / "index.json").read_text())["sizes"])
    assert len(mem.index["shards"]) == 4  # 2 scenes x 1 trajectory x 2 iterations
    uids = np.concatenate([mem.load(s["name"])["uid"] for s in mem.index["shards"]])
    assert len(np.unique(uids)) == len(uids)
    assert mem.val_rows() and not set(mem.val_rows()) & set(mem.rows())
    # log.csv's memory size is what training draws from: iteration 1's skipped first steps are not in it
    log = np.genfromtxt(full / "log.csv", delimiter=",", names=True)
    assert list(log["memory_samples"]) == [len(mem.rows({1})), len(mem.rows())]
    assert sum(s["n"] for s in mem.index["shards"]) - len(mem.val_rows()) > len(mem.rows())

    # The same run killed in the middle of iteration 2's training, then resumed.
    part = tmp_path / "part"
    calls = {"n": 0}
    orig = UncertaintyLoss.forward

    def dying(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 20:
            raise KeyboardInterrupt
        return orig(self, *a, **k)

    monkeypatch.setattr(UncertaintyLoss, "forward", dying)
    with pytest.raises(KeyboardInterrupt):
        train(tiny_scenes, part, mcfg, tcfg, sim, device="cpu", progress=False)
    monkeypatch.setattr(UncertaintyLoss, "forward", orig)
    with pytest.raises(NbpError, match="resume"):
        train(tiny_scenes, part, mcfg, tcfg, sim, device="cpu", progress=False)
    state2 = train(tiny_scenes, part, mcfg, tcfg, sim, resume=True, device="cpu", progress=False)
    assert state2["done"]
    assert_same_training(full, part)
    idx2 = json.loads((part / "memory" / "index.json").read_text())
    assert [s["name"] for s in idx2["shards"]] == [s["name"] for s in mem.index["shards"]]
    # the log of the resumed iteration holds the means of all its steps, not only those after the kill
    log_full = np.genfromtxt(full / "log.csv", delimiter=",", names=True)
    log_part = np.genfromtxt(part / "log.csv", delimiter=",", names=True)
    for col in ("new_samples", "replay_samples", "opt_steps"):
        assert list(log_part[col]) == list(log_full[col])
    assert np.allclose(log_part["train_loss"], log_full["train_loss"], atol=5e-3)

    # A finished run extended on resume: only stopping / running settings may change.
    with pytest.raises(NbpError, match="cannot change lr"):
        train(tiny_scenes, full, mcfg, tcfg, sim, resume=True, device="cpu", progress=False,
              resume_changes={"lr": 0.5, "iterations": 3})
    state3 = train(tiny_scenes, full, mcfg, tcfg, sim, resume=True, device="cpu", progress=False,
                   resume_changes={"iterations": 3})
    assert state3["done"] and state3["iteration"] == 4
    assert json.loads((full / "config.json").read_text())["train"]["iterations"] == 3
    log = np.genfromtxt(full / "log.csv", delimiter=",", names=True)
    assert list(log["iteration"]) == [1, 2, 3] and (full / "model_iter3.pt").exists()
    mem3 = ReplayMemory(full / "memory", mem.sizes)
    assert len(mem3.index["shards"]) == 6 and mem3.val_rows() == mem.val_rows()


def test_nbp_policies_run_an_episode_and_decide_fast_enough(tmp_path):
    import time

    from nbp.eval.episode import run_episode
    from nbp.model import NbpNet, save_checkpoint
    from nbp.policies.registry import make_policy
    from nbp.scenes.scene import build_scene
    from nbp.sim.env import ExplorationEnv

    torch.set_num_threads(1)
    sim = sim_preset("tiny", max_steps=8)
    mesh, meta = rooms_mesh("small")
    scene = build_scene(mesh, sim.agent, sim.coverage, meta)
    mcfg = preset("tiny")[0]
    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, NbpNet(mcfg))
    for name, kw in (("nbp", {}), ("nbp", {"replan": "step"}), ("nbp-rate-random-headings", {}),
                     ("nbp-frontier", {}), ("nbp-oracle-obstacles", {}), ("nbp-oracle-no-false-free", {}),
                     ("nbp-oracle-no-missed-free", {}), ("nbp-oracle-value", {})):
        policy = make_policy(name, checkpoint=str(ckpt), device="cpu", **kw)
        env = ExplorationEnv(scene, sim)
        policy_scene_ok = policy.oracle == name.startswith("nbp-oracle")
        res = run_episode(env, policy, scene.start_poses(1, 0)[0], seed=0, completeness_metrics=False)
        assert policy_scene_ok and res.steps == sim.max_steps and res.final_coverage > 0.05
        assert policy.timings["decisions"] >= 1
        if kw.get("replan") == "step":
            assert policy.timings["decisions"] == sim.max_steps
    with pytest.raises(NbpError, match="preset"):
        make_policy("nbp", checkpoint=str(ckpt), preset="cpu")
    with pytest.raises(NbpError, match="not found"):
        make_policy("nbp", checkpoint=str(tmp_path / "nope.pt"))


def test_log_rows_after_the_last_save_are_dropped_on_resume(tmp_path):
    from nbp.train.run import STEP_COLUMNS, _append_csv, _step_done, _trim_csv

    rows = [{"iteration": i, "epoch": e, "opt_step": s, "loss": 1, "mse": 1, "bce": 1, "lr": 1}
            for i in (1, 2) for e in (0, 1) for s in (1, 2, 3)]
    path = tmp_path / "steps.csv"
    _append_csv(path, STEP_COLUMNS, rows)
    state = {"iteration": 2, "phase": "train", "epoch": 1, "opt_step": 1}
    _trim_csv(path, lambda r: _step_done(r, state))
    kept = np.genfromtxt(path, delimiter=",", names=True)
    assert len(kept) == 6 + 3 + 1 and tuple(kept[-1])[:3] == (2, 1, 1)
    assert _step_done({"iteration": 2, "epoch": 0, "opt_step": 3}, {"iteration": 2, "phase": "validate"})
    assert not _step_done({"iteration": 2, "epoch": 0, "opt_step": 1}, {"iteration": 2, "phase": "collect"})


def test_checkpoints_chosen_by_exploration_on_selection_scenes(tmp_path, tiny_scenes):
    from nbp.model.checkpoint import read_checkpoint
    from nbp.train.loop import train

    sim = sim_preset("tiny")
    mcfg, tcfg = _tiny_cfg(iterations=2, epochs=1)
    train_on, select_on = tiny_scenes[:1], tiny_scenes[1:]
    with pytest.raises(NbpError, match="training scenes"):
        train(train_on, tmp_path / "bad", mcfg, replace(tcfg, select_scenes=tuple(train_on)), sim, device="cpu",
              progress=False)
    run = tmp_path / "run"
    state = train(train_on, run, mcfg, replace(tcfg, select_scenes=tuple(select_on), select_trajectories=2,
                                               select_policy="nbp-rate", select_steps=5), sim, device="cpu",
                  progress=False)
    log = np.genfromtxt(run / "log.csv", delimiter=",", names=True)
    assert np.all((log["select_coverage"] > 0) & (log["select_coverage"] <= 1))
    assert np.all((log["select_auc"] > 0) & (log["select_auc"] <= log["select_coverage"]))
    best = state["best_select"]
    assert best["iteration"] == int(log["iteration"][np.argmax(log["select_coverage"])]) and best["episodes"] == 2
    episodes = list((run / "select" / "it001" / "episodes").glob("*/nbp-rate__*.json"))
    assert len(episodes) == 2  # the policy asked for
    assert all(json.loads(p.read_text())["steps"] == 5 for p in episodes)  # select_steps, not episode_steps
    assert (run / "final.pt").read_bytes() == (run / "best_explore.pt").read_bytes()
    meta = read_checkpoint(run / "final.pt")["meta"]
    assert meta["iteration"] == best["iteration"] and meta["select"]["coverage"] == pytest.approx(best["coverage"])
    # each iteration's selection folder pairs with others in nbp compare (one policy, two labels)
    from nbp.eval.compare import run_compare

    run_compare([run / "select" / "it001", run / "select" / "it002"], tmp_path / "cmp", reference="nbp-rate@it001")
    paired = (tmp_path / "cmp" / "paired.csv").read_text()
    assert "nbp-rate@it002" in paired and len((tmp_path / "cmp" / "episodes.csv").read_text().splitlines()) == 5


def test_train_refuses_bad_settings_and_broken_run_folders_in_one_line(tmp_path, tiny_scenes, capsys):
    from nbp.cli import main

    base = ["train", "--scenes", tiny_scenes[0], "--model-preset", "tiny", "--sim-preset", "tiny", "--no-progress",
            "--iterations", "1"]
    for extra, message in ((["--set", "train.lr=abc"], "must be a number"),
                           (["--set", "train.seed=-1"], "seed must be an integer >= 0"),
                           (["--set", "train.save_every=0"], "save_every must be an integer >= 1"),
                           (["--set", "train.select_steps=0"], "select_steps must be an integer >= 1"),
                           (["--set", "train.replay_ratio=-1"], "replay_ratio"),
                           (["--set", "train.sim_overrides=camera.width=abc"], "must be a list"),
                           (["--set", "model.channels=3"], "must be a list"),
                           (["--device", "meta"], "runs on cpu or cuda")):
        out = tmp_path / f"bad{len(extra[1])}"
        assert main(base + extra + ["--out", str(out)]) == 2, extra
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and message in err and "\n" not in err, err
        assert not (out / "state.json").exists()  # a corrected retry is not blocked
    run = tmp_path / "run"
    assert main(base + ["--out", str(run)]) == 0
    (run / "state.json").write_text("{garbage")
    assert main(base + ["--out", str(run), "--resume"]) == 2
    assert "state.json is damaged" in capsys.readouterr().err
    (run / "state.json").write_text(json.dumps({"iteration": 2, "phase": "collect", "epoch": 0, "opt_step": 0,
                                                "best_val": 1.0, "bad_iterations": 0, "done": True}))
    (run / "memory" / "index.json").unlink()
    assert main(base + ["--out", str(run), "--resume", "--iterations", "2"]) == 2
    assert "memory/index.json is missing" in capsys.readouterr().err


def test_train_resume_refuses_other_given_settings_and_test_only_folders(tmp_path, tiny_scenes, capsys):
    import shutil

    from nbp.cli import main

    plain = tmp_path / "plain"  # a folder of scenes, no dataset layout: every scene is trained on
    shutil.copytree(tiny_scenes[0], plain / "a")
    run = tmp_path / "run"
    base = ["train", "--model-preset", "tiny", "--sim-preset", "tiny", "--no-progress", "--out", str(run)]
    assert main(base + ["--scenes", str(plain), "--iterations", "1"]) == 0
    assert json.loads((run / "config.json").read_text())["scenes"] == [str((plain / "a").resolve())]
    for extra, message in ((["--model-preset", "cpu"], "--model-preset (the run's is tiny)"),
                           (["--sim-preset", "aimdoom"], "--sim-preset"),
                           (["--scenes", str(tiny_scenes[1])], "the training scenes"),
                           (["--iterations", "0"], "iterations")):
        args = [a for a in base if a not in ("--model-preset", "tiny", "--sim-preset")] + ["--resume"] + extra
        assert main(args) == 2, extra
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and message in err and "\n" not in err, err
    assert main(["train", "--out", str(run), "--resume", "--iterations", "1", "--no-progress"]) == 0
    # The run as if early stopping had ended it: more iterations alone would run nothing, so they are
    # refused up front, with the setting that lets it continue.
    patience = json.loads((run / "config.json").read_text())["train"]["early_stop_patience"]
    saved = torch.load(run / "train_state.pt", weights_only=True)
    state = dict(json.loads(saved["state"]), bad_iterations=patience)
    torch.save(dict(saved, state=json.dumps(state)), run / "train_state.pt")
    (run / "state.json").write_text(json.dumps(state))
    extend = ["train", "--out", str(run), "--resume", "--iterations", "2", "--no-progress"]
    for extra in ([], ["--set", f"train.early_stop_patience={patience}"]):
        assert main(extend + extra) == 2, extra
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "stopped early" in err and "\n" not in err, err
        assert f"early_stop_patience=P with P > {patience}" in err, err
    assert json.loads((run / "config.json").read_text())["train"]["iterations"] == 1  # nothing changed
    config = json.loads((run / "config.json").read_text())
    config["train"]["iterations"] = 3  # as if started for 3 iterations: resumed as it is, it says why it ends
    (run / "config.json").write_text(json.dumps(config))
    capsys.readouterr()
    assert main(["train", "--out", str(run), "--resume", "--no-progress"]) == 0
    assert f"iteration 1 done (stopped early: {patience} iterations" in capsys.readouterr().out
    assert main(extend + ["--set", f"train.early_stop_patience={patience + 1}"]) == 0
    assert (run / "model_iter2.pt").exists()
    test_only = tmp_path / "ds" / "simple" / "test"
    shutil.copytree(tiny_scenes[0], test_only / "a")
    assert main(base[:-1] + [str(tmp_path / "other"), "--scenes", str(tmp_path / "ds")]) == 2
    assert "has no train split" in capsys.readouterr().err


def test_oracle_labels_label_every_reachable_point_and_keep_view_sets(tmp_path, tiny_scenes):
    """value_labels=oracle: every reachable window point and heading of a sample is labelled with
    its true value (never negative), and each scene's view sets are kept on disk in the run; with
    the heading-contrast term on, the log carries the contrast."""
    import json as _json

    from nbp.train.loop import train

    sim = sim_preset("tiny")
    mcfg, tcfg = _tiny_cfg(iterations=2)
    run = tmp_path / "run"
    train(tiny_scenes, run, mcfg, replace(tcfg, value_labels="oracle", oracle_stride=2, heading_contrast=50.0), sim, device="cpu", progress=False)
    log = np.genfromtxt(run / "log.csv", delimiter=",", names=True)
    assert np.all(np.isfinite(log["val_contrast"]) & (log["val_contrast"] > 0))
    caches = sorted((run / "views").glob("*.npz"))
    assert len(caches) == len(tiny_scenes)
    index = _json.loads((run / "memory" / "index.json").read_text())
    shard = np.load(run / "memory" / "shards" / f"{index['shards'][0]['name']}.npz")
    per_sample = np.diff(shard["label_ptr"])
    assert per_sample.min() >= mcfg.n_headings and per_sample.mean() > 8 * mcfg.n_headings
    assert (shard["label_value"] >= 0).all() and shard["label_value"].max() > 0
    assert (per_sample % mcfg.n_headings == 0).all()  # every heading of each labelled point


def test_a_run_config_of_before_the_removed_settings_still_loads():
    from nbp.model.config import REMOVED_TRAIN_SETTINGS, TrainConfig

    old = {**TrainConfig().to_dict(), **REMOVED_TRAIN_SETTINGS}
    assert TrainConfig.from_dict(old) == TrainConfig()
    with pytest.raises(NbpError, match="augment"):  # a run made with a removed setting on is not this code's
        TrainConfig.from_dict({**old, "augment": "dihedral"})
