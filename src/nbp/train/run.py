"""The run folder of a training run: its settings, where it stands, and its logs.

``config.json`` holds every setting (model, training, simulator, scenes); ``state.json`` the
iteration, phase (collect / train / validate), epoch and optimiser step, best validation loss and
the iterations without improvement (a readable copy of what ``train_state.pt`` holds with the
weights); ``log.csv`` a row per iteration, ``steps.csv`` a row per optimiser step, ``training.png``
their curves. :func:`open_run` checks a new or resumed run before anything is written.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nbp.config import SimConfig, parse_overrides
from nbp.errors import NbpError
from nbp.io import atomic_write_text, read_json_object
from nbp.model.config import ModelConfig, TrainConfig, check_labels, replace

ITER_COLUMNS = ["iteration", "new_samples", "replay_samples", "opt_steps", "train_loss", "train_mse", "train_bce",
                "val_loss", "val_mse", "val_bce", "val_obstacle_acc", "lr", "sigma1", "sigma2",
                "collect_coverage_mean", "collect_coverage_std", "collect_seconds", "train_seconds", "memory_samples",
                "memory_bytes", "select_coverage", "select_auc", "select_seconds", "val_contrast"]
STEP_COLUMNS = ["iteration", "epoch", "opt_step", "loss", "mse", "bce", "lr"]

#: Training settings a resumed run may change: they decide when it stops and how it runs, not what
#: the iterations already done contain.
RESUME_CHANGEABLE = {"iterations", "early_stop_patience", "workers", "threads", "save_every"}


def _trained_settings(model_config: dict) -> dict:
    """A model config dict without the settings used only when deciding (they may change on resume)."""
    return {k: v for k, v in model_config.items() if k not in ModelConfig.INFERENCE_ONLY}


def _model_dict(saved: dict) -> dict:
    """A saved model config with the settings it predates at their defaults (as it is if it does not parse)."""
    try:
        return ModelConfig.from_dict(saved).to_dict()
    except (NbpError, TypeError, ValueError):
        return saved


def read_init_checkpoint(path: str | Path, mcfg: ModelConfig) -> tuple[tuple[dict, dict], dict]:
    """``((model state, loss state), compute)`` of checkpoint ``path`` (``TrainConfig.init_checkpoint``): its
    trained settings must be those of ``mcfg``, or a one-line error. ``compute`` is what its meta says it
    cost (``wall_hours``, ``selection``), recorded in the run's ``state.json`` when the run begins, so that
    the run's compute stays right if the file is replaced later (by a shipment of this very run)."""
    from nbp.model.checkpoint import load_checkpoint

    init, payload = load_checkpoint(path, preset=mcfg.preset, device="cpu")
    if _trained_settings(init.cfg.to_dict()) != _trained_settings(mcfg.to_dict()):
        raise NbpError(f"init checkpoint {path} was trained with another model config than this run's")
    meta = payload.get("meta") or {}
    compute = {"checkpoint": Path(path).name, "wall_hours": meta.get("wall_hours"), "selection": meta.get("selection")}
    return (init.state_dict(), payload.get("loss_state") or {}), compute


def _write_json(path: Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1))  # a full disk: one line naming the file, no temporary left


def _read_json(path: Path) -> dict:
    return read_json_object(path, "the run cannot be resumed")


def _append_csv(path: Path, columns: list[str], rows: list[dict]) -> None:
    new = not path.exists()
    if not new:  # a log begun before a column was added keeps its own columns
        with path.open(newline="") as f:
            header = next(csv.reader(f), None)
        columns = header or columns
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


@dataclass
class Run:
    """A training run's folder and settings, as :func:`open_run` checked them: ``config`` (the JSON of
    ``config.json``), the training config, the collection simulator (``sim``, with the collection's
    overrides), the selection simulator (``select_sim``), the absolute scene paths, the ``state``
    dict of ``state.json``, and ``init_state`` (the weights of ``init_checkpoint`` for a new run)."""

    out: Path
    config: dict
    tcfg: TrainConfig
    sim: SimConfig
    select_sim: SimConfig | None
    scenes: list[str]
    state: dict
    init_state: tuple[dict, dict] | None

    def write_state(self) -> None:
        _write_json(self.out / "state.json", self.state)

    def append_steps(self, rows: list[dict]) -> None:
        _append_csv(self.out / "steps.csv", STEP_COLUMNS, rows)

    def append_log(self, row: dict) -> None:
        _append_csv(self.out / "log.csv", ITER_COLUMNS, [row])
        plot_run(self.out)

    def trim_logs(self) -> None:
        """Drop the log rows written after the last save (a killed run redoes them)."""
        _trim_csv(self.out / "steps.csv", lambda r: _step_done(r, self.state))
        _trim_csv(self.out / "log.csv", lambda r: int(r["iteration"]) < self.state["iteration"])


def open_run(out: str | Path, scenes: list[str], mcfg: ModelConfig, tcfg: TrainConfig, sim: SimConfig,
             resume: bool = False, resume_changes: dict | None = None) -> Run:
    """Check and open the run folder ``out``: a new run writes ``config.json`` and ``state.json``;
    a resumed one keeps its saved settings (``resume_changes`` changes those of
    :data:`RESUME_CHANGEABLE`) and must find what it needs to go on. Every refusal is one line,
    before anything is written."""
    out = Path(out)
    if not resume:  # a resumed run goes on with its saved settings, which were checked when it started
        check_labels(mcfg, tcfg)
    # Selection episodes run like the benchmark's: the simulator as given, without the collection overrides.
    select_sim = sim.replace(max_steps=tcfg.select_steps or tcfg.episode_steps)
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
    init_state = init_compute = None  # read before anything is written: a bad path leaves no half-made run
    if not (out / "train_state.pt").exists():
        init_cfg = tcfg if not resume else TrainConfig.from_dict(_read_json(out / "config.json")["train"])
        if init_cfg.init_checkpoint:
            init_state, init_compute = read_init_checkpoint(init_cfg.init_checkpoint, mcfg)
    out.mkdir(parents=True, exist_ok=True)
    if resume:
        saved = _read_json(out / "config.json")
        # read through ModelConfig: a run saved before a model setting existed has it at its default
        if _trained_settings(_model_dict(saved["model"])) != _trained_settings(config["model"]):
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
                           f"{changes['iterations']} would run nothing; give --set train.early_stop_patience=P with "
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
        if init_compute:
            state["init"] = init_compute
        _write_json(state_path, state)
    return Run(out, config, tcfg, sim, select_sim, scenes, state, init_state)


def plot_run(out: Path) -> None:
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
