"""Online training of the next-best-path model (Algorithm 1), readable top to bottom.

Each iteration ``n = 1 .. N``:

1. collect: every training scene, ``S_n`` trajectories with the model of the previous iteration
   in explore mode (worker processes); each trajectory is committed to the replay memory as one
   shard. The first ``N_e`` iterations keep only samples from step ``easy_skip_steps`` on.
   After the first collection, ``val_samples`` random samples are held out for validation.
2. train: the iteration's new samples plus as many old ones drawn from the memory (1:1), ``E``
   epochs of AdamW with gradient accumulation to ``batch_size * accum_steps``.
3. validate: the loss on the held-out samples; ReduceLROnPlateau (x ``lr_factor``) and early
   stopping on it. The model is saved as ``model_iter<n>.pt`` (and ``best.pt``). With
   ``select_scenes``, the model then explores those validation scenes (episodes in
   ``select/it<n>/``, a results folder of ``nbp evaluate``); the iteration of highest mean final
   coverage is ``best_explore.pt``, and it, not ``best.pt``, becomes ``final.pt``.

Everything lives in the run folder; ``state.json`` says where the run stands. Killed at any
point and started again with ``resume=True``, the run redoes only the unfinished trajectory
shards and continues training from the last saved optimiser step: the memory's shards are
committed once, the per-iteration training order is a pure function of the seed, so no sample
is lost or seen twice.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from nbp.config import SimConfig, parse_overrides
from nbp.errors import NbpError
from nbp.model.checkpoint import resolve_device, save_checkpoint
from nbp.io import atomic_write_bytes, atomic_write_text, atomic_write_torch, read_json_object
from nbp.model.config import ModelConfig, TrainConfig, replace
from nbp.model.loss import UncertaintyLoss
from nbp.model.network import NbpNet
from nbp.progress import progress_bar
from nbp.train import collect
from nbp.train.augment import N_TRANSFORMS, augment_batch, heading_permutation
from nbp.train.labels import dense_value_target
from nbp.train.memory import ReplayMemory

ITER_COLUMNS = ["iteration", "new_samples", "replay_samples", "opt_steps", "train_loss", "train_mse", "train_bce",
                "val_loss", "val_mse", "val_bce", "val_obstacle_acc", "lr", "sigma1", "sigma2",
                "collect_coverage_mean", "collect_coverage_std", "collect_seconds", "train_seconds", "memory_samples",
                "memory_bytes", "select_coverage", "select_auc", "select_seconds"]
STEP_COLUMNS = ["iteration", "epoch", "opt_step", "loss", "mse", "bce", "lr"]


#: Training settings a resumed run may change: they decide when it stops and how it runs, not what
#: the iterations already done contain.
RESUME_CHANGEABLE = {"iterations", "early_stop_patience", "workers", "threads", "save_every"}


def _trained_settings(model_config: dict) -> dict:
    """A model config dict without the settings used only when deciding (they may change on resume)."""
    return {k: v for k, v in model_config.items() if k not in ModelConfig.INFERENCE_ONLY}


def read_init_checkpoint(path: str | Path, mcfg: ModelConfig) -> tuple[dict, dict]:
    """``(model state, loss state)`` of checkpoint ``path`` (``TrainConfig.init_checkpoint``); its
    trained settings must be those of ``mcfg``, or a one-line error."""
    from nbp.model.checkpoint import load_checkpoint

    init, payload = load_checkpoint(path, preset=mcfg.preset, device="cpu")
    if _trained_settings(init.cfg.to_dict()) != _trained_settings(mcfg.to_dict()):
        raise NbpError(f"init checkpoint {path} was trained with another model config than this run's")
    return init.state_dict(), payload.get("loss_state") or {}


def _write_json(path: Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1))  # a full disk: one line naming the file, no temporary left


def _read_json(path: Path) -> dict:
    return read_json_object(path, "the run cannot be resumed")


def _append_csv(path: Path, columns: list[str], rows: list[dict]) -> None:
    new = not path.exists()
    try:  # a torn last row is trimmed on resume (_step_done)
        with path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerows(rows)
    except OSError as exc:
        raise NbpError(f"cannot write {path}: {exc.strerror or exc}") from None


def _trim_csv(path: Path, keep) -> None:
    if not path.exists():
        return
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        columns, rows = reader.fieldnames, list(reader)
    kept = [r for r in rows if keep(r)]
    if len(kept) != len(rows):
        text = io.StringIO(newline="")
        w = csv.DictWriter(text, fieldnames=columns)
        w.writeheader()
        w.writerows(kept)
        atomic_write_text(path, text.getvalue())


def _step_done(row: dict, state: dict) -> bool:
    """Whether a ``steps.csv`` row is covered by the saved ``state`` (a torn last row is not)."""
    try:
        it, ep, st = int(row["iteration"]), int(row["epoch"]), int(row["opt_step"])
    except (TypeError, ValueError):
        return False
    n = state["iteration"]
    if it != n:
        return it < n
    if state["phase"] == "collect":
        return False
    if state["phase"] == "validate":
        return True
    return ep < state["epoch"] or (ep == state["epoch"] and st <= state["opt_step"])


def to_batch(data: dict, idx: np.ndarray, cfg: ModelConfig, device) -> tuple[torch.Tensor, ...]:
    """Tensors of samples ``idx`` of gathered memory ``data``: inputs ``(B, K+1, S, S)``, value
    target and mask ``(B, N_c, V, V)``, obstacle target ``(B, O, O)``."""
    x = torch.from_numpy(data["inputs"][idx].astype(np.float32))
    tm = [dense_value_target(data["labels"][i], cfg.n_headings, cfg.value_size) for i in idx]
    vt = torch.from_numpy(np.stack([t for t, _ in tm]))
    vm = torch.from_numpy(np.stack([m for _, m in tm]))
    ot = torch.from_numpy(data["obstacle"][idx].astype(np.float32))
    return x.to(device), vt.to(device), vm.to(device), ot.to(device)


def obstacle_weights(x: torch.Tensor, cfg: ModelConfig, tcfg: TrainConfig | None) -> torch.Tensor | None:
    """``(B, O, O)`` weights of the obstacle BCE (``TrainConfig.obstacle_focus``) for inputs ``x``
    ``(B, K+1, S, S)``: ``obstacle_focus`` on cells with no observed point in any slice and within
    ``obstacle_focus_radius`` m of the agent (the cells planning takes from the prediction), 1
    elsewhere. ``None`` when the focus is 1 (plain BCE)."""
    if tcfg is None or tcfg.obstacle_focus == 1.0:
        return None
    size = cfg.obstacle_size
    unseen = (x[:, :cfg.n_slices].sum(dim=1, keepdim=True) == 0).float()
    if unseen.shape[-1] != size:
        unseen = torch.nn.functional.interpolate(unseen, size=(size, size), mode="nearest")
    c = (torch.arange(size, device=x.device, dtype=torch.float32) + 0.5) * (cfg.extent / size) - 0.5 * cfg.extent
    near = (c[:, None] ** 2 + c[None, :] ** 2) <= tcfg.obstacle_focus_radius ** 2
    return 1.0 + (tcfg.obstacle_focus - 1.0) * unseen[:, 0] * near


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


def evaluate(model: NbpNet, loss_fn: UncertaintyLoss, data: dict, cfg: ModelConfig, batch: int, device,
             tcfg: TrainConfig | None = None) -> dict:
    """Mean loss parts over a gathered set (eval mode); MSE averaged over labelled cells; the BCE
    weighted as in training when ``tcfg`` is given (:func:`obstacle_weights`)."""
    model.eval()
    n = len(data["step"])
    tot = se = n_lab = bce = correct = cells = 0.0
    with torch.no_grad():
        for a in range(0, n, batch):
            idx = np.arange(a, min(n, a + batch))
            x, vt, vm, ot = to_batch(data, idx, cfg, device)
            v, o = model(x)
            total, parts = loss_fn(v, o, vt, vm, ot, obstacle_weights(x, cfg, tcfg))
            k = len(idx)
            tot += float(total) * k
            bce += parts["bce"] * k
            se += parts["mse"] * parts["n_labels"]
            n_lab += parts["n_labels"]
            correct += float(((o[:, 0] > 0) == (ot > 0.5)).float().sum())
            cells += ot.numel()
    return {"loss": tot / max(n, 1), "mse": se / max(n_lab, 1), "bce": bce / max(n, 1),
            "obstacle_acc": correct / max(cells, 1)}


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


def train(scenes: list[str], out: str | Path, mcfg: ModelConfig, tcfg: TrainConfig, sim: SimConfig,
          resume: bool = False, device: str | None = None, progress: bool = True, max_iterations: int | None = None,
          resume_changes: dict | None = None) -> dict:
    """Run (or resume) online training in ``out``; returns the final state. ``max_iterations``
    stops after that many iterations of this call (for tests and staged runs).

    A resumed run keeps its saved settings; ``resume_changes`` changes those of
    :data:`RESUME_CHANGEABLE` (e.g. ``{"iterations": 30}`` extends a finished run: it continues if
    the new limits let it, with its memory, optimiser and scheduler as they were; an early-stopped run
    given more iterations but no ``early_stop_patience`` above its ``bad_iterations`` is refused)."""
    out = Path(out)
    device = resolve_device(device)
    # Selection episodes run like the benchmark's: the simulator as given, without the collection overrides.
    select_sim = sim.replace(max_steps=tcfg.episode_steps)
    sim = parse_overrides(sim, list(tcfg.sim_overrides)).replace(max_steps=tcfg.episode_steps)
    # absolute: a run resumed from another working directory finds its scenes and checkpoints
    scenes = [str(Path(s).resolve()) for s in scenes]
    tcfg = replace(tcfg, select_scenes=tuple(str(Path(p).resolve()) for p in tcfg.select_scenes),
                   init_checkpoint=str(Path(tcfg.init_checkpoint).resolve()) if tcfg.init_checkpoint else None)
    config = {"model": mcfg.to_dict(), "train": tcfg.to_dict(), "sim": sim.to_dict(), "scenes": scenes}
    if tcfg.select_scenes:
        overlap = set(tcfg.select_scenes) & set(scenes)  # both resolved above
        if overlap:
            raise NbpError(f"{len(overlap)} selection scene(s) are training scenes, e.g. {sorted(overlap)[0]}: "
                           "choose checkpoints on scenes the model never trains on")
        config["select_sim"] = select_sim.to_dict()
    state_path = out / "state.json"
    if state_path.exists() and not resume:
        raise NbpError(f"{out} already holds a training run: pass --resume to continue it or choose another --out")
    if resume and not state_path.exists():
        raise NbpError(f"nothing to resume in {out} (no state.json)")
    init_state = None  # read before anything is written: a bad path leaves no half-made run
    if not (out / "train_state.pt").exists():
        init_cfg = tcfg if not resume else TrainConfig.from_dict(_read_json(out / "config.json")["train"])
        if init_cfg.init_checkpoint:
            init_state = read_init_checkpoint(init_cfg.init_checkpoint, mcfg)
    out.mkdir(parents=True, exist_ok=True)
    if resume:
        saved = _read_json(out / "config.json")
        if _trained_settings(saved["model"]) != _trained_settings(config["model"]):
            raise NbpError(f"{out} was started with another model config (preset {saved['model'].get('preset')})")
        config = saved
        tcfg = TrainConfig.from_dict(saved["train"])
        changes = {k: v for k, v in (resume_changes or {}).items() if getattr(tcfg, k, None) != v}
        state = _read_json(state_path)
        done_iterations = state.get("iteration", 1) - 1
        if "iterations" in changes and changes["iterations"] < done_iterations:
            raise NbpError(f"the run in {out} has done {done_iterations} iterations: --iterations {changes['iterations']} "
                           "would undo nothing; give at least that many (more extends it)")
        bad = sorted(set(changes) - RESUME_CHANGEABLE)
        if bad:
            raise NbpError(f"cannot change {', '.join(bad)} of the run in {out} on resume (only "
                           f"{', '.join(sorted(RESUME_CHANGEABLE))}); start a new run with another --out")
        bad_its = state.get("bad_iterations", 0)
        patience = changes.get("early_stop_patience", tcfg.early_stop_patience)
        # more iterations asked for, none would run: say why before changing anything
        if "iterations" in changes and state.get("done") and done_iterations < changes["iterations"] and (
                bad_its >= patience):
            raise NbpError(f"the run in {out} stopped early after iteration {done_iterations} ({bad_its} iteration(s) "
                           f"without a lower validation loss, early_stop_patience {patience}): --iterations "
                           f"{changes['iterations']} would run nothing; give --train-set early_stop_patience=P with "
                           f"P > {bad_its} to continue it")
        if changes:
            tcfg = replace(tcfg, **changes)
            config["train"] = tcfg.to_dict()
            _write_json(out / "config.json", config)
        sim = SimConfig.from_dict(saved["sim"])
        select_sim = SimConfig.from_dict(saved["select_sim"]) if "select_sim" in saved else None
        scenes = saved["scenes"]
        started = state.get("iteration", 1) > 1 or state.get("phase", "collect") != "collect"
        # after the first collection these are the run: never start them again silently
        for needed in ("train_state.pt", "memory/index.json"):
            if started and not (out / needed).exists():
                raise NbpError(f"{out / needed} is missing: the run cannot be resumed (its state says iteration "
                               f"{state.get('iteration')}, {state.get('phase')}); start a new run with another --out")
    else:
        _write_json(out / "config.json", config)
        state = {"iteration": 1, "phase": "collect", "epoch": 0, "opt_step": 0, "best_val": None,
                 "bad_iterations": 0, "done": False}
        _write_json(state_path, state)
    torch.manual_seed(tcfg.seed)
    if tcfg.threads > 0:
        torch.set_num_threads(tcfg.threads)
    bf16 = use_bf16(tcfg.autocast, device)
    if tcfg.augment == "dihedral":
        heading_permutation(N_TRANSFORMS - 1, mcfg.n_headings)  # fails now, not mid-run, on a heading count it cannot map
    memory = ReplayMemory(out / "memory", {"input_channels": mcfg.in_channels, "input_size": mcfg.input_size,
                                           "value_size": mcfg.value_size, "n_headings": mcfg.n_headings,
                                           "obstacle_size": mcfg.obstacle_size})

    # Model, uncertainty weights, optimiser, scheduler; restored from the last save when resuming.
    model = NbpNet(mcfg).to(device)
    loss_fn = UncertaintyLoss().to(device)
    groups = [{"params": list(model.parameters()) + list(loss_fn.parameters())}]
    if tcfg.loss_weight_lr is not None:  # the uncertainty weights at their own rate, without weight decay
        groups = [{"params": list(model.parameters())},
                  {"params": list(loss_fn.parameters()), "lr": tcfg.loss_weight_lr, "weight_decay": 0.0}]
    opt = torch.optim.AdamW(groups, lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=tcfg.lr_factor,
                                                       patience=tcfg.lr_patience, min_lr=tcfg.min_lr)
    # train_state.pt is the one source of truth: weights, optimiser, scheduler and the loop's
    # position are replaced together (state.json is a readable copy written after it).
    ckpt_state = out / "train_state.pt"
    if init_state is not None and not ckpt_state.exists():
        model.load_state_dict(init_state[0])
        if init_state[1]:
            loss_fn.load_state_dict(init_state[1])
    if ckpt_state.exists():
        try:
            saved = torch.load(ckpt_state, map_location=device, weights_only=True)
        except Exception as exc:  # a truncated or foreign file: torch raises several kinds
            raise NbpError(f"{ckpt_state} is damaged ({type(exc).__name__}); the run cannot be resumed") from None
        model.load_state_dict(saved["model"])
        loss_fn.load_state_dict(saved["loss"])
        opt.load_state_dict(saved["opt"])
        sched.load_state_dict(saved["sched"])
        state = json.loads(saved["state"])
    if resume and state["done"] and state["iteration"] <= tcfg.iterations and (
            state["bad_iterations"] < tcfg.early_stop_patience):
        state["done"] = False  # extended by resume_changes
    if resume:  # drop log rows written after the last save: they are redone
        _trim_csv(out / "steps.csv", lambda r: _step_done(r, state))
        _trim_csv(out / "log.csv", lambda r: int(r["iteration"]) < state["iteration"])
    if not (out / "model_iter0.pt").exists():
        save_checkpoint(out / "model_iter0.pt", model, loss_fn, meta={"iteration": 0})

    def save_state(pending_steps: list[dict]) -> None:
        # The rows first, the commit point second: rows past a save that never happened are trimmed
        # on resume; rows of a save that happened are never lost.
        _append_csv(out / "steps.csv", STEP_COLUMNS, pending_steps)
        pending_steps.clear()
        atomic_write_torch(ckpt_state, {"model": model.state_dict(), "loss": loss_fn.state_dict(),
                                        "opt": opt.state_dict(), "sched": sched.state_dict(),
                                        "state": json.dumps(state)})
        _write_json(state_path, state)

    done_now = 0
    while not state["done"] and state["iteration"] <= tcfg.iterations:
        n = state["iteration"]
        if max_iterations is not None and done_now >= max_iterations:
            break
        easy = n <= tcfg.easy_iterations
        timing = state.setdefault("timing", {})

        # ---- 1. collect trajectories with the model of the previous iteration -----------------
        if state["phase"] == "collect":
            t0 = time.perf_counter()
            s_n = tcfg.trajectories_first if easy else tcfg.trajectories
            tasks = []
            for si, scene in enumerate(scenes):
                for s in range(s_n):
                    name = f"it{n:03d}_sc{si:04d}_tr{s:02d}"
                    if not memory.has(name):
                        tasks.append({"name": name, "scene": str(scene), "checkpoint": str(out / f"model_iter{n - 1}.pt"),
                                      "seed": int(np.random.SeedSequence([tcfg.seed, n, si, s]).generate_state(1)[0]),
                                      "iteration": n, "trajectory": s, "tcfg": tcfg.to_dict(), "sim": sim.to_dict(),
                                      # the scene's oracle view sets, rendered once for the whole run
                                      "views_cache": str(out / "views" / f"sc{si:04d}.npz")
                                      if tcfg.value_labels == "oracle" else None})
            if tcfg.value_labels == "oracle":
                (out / "views").mkdir(exist_ok=True)
            min_step = tcfg.easy_skip_steps if easy else 0
            bar = progress_bar(total=len(tasks), desc=f"iter {n} collect", unit="traj", disable=not progress)
            with contextlib.closing(_run_tasks(tasks, tcfg.workers, sim)) as results:  # closed: workers stop now
                for result in results:
                    t = result["task"]
                    memory.commit(result["name"], result["arrays"], n, t["scene"], t["trajectory"], min_step,
                                  extra={"final_coverage": result["stats"]["final_coverage"],
                                         "seconds": round(result["stats"]["seconds"], 2),
                                         "greedy": result["stats"]["greedy"]})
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
            timing[f"collect_{n}"] = timing.get(f"collect_{n}", 0.0) + time.perf_counter() - t0
            state.update(phase="train", epoch=0, opt_step=0)
            save_state([])

        # ---- 2. train on new + replayed samples ------------------------------------------------
        if state["phase"] == "train":
            t0 = time.perf_counter()
            if tcfg.threads > 0:  # collection in this process (numba's OpenMP layer) can change it
                torch.set_num_threads(tcfg.threads)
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
                    # a pure function of the step, like the order: a resumed run draws the same
                    transforms = np.random.default_rng([tcfg.seed, n, 3, state["epoch"], state["opt_step"]]).integers(
                        0, N_TRANSFORMS, len(chunk)) if tcfg.augment == "dihedral" else None
                    opt.zero_grad(set_to_none=True)
                    parts_sum = {"loss": 0.0, "mse": 0.0, "bce": 0.0}
                    for a in range(0, len(chunk), tcfg.batch_size):
                        idx = chunk[a:a + tcfg.batch_size]
                        x, vt, vm, ot = to_batch(data, idx, mcfg, device)
                        if transforms is not None:
                            x, vt, vm, ot = augment_batch(transforms[a:a + tcfg.batch_size], x, vt, vm, ot)
                        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                            v, o = model(x)
                        # the loss in float32
                        total, parts = loss_fn(v.float(), o.float(), vt, vm, ot, obstacle_weights(x, mcfg, tcfg))
                        (total * (len(idx) / len(chunk))).backward()
                        w = len(idx) / len(chunk)
                        parts_sum["loss"] += float(total.detach()) * w
                        parts_sum["mse"] += parts["mse"] * w
                        parts_sum["bce"] += parts["bce"] * w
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
                        save_state(pending)
                state.update(epoch=state["epoch"] + 1, opt_step=0)
                save_state(pending)
            bar.close()
            timing[f"train_{n}"] = timing.get(f"train_{n}", 0.0) + time.perf_counter() - t0
            k = max(sums["k"], 1)
            state["train_summary"] = {"loss": sums["loss"] / k, "mse": sums["mse"] / k, "bce": sums["bce"] / k,
                                      "new": len(new), "replay": len(replay)}
            state["phase"] = "validate"
            save_state(pending)

        # ---- 3. validate, schedule, stop early -------------------------------------------------
        if state["phase"] == "validate":
            val = evaluate(model, loss_fn, memory.gather(memory.val_rows()), mcfg, tcfg.batch_size, device, tcfg)
            sched.step(val["loss"])
            improved = state["best_val"] is None or val["loss"] < state["best_val"]
            meta = {"iteration": n, "val": val, "config": config["train"]}
            try:  # the obstacle threshold of best IoU on the validation samples travels with the weights
                from nbp.train.calibration import validation_threshold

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
                                        tcfg.select_seed, out / "select" / f"it{n:03d}", select_sim, tcfg.workers)
                sel["seconds"] = round(time.perf_counter() - t0, 1)
                best = state.get("best_select")
                if best is None or (sel["coverage"], sel["auc"]) > (best["coverage"], best["auc"]):
                    state["best_select"] = {"iteration": n, **sel}
                    save_checkpoint(out / "best_explore.pt", model, loss_fn, meta={**meta, "select": sel})
            cov = [s["final_coverage"] for s in memory.index["shards"] if s["iteration"] == n and "final_coverage" in s]
            ts = state.get("train_summary", {})
            _append_csv(out / "log.csv", ITER_COLUMNS, [{
                "iteration": n, "new_samples": ts.get("new"), "replay_samples": ts.get("replay"),
                "opt_steps": max(1, math.ceil((ts.get("new", 0) + ts.get("replay", 0)) / tcfg.effective_batch)) * tcfg.epochs,
                "train_loss": ts.get("loss"), "train_mse": ts.get("mse"), "train_bce": ts.get("bce"),
                "val_loss": val["loss"], "val_mse": val["mse"], "val_bce": val["bce"],
                "val_obstacle_acc": val["obstacle_acc"], "lr": opt.param_groups[0]["lr"],
                "sigma1": float(torch.exp(loss_fn.log_sigma1.detach())),
                "sigma2": float(torch.exp(loss_fn.log_sigma2.detach())),
                "collect_coverage_mean": float(np.mean(cov)) if cov else None,
                "collect_coverage_std": float(np.std(cov)) if cov else None,
                "collect_seconds": round(timing.get(f"collect_{n}", 0.0), 1),
                "train_seconds": round(timing.get(f"train_{n}", 0.0), 1),
                "memory_samples": len(memory), "memory_bytes": memory.bytes_on_disk(),
                "select_coverage": sel.get("coverage"), "select_auc": sel.get("auc"),
                "select_seconds": sel.get("seconds")}])
            _plot(out)
            stop = state["bad_iterations"] >= tcfg.early_stop_patience
            state.update(iteration=n + 1, phase="collect", epoch=0, opt_step=0, done=stop or n >= tcfg.iterations)
            save_state([])
            done_now += 1
    if state["done"]:
        best = out / ("best_explore.pt" if (out / "best_explore.pt").exists() else "best.pt")
        if best.exists():
            atomic_write_bytes(out / "final.pt", best.read_bytes())  # a kill never leaves half a model
    return state


def exploration_score(checkpoint: Path, scenes, trajectories: int, seed: int, out: Path, sim: SimConfig,
                      workers: int) -> dict:
    """Mean final coverage and AUC of the ``nbp`` policy with ``checkpoint`` over ``scenes`` x
    ``trajectories`` start poses (seed ``seed``), its episodes kept in the results folder ``out``
    (a killed selection resumes; episodes of another checkpoint content there are redone)."""
    from nbp.eval.benchmark import evaluate as run_benchmark

    paths = [Path(p) for p in scenes]
    root = Path(os.path.commonpath([str(p) for p in paths])) if len(paths) > 1 else paths[0].parent
    results = run_benchmark(paths, root, ["nbp"], trajectories, seed, out, sim, workers=max(1, workers),
                            policy_kwargs={"nbp": {"checkpoint": str(checkpoint)}}, progress=False, on_change="redo")
    return {"coverage": float(np.mean([r["final_coverage"] for r in results])),
            "auc": float(np.mean([r["auc"] for r in results])), "episodes": len(results)}


def _run_tasks(tasks: list[dict], workers: int, sim: SimConfig):
    """Yield collection results, in the main process (``workers == 0``) or in a pool."""
    if not tasks:
        return
    if workers <= 0:
        collect.worker_init(sim.to_dict(), threads=torch.get_num_threads())
        for t in tasks:
            yield collect.run_task(t)
        return
    from nbp.workers import ordered_map

    # spawned (no forked copies of torch / numba / OpenMP state), in task order: the memory's shard
    # order, and with it the validation pick and the replay draws, must not depend on timing
    yield from ordered_map(collect.run_task, tasks, workers, collect.worker_init, (sim.to_dict(), 1),
                           what="collection")


def _plot(out: Path) -> None:
    """``training.png``: losses per optimiser step, validation loss, and the final coverage per
    iteration while collecting (and on the selection scenes, with ``select_scenes``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    try:
        with (out / "log.csv").open() as f:
            it = list(csv.DictReader(f))
        with (out / "steps.csv").open() as f:
            st = list(csv.DictReader(f))
    except OSError:
        return
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    ax[0].plot([float(r["loss"]) for r in st], lw=0.8)
    ax[0].set(title="training loss (Eq. 3) per optimiser step", xlabel="step")
    x = [int(r["iteration"]) for r in it]
    ax[1].plot(x, [float(r["val_loss"]) for r in it], "o-", label="val loss")
    ax[1].plot(x, [float(r["train_loss"]) if r["train_loss"] else np.nan for r in it], "s--", label="train loss")
    ax[1].set(title="loss per iteration", xlabel="iteration")
    ax[1].legend()
    ax[2].plot(x, [float(r["collect_coverage_mean"]) if r["collect_coverage_mean"] else np.nan for r in it], "o-",
               label="collecting (training scenes)")
    sel = [float(r["select_coverage"]) if r.get("select_coverage") else np.nan for r in it]
    if not np.all(np.isnan(sel)):
        ax[2].plot(x, sel, "s-", label="inference (selection scenes)")
    ax[2].set(title="final coverage per iteration", xlabel="iteration", ylim=(0, 1))
    ax[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "training.png", dpi=90)
    plt.close(fig)
