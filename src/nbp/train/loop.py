"""Online training of the next-best-path model (Algorithm 1), readable top to bottom.

:func:`train` runs iterations ``n = 1 .. N``, each three steps:

1. :func:`collect`: every training scene, ``S_n`` trajectories with the model of the previous
   iteration in explore mode (worker processes); each trajectory is committed to the replay memory
   as one shard. The first ``N_e`` iterations keep only samples from step ``easy_skip_steps`` on.
   After the first collection, ``val_samples`` random samples are held out for validation.
2. :func:`optimise`: the iteration's new samples plus as many old ones drawn from the memory (1:1),
   ``E`` epochs of AdamW with gradient accumulation to ``batch_size * accum_steps``.
3. :func:`validate`: the loss on the held-out samples; ReduceLROnPlateau (x ``lr_factor``) and early
   stopping on it; the obstacle threshold calibrated; the model saved as ``model_iter<n>.pt`` (and
   ``best.pt``). With ``select_scenes``, the model then explores those validation scenes
   (:func:`exploration_score`); the iteration of highest mean final coverage is
   ``best_explore.pt``, and it, not ``best.pt``, becomes ``final.pt``.

Launched by ``torchrun`` with several processes, step 2 runs on all of them, with the results of
one process (:mod:`nbp.train.distributed`); rank 0 alone does steps 1 and 3 and writes the run folder.

Everything lives in the run folder (:mod:`nbp.train.run`). Killed at any point and started again
with ``resume=True``, the run redoes only the unfinished trajectory shards and continues training
from the last saved optimiser step: the memory's shards are committed once, the per-iteration
training order is a pure function of the seed, so no sample is lost or seen twice.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from nbp.config import SimConfig
from nbp.errors import NbpError
from nbp.io import atomic_write_bytes, atomic_write_torch
from nbp.model.checkpoint import save_checkpoint
from nbp.model.config import ModelConfig, TrainConfig
from nbp.model.loss import UncertaintyLoss
from nbp.model.network import NbpNet
from nbp.progress import progress_bar
from nbp.train import collect as collection
from nbp.train.distributed import BatchNormSteps, Ranks, session
from nbp.train.labels import dense_value_target
from nbp.train.memory import ReplayMemory
from nbp.train.run import Run, open_run


def to_batch(data: dict, idx: np.ndarray, cfg: ModelConfig, device) -> tuple[torch.Tensor, ...]:
    """Tensors of samples ``idx`` of gathered memory ``data``: inputs ``(B, K+1, S, S)``, value
    target and mask ``(B, N_c, V, V)`` (N_c = ``value_channels``), obstacle target ``(B, O, O)``."""
    x = torch.from_numpy(data["inputs"][idx].astype(np.float32))
    dense = cfg.surface_slices > 0  # a surface field: every cell labelled, the stored ones are the occupied
    tm = [dense_value_target(data["labels"][i], cfg.value_channels, cfg.value_size, dense) for i in idx]
    vt = torch.from_numpy(np.stack([t for t, _ in tm]))
    vm = torch.from_numpy(np.stack([m for _, m in tm]))
    ot = torch.from_numpy(data["obstacle"][idx].astype(np.float32))
    return x.to(device), vt.to(device), vm.to(device), ot.to(device)


def use_bf16(setting: str, device: torch.device) -> bool:
    """Whether training passes run under bf16 autocast (``TrainConfig.autocast``)."""
    if setting != "auto":
        return setting == "bf16"
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        try:  # AMX tiles make bf16 convolutions ~2.5x faster than float32; emulated bf16 is slower
            return "amx_bf16" in Path("/proc/cpuinfo").read_text()
        except OSError:
            return False
    return False


def evaluate(model: NbpNet, loss_fn: UncertaintyLoss, data: dict, cfg: ModelConfig, batch: int, device) -> dict:
    """Mean loss parts over a gathered set (eval mode); MSE averaged over labelled cells."""
    model.eval()
    n = len(data["step"])
    tot = se = n_lab = bce = correct = cells = contrast = 0.0
    with torch.no_grad():
        for a in range(0, n, batch):
            idx = np.arange(a, min(n, a + batch))
            x, vt, vm, ot = to_batch(data, idx, cfg, device)
            v, o = model(x)
            total, parts = loss_fn(v, o, vt, vm, ot)
            k = len(idx)
            tot += float(total) * k
            bce += parts["bce"] * k
            contrast += parts["contrast"] * k
            se += parts["mse"] * parts["n_labels"]
            n_lab += parts["n_labels"]
            correct += float(((o[:, 0] > 0) == (ot > 0.5)).float().sum())
            cells += ot.numel()
    return {"loss": tot / max(n, 1), "mse": se / max(n_lab, 1), "bce": bce / max(n, 1),
            "contrast": contrast / max(n, 1), "obstacle_acc": correct / max(cells, 1)}


def training_rows(memory: ReplayMemory, iteration: int, tcfg: TrainConfig) -> tuple[list, list]:
    """The iteration's training set: its new samples (capped) and as many old ones (x
    ``replay_ratio``) drawn from the rest of the memory. Deterministic given the memory and seed."""
    rng = np.random.default_rng([tcfg.seed, iteration, 1])
    new = memory.rows({iteration})
    if tcfg.max_train_samples is not None and len(new) > tcfg.max_train_samples:
        keep = np.sort(rng.choice(len(new), tcfg.max_train_samples, replace=False))
        new = [new[i] for i in keep]
    old = memory.rows(set(range(1, iteration)))
    k = min(len(old), int(round(tcfg.replay_ratio * len(new))))
    replay = [old[i] for i in np.sort(rng.choice(len(old), k, replace=False))] if k else []
    return new, replay


@dataclass
class Learner:
    """What training changes, saved together in ``train_state.pt`` with the run's state: the model,
    the loss's uncertainty weights, the optimiser and the learning-rate scheduler."""

    model: NbpNet
    loss_fn: UncertaintyLoss
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.ReduceLROnPlateau
    writes: bool = True  # False on the ranks other than 0 of a parallel run: they write nothing

    def save(self, run: Run, pending_steps: list[dict]) -> None:
        """The commit point of a resumable run. The step rows first, the state second: rows past a
        save that never happened are trimmed on resume; rows of a save that happened are never lost."""
        if not self.writes:
            pending_steps.clear()
            return
        run.append_steps(pending_steps)
        pending_steps.clear()
        atomic_write_torch(run.out / "train_state.pt",
                           {"model": self.model.state_dict(), "loss": self.loss_fn.state_dict(),
                            "opt": self.opt.state_dict(), "sched": self.sched.state_dict(),
                            "state": json.dumps(run.state)})
        run.write_state()


def make_learner(run: Run, mcfg: ModelConfig, device) -> Learner:
    """A fresh learner (from ``init_checkpoint``'s weights if the run has one), or the one saved in
    the run's ``train_state.pt``, which also restores the run's state."""
    tcfg = run.tcfg
    model = NbpNet(mcfg).to(device)
    loss_fn = UncertaintyLoss(tcfg.heading_contrast).to(device)
    groups = [{"params": list(model.parameters()) + list(loss_fn.parameters())}]
    if tcfg.loss_weight_lr is not None:  # the uncertainty weights at their own rate, without weight decay
        groups = [{"params": list(model.parameters())},
                  {"params": list(loss_fn.parameters()), "lr": tcfg.loss_weight_lr, "weight_decay": 0.0}]
    opt = torch.optim.AdamW(groups, lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=tcfg.lr_factor,
                                                       patience=tcfg.lr_patience, min_lr=tcfg.min_lr)
    saved_path = run.out / "train_state.pt"
    if saved_path.exists():
        try:
            saved = torch.load(saved_path, map_location=device, weights_only=True)
        except Exception as exc:  # a truncated or foreign file: torch raises several kinds
            raise NbpError(f"{saved_path} is damaged ({type(exc).__name__}); the run cannot be resumed") from None
        model.load_state_dict(saved["model"])
        loss_fn.load_state_dict(saved["loss"])
        opt.load_state_dict(saved["opt"])
        sched.load_state_dict(saved["sched"])
        run.state = json.loads(saved["state"])
    elif run.init_state is not None:
        model.load_state_dict(run.init_state[0])
        if run.init_state[1]:
            loss_fn.load_state_dict(run.init_state[1])
    return Learner(model, loss_fn, opt, sched)


def train(scenes: list[str], out: str | Path, mcfg: ModelConfig, tcfg: TrainConfig, sim: SimConfig,
          resume: bool = False, device: str | None = None, progress: bool = True, max_iterations: int | None = None,
          resume_changes: dict | None = None, dist_backend: str = "auto") -> dict:
    """Run (or resume) online training in ``out``; returns the final state. ``max_iterations``
    stops after that many iterations of this call (for tests and staged runs).

    A resumed run keeps its saved settings; ``resume_changes`` changes those of
    :data:`nbp.train.run.RESUME_CHANGEABLE` (e.g. ``{"iterations": 30}`` extends a finished run: it
    continues if the new limits let it, with its memory, optimiser and scheduler as they were; an
    early-stopped run given more iterations but no ``early_stop_patience`` above its
    ``bad_iterations`` is refused).

    Under ``torchrun`` with several processes (``dist_backend``: ``auto``, ``gloo`` or ``nccl``)
    every process calls this with the same arguments; rank 0 writes the run folder."""
    with session(device, dist_backend) as ranks:
        return _train(scenes, out, mcfg, tcfg, sim, resume, ranks, progress and ranks.main, max_iterations,
                      resume_changes)


def _train(scenes, out, mcfg: ModelConfig, tcfg: TrainConfig, sim: SimConfig, resume: bool, ranks: Ranks,
           progress: bool, max_iterations: int | None, resume_changes: dict | None) -> dict:
    device = ranks.device
    sizes = {"input_channels": mcfg.in_channels, "input_size": mcfg.input_size, "value_size": mcfg.value_size,
             "n_headings": mcfg.n_headings, "obstacle_size": mcfg.obstacle_size}
    if mcfg.surface_slices > 0:  # only then: the memories of the other models keep their sizes as before
        sizes["surface_slices"] = mcfg.surface_slices

    def open_on_main():
        check_processes(out, tcfg, resume, ranks.world)
        opened = open_run(out, scenes, mcfg, tcfg, sim, resume, resume_changes)
        ReplayMemory(opened.out / "memory", sizes)  # created before the other ranks read it
        return opened

    # the other ranks get rank 0's run without the init weights (broadcast below with the learner)
    run = ranks.from_main(open_on_main, share=lambda r: dataclasses.replace(r, init_state=None))
    tcfg = run.tcfg
    torch.manual_seed(tcfg.seed)
    if tcfg.threads > 0:
        torch.set_num_threads(tcfg.threads)
    memory = ReplayMemory(run.out / "memory", sizes, writer=ranks.main)
    learner = make_learner(run, mcfg, device)  # every rank reads the same train_state.pt ...
    learner.writes = ranks.main
    ranks.barrier()  # ... before rank 0 writes anything
    ranks.broadcast_modules(learner.model, learner.loss_fn)
    state = run.state
    if resume and state["done"] and state["iteration"] <= tcfg.iterations and (
            state["bad_iterations"] < tcfg.early_stop_patience):
        state["done"] = False  # extended by resume_changes
    if resume and ranks.main:
        run.trim_logs()
    if ranks.main and not (run.out / "model_iter0.pt").exists():
        save_checkpoint(run.out / "model_iter0.pt", learner.model, learner.loss_fn, meta={"iteration": 0})
    done_now = 0
    while not state["done"] and state["iteration"] <= tcfg.iterations:
        if max_iterations is not None and done_now >= max_iterations:
            break
        n = state["iteration"]
        if state["phase"] == "collect":  # 1. trajectories of the previous iteration's model (rank 0)
            def collect_on_main():
                collect(run, memory, n, progress)
                state.update(phase="train", epoch=0, opt_step=0)
                learner.save(run, [])

            _follow_main(ranks, collect_on_main, run, learner, memory)
        if state["phase"] == "train":  # 2. the optimiser on new and replayed samples (every rank)
            optimise(run, memory, learner, mcfg, n, device, progress, ranks)
            state["phase"] = "validate"
            learner.save(run, [])
        if state["phase"] == "validate":  # 3. validation loss, schedule, checkpoints, early stop (rank 0)
            def validate_on_main():
                validate(run, memory, learner, mcfg, n, device)
                stop = state["bad_iterations"] >= tcfg.early_stop_patience
                state.update(iteration=n + 1, phase="collect", epoch=0, opt_step=0,
                             done=stop or n >= tcfg.iterations)
                learner.save(run, [])

            _follow_main(ranks, validate_on_main, run, learner, memory)
            done_now += 1
    if state["done"] and ranks.main:
        best = run.out / ("best_explore.pt" if (run.out / "best_explore.pt").exists() else "best.pt")
        if best.exists():
            atomic_write_bytes(run.out / "final.pt", best.read_bytes())  # a kill never leaves half a model
    return state


def check_processes(out, tcfg: TrainConfig, resume: bool, world: int) -> None:
    """Refuse, before anything is written, more processes than an optimiser step has passes
    (``accum_steps``): the others would idle at every step."""
    if world == 1:
        return
    if resume and (Path(out) / "config.json").exists():
        from nbp.io import read_json_object

        saved = read_json_object(Path(out) / "config.json", "the run cannot be resumed").get("train", {})
        tcfg = TrainConfig.from_dict(saved)
    if tcfg.accum_steps < world:
        idle = world - tcfg.accum_steps
        raise NbpError(f"{world} processes but train.accum_steps {tcfg.accum_steps}: an optimiser step is "
                       f"accum_steps passes of batch_size samples, one pass a process, so {idle} would idle; "
                       f"start a run with --set train.accum_steps={world} (and batch_size x accum_steps the "
                       "global batch you want), or use fewer processes")


def _follow_main(ranks: Ranks, fn, run: Run, learner: Learner, memory: ReplayMemory) -> None:
    """``fn`` on rank 0 (collection, validation); the others wait, then take its state, learning
    rates and scheduler and read the memory it wrote."""
    def done_on_main():
        fn()
        return run.state, learner.sched.state_dict(), [g["lr"] for g in learner.opt.param_groups]

    shared = ranks.from_main(done_on_main)
    if ranks.main:
        return
    state, sched, lrs = shared
    run.state.clear()
    run.state.update(state)
    learner.sched.load_state_dict(sched)
    for g, lr in zip(learner.opt.param_groups, lrs):
        g["lr"] = lr
    memory.reload()


def collect(run: Run, memory: ReplayMemory, n: int, progress: bool) -> None:
    """Step 1: the iteration's trajectories (those not committed yet), each a shard of the memory;
    after the first iteration, the validation samples are held out."""
    tcfg, out, state = run.tcfg, run.out, run.state
    t0 = time.perf_counter()
    easy = n <= tcfg.easy_iterations
    s_n = tcfg.trajectories_first if easy else tcfg.trajectories
    oracle = tcfg.value_labels == "oracle"
    if oracle:
        (out / "views").mkdir(exist_ok=True)
    tasks = []
    for si, scene in enumerate(run.scenes):
        for s in range(s_n):
            name = f"it{n:03d}_sc{si:04d}_tr{s:02d}"
            if not memory.has(name):
                tasks.append({"name": name, "scene": str(scene), "checkpoint": str(out / f"model_iter{n - 1}.pt"),
                              "seed": int(np.random.SeedSequence([tcfg.seed, n, si, s]).generate_state(1)[0]),
                              "iteration": n, "trajectory": s, "tcfg": tcfg.to_dict(), "sim": run.sim.to_dict(),
                              # the scene's oracle view sets, rendered once for the whole run
                              "views_cache": str(out / "views" / f"sc{si:04d}.npz") if oracle else None})
    min_step = tcfg.easy_skip_steps if easy else 0
    bar = progress_bar(total=len(tasks), desc=f"iter {n} collect", unit="traj", disable=not progress)
    with contextlib.closing(_run_tasks(tasks, tcfg.workers, run.sim)) as results:  # closed: workers stop now
        for result in results:
            t = result["task"]
            memory.commit(result["name"], result["arrays"], n, t["scene"], t["trajectory"], min_step,
                          extra={"final_coverage": result["stats"]["final_coverage"],
                                 "seconds": round(result["stats"]["seconds"], 2)})
            bar.update(1)
            bar.set_postfix(coverage=f"{result['stats']['final_coverage']:.3f}")
    bar.close()
    if n == 1 and not memory.index["val"]:
        rows = memory.rows({1}, exclude_val=False)
        rng = np.random.default_rng([tcfg.seed, 0])
        if len(rows) < 2:
            raise NbpError(f"iteration 1 collected {len(rows)} sample(s): too few to hold some out for "
                           "validation (more scenes, trajectories_first or episode_steps)")
        # at most a fifth of them, at least one: a run is never validated on nothing
        pick = rng.choice(len(rows), min(tcfg.val_samples, max(1, len(rows) // 5)), replace=False)
        val: dict[str, list[int]] = {}
        for i in pick:
            val.setdefault(rows[i][0], []).append(rows[i][1])
        memory.set_validation(val)
    timing = state.setdefault("timing", {})
    timing[f"collect_{n}"] = timing.get(f"collect_{n}", 0.0) + time.perf_counter() - t0


def optimise(run: Run, memory: ReplayMemory, learner: Learner, mcfg: ModelConfig, n: int, device,
             progress: bool, ranks: Ranks | None = None) -> None:
    """Step 2: ``epochs`` passes over the iteration's training rows (:func:`training_rows`), in an
    order that is a pure function of the seed, saved every ``save_every`` optimiser steps. With
    several ``ranks``, pass ``j`` of a step runs on rank ``j % world`` and one all-reduce a step
    sums what they did (:mod:`nbp.train.distributed`)."""
    tcfg, state = run.tcfg, run.state
    ranks = ranks or Ranks(device=device)
    model, loss_fn, opt = learner.model, learner.loss_fn, learner.opt
    params = [p for g in opt.param_groups for p in g["params"]]
    t0 = time.perf_counter()
    if tcfg.threads > 0:  # collection in this process (numba's OpenMP layer) can change it
        torch.set_num_threads(tcfg.threads)
    bf16 = use_bf16(tcfg.autocast, device)
    new, replay = training_rows(memory, n, tcfg)
    data = memory.gather(new + replay)
    n_train = len(new) + len(replay)
    eff = tcfg.effective_batch
    steps_per_epoch = max(1, math.ceil(n_train / eff))
    pending: list[dict] = []
    # the iteration's running sums travel with the state: a resumed iteration logs the same means
    if state["epoch"] == 0 and state["opt_step"] == 0 or "train_sums" not in state:
        state["train_sums"] = {"loss": 0.0, "mse": 0.0, "bce": 0.0, "k": 0}
    sums = state["train_sums"]
    bar = progress_bar(total=steps_per_epoch * tcfg.epochs, initial=state["epoch"] * steps_per_epoch + state["opt_step"],
                       desc=f"iter {n} train", unit="step", disable=not progress)
    model.train()
    while state["epoch"] < tcfg.epochs:
        order = np.random.default_rng([tcfg.seed, n, 2, state["epoch"]]).permutation(n_train)
        while state["opt_step"] < steps_per_epoch:
            chunk = order[state["opt_step"] * eff:(state["opt_step"] + 1) * eff]
            opt.zero_grad(set_to_none=True)
            parts_sum = {"loss": 0.0, "mse": 0.0, "bce": 0.0}
            starts = range(0, len(chunk), tcfg.batch_size)
            bn = BatchNormSteps.of(model, len(starts), ranks)
            for j, a in enumerate(starts):
                if j % ranks.world != ranks.rank:  # another rank's pass
                    continue
                idx = chunk[a:a + tcfg.batch_size]
                x, vt, vm, ot = to_batch(data, idx, mcfg, device)
                if bn is not None:
                    bn.before()
                with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                    v, o = model(x)
                if bn is not None:
                    bn.after(j)
                total, parts = loss_fn(v.float(), o.float(), vt, vm, ot)  # the loss in float32
                w = len(idx) / len(chunk)  # the pass's share of the global batch, on any number of ranks
                (total * w).backward()
                parts_sum["loss"] += float(total.detach()) * w
                parts_sum["mse"] += parts["mse"] * w
                parts_sum["bce"] += parts["bce"] * w
            ranks.reduce_step(params, parts_sum, bn)
            opt.step()
            state["opt_step"] += 1
            for k in ("loss", "mse", "bce"):
                sums[k] += parts_sum[k]
            sums["k"] += 1
            pending.append({"iteration": n, "epoch": state["epoch"], "opt_step": state["opt_step"],
                            "lr": opt.param_groups[0]["lr"], **parts_sum})
            bar.update(1)
            bar.set_postfix(loss=f"{parts_sum['loss']:.3f}")
            if state["opt_step"] % tcfg.save_every == 0:
                learner.save(run, pending)
        state.update(epoch=state["epoch"] + 1, opt_step=0)
        learner.save(run, pending)
    bar.close()
    timing = state.setdefault("timing", {})
    timing[f"train_{n}"] = timing.get(f"train_{n}", 0.0) + time.perf_counter() - t0
    k = max(sums["k"], 1)
    state["train_summary"] = {"loss": sums["loss"] / k, "mse": sums["mse"] / k, "bce": sums["bce"] / k,
                              "new": len(new), "replay": len(replay)}


def validate(run: Run, memory: ReplayMemory, learner: Learner, mcfg: ModelConfig, n: int, device) -> None:
    """Step 3: the validation loss steps the scheduler and early stopping; the iteration's model is
    saved with its calibrated obstacle threshold (and as ``best.pt`` when its loss is the lowest);
    with selection scenes it explores them (``best_explore.pt``); the iteration's log row."""
    from nbp.train.calibration import validation_threshold

    tcfg, out, state = run.tcfg, run.out, run.state
    model, loss_fn, opt = learner.model, learner.loss_fn, learner.opt
    val = evaluate(model, loss_fn, memory.gather(memory.val_rows()), mcfg, tcfg.batch_size, device)
    learner.sched.step(val["loss"])
    improved = state["best_val"] is None or val["loss"] < state["best_val"]
    meta = {"iteration": n, "val": val, "config": run.config["train"]}
    try:  # the obstacle threshold of best IoU on the validation samples travels with the weights
        meta["obstacle_threshold"] = float(validation_threshold(model, out / "memory")[0])
        meta["obstacle_threshold_source"] = "best IoU on the run's validation samples"
    except NbpError:
        pass
    save_checkpoint(out / f"model_iter{n}.pt", model, loss_fn, meta=meta)
    if improved:
        state["best_val"] = val["loss"]
        state["bad_iterations"] = 0
        save_checkpoint(out / "best.pt", model, loss_fn, meta=meta)
    else:
        state["bad_iterations"] += 1
    sel = {}
    if tcfg.select_scenes:
        t0 = time.perf_counter()
        sel = exploration_score(out / f"model_iter{n}.pt", tcfg.select_scenes, tcfg.select_trajectories,
                                tcfg.select_seed, out / "select" / f"it{n:03d}", run.select_sim, tcfg.workers,
                                policy=tcfg.select_policy)
        sel["seconds"] = round(time.perf_counter() - t0, 1)
        best = state.get("best_select")
        if best is None or (sel["coverage"], sel["auc"]) > (best["coverage"], best["auc"]):
            state["best_select"] = {"iteration": n, **sel}
            save_checkpoint(out / "best_explore.pt", model, loss_fn, meta={**meta, "select": sel})
    cov = [s["final_coverage"] for s in memory.index["shards"] if s["iteration"] == n and "final_coverage" in s]
    ts, timing = state.get("train_summary", {}), state.get("timing", {})
    run.append_log({
        "iteration": n, "new_samples": ts.get("new"), "replay_samples": ts.get("replay"),
        "opt_steps": max(1, math.ceil((ts.get("new", 0) + ts.get("replay", 0)) / tcfg.effective_batch)) * tcfg.epochs,
        "train_loss": ts.get("loss"), "train_mse": ts.get("mse"), "train_bce": ts.get("bce"),
        "val_loss": val["loss"], "val_mse": val["mse"], "val_bce": val["bce"], "val_contrast": val["contrast"],
        "val_obstacle_acc": val["obstacle_acc"], "lr": opt.param_groups[0]["lr"],
        "sigma1": float(torch.exp(loss_fn.log_sigma1.detach())), "sigma2": float(torch.exp(loss_fn.log_sigma2.detach())),
        "collect_coverage_mean": float(np.mean(cov)) if cov else None,
        "collect_coverage_std": float(np.std(cov)) if cov else None,
        "collect_seconds": round(timing.get(f"collect_{n}", 0.0), 1),
        "train_seconds": round(timing.get(f"train_{n}", 0.0), 1),
        "memory_samples": len(memory), "memory_bytes": memory.bytes_on_disk(),
        "select_coverage": sel.get("coverage"), "select_auc": sel.get("auc"), "select_seconds": sel.get("seconds")})


def exploration_score(checkpoint: Path, scenes, trajectories: int, seed: int, out: Path, sim: SimConfig,
                      workers: int, policy: str = "nbp") -> dict:
    """Mean final coverage and AUC of the learned ``policy`` with ``checkpoint`` over ``scenes`` x
    ``trajectories`` start poses (seed ``seed``), its episodes kept in the results folder ``out``
    (a killed selection resumes; episodes of another checkpoint content there are redone), with a
    ``config.json`` as ``nbp evaluate`` writes one, so that ``nbp compare`` pairs it with other folders."""
    from nbp.eval.benchmark import evaluate as run_benchmark
    from nbp.eval.run import results_config
    from nbp.io import write_json

    paths = [Path(p) for p in scenes]
    root = Path(os.path.commonpath([str(p) for p in paths])) if len(paths) > 1 else paths[0].parent
    results = run_benchmark(paths, root, [policy], trajectories, seed, out, sim, workers=max(1, workers),
                            policy_kwargs={policy: {"checkpoint": str(checkpoint)}}, progress=False, on_change="redo")
    config = results_config(sim, root, None, [policy], trajectories, seed, str(checkpoint))
    write_json(Path(out) / "config.json", {**config, "select_scenes": [str(p) for p in paths]})
    return {"coverage": float(np.mean([r["final_coverage"] for r in results])),
            "auc": float(np.mean([r["auc"] for r in results])), "episodes": len(results)}


def _run_tasks(tasks: list[dict], workers: int, sim: SimConfig):
    """Yield collection results, in the main process (``workers == 0``) or in a pool."""
    if not tasks:
        return
    if workers <= 0:
        collection.worker_init(sim.to_dict(), threads=torch.get_num_threads())
        for t in tasks:
            yield collection.run_task(t)
        return
    from nbp.workers import ordered_map

    # spawned (no forked copies of torch / numba / OpenMP state), in task order: the memory's shard
    # order, and with it the validation pick and the replay draws, must not depend on timing
    yield from ordered_map(collection.run_task, tasks, workers, collection.worker_init, (sim.to_dict(), 1),
                           what="collection")
