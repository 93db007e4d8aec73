"""Where the training's time goes: optimisation samples/s per model size, collection steps/s with
each value-label source, and (with --run) the per-iteration breakdown of a training run.

    .venv/bin/python bench/train_speed.py [--threads 2] [--batch 32] [--models cpu,cpu8]
        [--collect] [--scene DIR] [--run runs/train-simple]

Models: ``cpu`` (the preset, 16-...-256 channels), ``cpu8`` (8-...-128), ``cpu-o64`` (obstacle map
64 x 64), ``small64`` (input 64 x 64, 16-...-128); one forward + backward + AdamW step of a random
batch, median of 3 after a warm-up, float32 (bf16 where the CPU has AMX, as training does).
Collection: one 100-step trajectory of an untrained model with the cpu preset's collection
simulator on a scene (default: the built-in demo scene), with the paper's path labels and with the
oracle's labels (view sets rendered at stride 4, then the true value map at every step).
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import numpy as np
import torch

from nbp.config import parse_overrides, sim_preset
from nbp.model.config import ModelConfig, preset, replace
from nbp.model.loss import UncertaintyLoss
from nbp.model.network import NbpNet, count_parameters

MODELS = {
    "cpu": {},
    "cpu8": {"channels": (8, 16, 32, 64, 128)},
    "cpu-o64": {"obstacle_size": 64},
    "small64": {"input_size": 64, "channels": (16, 32, 64, 128), "value_size": 32, "obstacle_size": 64},
}


def optimisation(name: str, batch: int, bf16: bool) -> dict:
    cfg = replace(ModelConfig(), **MODELS[name])
    model, loss_fn = NbpNet(cfg), UncertaintyLoss()
    opt = torch.optim.AdamW(list(model.parameters()) + list(loss_fn.parameters()), lr=1e-3)
    x = torch.rand(batch, cfg.in_channels, cfg.input_size, cfg.input_size) * 3
    vt = torch.rand(batch, cfg.n_headings, cfg.value_size, cfg.value_size) * 10
    vm = torch.rand_like(vt) > 0.3
    ot = (torch.rand(batch, cfg.obstacle_size, cfg.obstacle_size) > 0.5).float()
    times = []
    for _ in range(4):
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            v, o = model(x)
        total, _ = loss_fn(v.float(), o.float(), vt, vm, ot)
        opt.zero_grad()
        total.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    model.eval()
    with torch.no_grad():
        t0 = time.perf_counter()
        for _ in range(3):
            model.predict(x[:1])
        infer = (time.perf_counter() - t0) / 3
    step = float(np.median(times[1:]))
    return {"model": name, "parameters_M": count_parameters(model) / 1e6, "samples_per_s": batch / step,
            "ms_per_sample": 1000 * step / batch, "decision_forward_ms": 1000 * infer}


def collection(scene_dir: str | None) -> list[dict]:
    from nbp.oracle.views import LatticeViews
    from nbp.scenes.builtin import rooms_mesh
    from nbp.scenes.scene import build_scene, load_scene
    from nbp.sim.env import ExplorationEnv
    from nbp.train.collect import collect_trajectory, lattice_start

    mcfg, tcfg = preset("cpu")
    sim = parse_overrides(sim_preset("aimdoom"), list(tcfg.sim_overrides)).replace(max_steps=tcfg.episode_steps)
    if scene_dir:
        scene = load_scene(scene_dir, sim.agent, sim.coverage)
    else:
        mesh, meta = rooms_mesh("demo")
        scene = build_scene(mesh, sim.agent, sim.coverage, meta=meta, name="demo")
    env = ExplorationEnv(scene, sim)
    model = NbpNet(mcfg).eval()
    rows = []
    for labels in ("paths", "oracle"):
        rng = np.random.default_rng(0)
        start = lattice_start(scene, rng, sim.agent.n_headings, sim.agent.move_step)
        views = None
        t0 = time.perf_counter()
        if labels == "oracle":
            views = LatticeViews(scene, sim, start.xz, stride=tcfg.oracle_stride, max_points=len(scene.gt_points),
                                 raycaster=env.raycaster)
        t1 = time.perf_counter()
        samples, stats = collect_trajectory(env, model, mcfg, replace(tcfg, value_labels=labels), start, rng,
                                            "cpu", views)
        t2 = time.perf_counter()
        n_labels = float(np.mean([len(f) for f, _ in samples["labels"]]))
        rows.append({"labels": labels, "steps": stats["steps"], "seconds": t2 - t0,
                     "steps_per_s": stats["steps"] / (t2 - t0), "label_seconds": stats["label_seconds"],
                     "model_seconds": stats["model_seconds"], "views_rendered": views.rendered if views else 0,
                     "views_seconds_first_visit": t1 - t0 + (stats["label_seconds"] if views else 0.0),
                     "labels_per_sample": n_labels})
    return rows


def run_breakdown(run: Path) -> list[dict]:
    with (run / "log.csv").open() as f:
        rows = list(csv.DictReader(f))
    out = []
    for r in rows:
        c, t = float(r["collect_seconds"] or 0), float(r["train_seconds"] or 0)
        s = float(r["select_seconds"] or 0) if r.get("select_seconds") else 0.0
        n = int(r["new_samples"] or 0) + int(r["replay_samples"] or 0)
        out.append({"iteration": int(r["iteration"]), "collect_s": c, "train_s": t, "select_s": s,
                    "train_samples": n, "train_samples_per_s": n / t if t else None})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--models", default="cpu,cpu8,cpu-o64,small64")
    ap.add_argument("--collect", action="store_true")
    ap.add_argument("--scene", default=None)
    ap.add_argument("--run", default=None, help="a training run folder: its per-iteration time breakdown")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    from nbp.train.loop import use_bf16

    bf16 = use_bf16("auto", torch.device("cpu"))
    report = {"threads": a.threads, "bf16": bf16, "optimisation": [], "collection": [], "run": []}
    for name in [m for m in a.models.split(",") if m]:
        r = optimisation(name, a.batch, bf16)
        report["optimisation"].append(r)
        print(f"optimisation {name}: {r['parameters_M']:.2f} M parameters, {r['samples_per_s']:.1f} samples/s "
              f"({r['ms_per_sample']:.0f} ms a sample), decision forward {r['decision_forward_ms']:.0f} ms", flush=True)
    if a.collect:
        for r in collection(a.scene):
            report["collection"].append(r)
            print(f"collection, {r['labels']} labels: {r['steps']} steps in {r['seconds']:.1f} s "
                  f"({r['steps_per_s']:.1f} steps/s; model {r['model_seconds']:.1f} s, labels {r['label_seconds']:.1f} s, "
                  f"{r['views_rendered']} views rendered), {r['labels_per_sample']:.0f} value labels a sample", flush=True)
    if a.run:
        for r in run_breakdown(Path(a.run)):
            report["run"].append(r)
            print(f"iteration {r['iteration']}: collect {r['collect_s']:.0f} s, train {r['train_s']:.0f} s "
                  f"({r['train_samples']} samples, {r['train_samples_per_s'] or 0:.1f}/s), select {r['select_s']:.0f} s")
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    from common import run_main

    run_main(main)
