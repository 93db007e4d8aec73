"""NBP speed and memory: one decision per preset, training throughput and memory, collection
throughput and replay bytes per 1,000 samples.

    .venv/bin/python bench/nbp_decision.py [--presets cpu,paper] [--threads 1] [--device cpu]
        [--repeats 10] [--train-batches 3] [--collect] [--json out.json]

Decision = encoding the observations, the forward pass and planning (one `NBPPolicy._decide`),
timed on the built-in `demo` scene after 30 steps of exploration, on the CPU unless --device.
Prints one line per preset for the decision (median wall and CPU ms, its parts), one for training (samples/s, CPU s/sample, peak RSS; the paper preset is skipped on
the CPU) and, with --collect, one for collection; figures are rounded there, --json keeps them whole.
"""

from __future__ import annotations

import argparse
import io
import json
import resource
import time

import numpy as np
import torch

from nbp.config import parse_overrides, sim_preset
from nbp.eval.episode import run_episode
from nbp.model import NbpNet, UncertaintyLoss, preset
from nbp.model.config import PRESETS
from nbp.policies.base import EpisodeContext
from nbp.policies.nbp import NBPPolicy
from nbp.policies.nbp.maps import planning_graph
from nbp.policies.random_walk import RandomPolicy
from nbp.scenes.builtin import rooms_mesh
from nbp.scenes.scene import build_scene
from nbp.sim.env import ExplorationEnv


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def decision_time(name: str, scene, sim, device: str, repeats: int) -> dict:
    mcfg, _ = preset(name)
    model = NbpNet(mcfg).to(device).eval()
    policy = NBPPolicy(model=model)
    env = ExplorationEnv(scene, sim.replace(max_steps=30))
    run_episode(env, RandomPolicy(), scene.start_poses(1, 0)[0], seed=0, completeness_metrics=False)
    policy.reset(EpisodeContext(config=env.config, start=env.trajectory[0], seed=0, reconstruction=env.reconstruction))
    for p in env.trajectory:
        policy.known.trajectory.append(np.array([p.x, p.z]))
    if policy.known.voxels is not None:
        policy.known.voxels.add(env.reconstruction.points)
    allowed = env.allowed_moves()
    times, parts = [], {"encode": [], "forward": [], "plan": []}
    cpu = []
    for i in range(repeats + 2):
        c0 = time.process_time()
        t0 = time.perf_counter()
        x = policy._inputs(env.pose)
        t1 = time.perf_counter()
        with torch.no_grad():
            v, o = model.predict(torch.from_numpy(x[None]).to(device))
            v, o = v[0].cpu().numpy(), o[0].cpu().numpy()
        t2 = time.perf_counter()
        from nbp.model.planning import plan_greedy, window_lattice

        here = np.array([env.pose.x, env.pose.z])
        lat = window_lattice(here, env.config.agent.move_step, mcfg.extent)
        graph = planning_graph("predicted", policy.known, lat, env.pose, here, o, allowed, policy.threshold, True)
        plan = plan_greedy(lat, graph, v, mcfg.extent, env.pose.heading)
        t3 = time.perf_counter()
        if i >= 2:  # warm-up excluded
            times.append(t3 - t0)
            cpu.append(time.process_time() - c0)
            for k, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2)):
                parts[k].append(dt)
    return {"preset": name, "device": device, "decision_ms_median": 1000 * float(np.median(times)),
            "decision_cpu_ms_median": 1000 * float(np.median(cpu)),
            **{f"{k}_ms": 1000 * float(np.median(v)) for k, v in parts.items()},
            "params": sum(p.numel() for p in model.parameters()), "points": int(len(env.reconstruction.points)),
            "path_length": int(len(plan.positions) - 1)}


def training_speed(name: str, device: str, batches: int) -> dict:
    mcfg, tcfg = preset(name)
    model = NbpNet(mcfg).to(device).train()
    loss = UncertaintyLoss().to(device)
    opt = torch.optim.AdamW(list(model.parameters()) + list(loss.parameters()), lr=tcfg.lr)
    b, s = tcfg.batch_size, mcfg.input_size
    x = torch.randint(0, 20, (b, mcfg.in_channels, s, s)).float().to(device)
    vt = torch.rand(b, mcfg.n_headings, mcfg.value_size, mcfg.value_size, device=device) * 10
    vm = torch.rand_like(vt) < 0.01
    ot = (torch.rand(b, mcfg.obstacle_size, mcfg.obstacle_size, device=device) < 0.4).float()
    times, cpu = [], []
    for i in range(batches + 1):
        t0, c0 = time.perf_counter(), time.process_time()
        v, o = model(x)
        total, _ = loss(v, o, vt, vm, ot)
        opt.zero_grad()
        total.backward()
        opt.step()
        if i:
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    return {"preset": name, "batch": b, "train_samples_per_s": b / float(np.median(times)),
            "train_cpu_s_per_sample": float(np.median(cpu)) / b, "peak_rss_mb_after_training": _rss_mb()}


def collection_speed(scene_mesh, meta) -> dict:
    from nbp.train.collect import collect_trajectory
    from nbp.train.memory import pack_samples

    mcfg, tcfg = preset("cpu")
    sim = parse_overrides(sim_preset("aimdoom"), list(tcfg.sim_overrides)).replace(max_steps=tcfg.episode_steps)
    scene = build_scene(scene_mesh, sim.agent, sim.coverage, meta)
    env = ExplorationEnv(scene, sim)
    model = NbpNet(mcfg).eval()
    c0 = time.process_time()
    samples, stats = collect_trajectory(env, model, mcfg, tcfg, scene.start_poses(1, 0)[0], np.random.default_rng(0))
    cpu = time.process_time() - c0
    arrays = pack_samples(samples["inputs"], samples["obstacles"], samples["labels"], samples["steps"], {})
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    n = len(samples["steps"])
    return {"collect_samples_per_s": n / stats["seconds"], "collect_seconds_per_trajectory": stats["seconds"],
            "collect_cpu_seconds_per_trajectory": cpu,
            "replay_bytes_per_1000_samples": 1000 * len(buf.getvalue()) / n, "env_timings_s": env.timings,
            "final_coverage": stats["final_coverage"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    ap.add_argument("--presets", default="cpu,paper",
                    help=f"comma-separated model presets ({', '.join(PRESETS)}) [default: cpu,paper]")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads [default: 1]")
    ap.add_argument("--device", default="cpu", help="torch device of the model, e.g. cpu or cuda [default: cpu]")
    ap.add_argument("--repeats", type=int, default=10,
                    help="timed decisions per preset, after 2 untimed ones [default: 10]")
    ap.add_argument("--train-batches", type=int, default=3,
                    help="timed training steps per preset, after 1 untimed one [default: 3]")
    ap.add_argument("--collect", action="store_true", help="also time one training trajectory (cpu preset)")
    ap.add_argument("--json", default=None, help="also write all figures, unrounded, to this file [default: none]")
    args = ap.parse_args()
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    unknown = [p for p in presets if p not in PRESETS]
    if not presets or unknown:
        ap.error(f"--presets: unknown preset(s) {','.join(unknown) or repr(args.presets)} "
                 f"(choose from {', '.join(PRESETS)})")
    for name in ("threads", "repeats", "train_batches"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    try:
        device = torch.device(args.device)
    except RuntimeError as exc:
        ap.error(f"--device: {exc}")
    if device.type == "cuda" and not torch.cuda.is_available():
        ap.error(f"--device {args.device}: no CUDA device is available")
    torch.set_num_threads(args.threads)
    sim = sim_preset("aimdoom")
    mesh, meta = rooms_mesh("demo")
    scene = build_scene(mesh, sim.agent, sim.coverage, meta)
    out = {"threads": args.threads, "decision": [], "training": []}
    for name in presets:
        d = decision_time(name, scene, sim, args.device, args.repeats)
        out["decision"].append(d)
        print(f"decision {name} on {d['device']}: {d['decision_ms_median']:.1f} ms median "
              f"(CPU {d['decision_cpu_ms_median']:.1f} ms; encode {d['encode_ms']:.1f} ms, forward "
              f"{d['forward_ms']:.1f} ms, plan {d['plan_ms']:.1f} ms); "
              f"{d['params']:,} parameters, {d['points']:,} map points, planned path {d['path_length']} moves",
              flush=True)
    for name in presets:
        if name == "paper" and args.device == "cpu":
            continue  # a paper-size training step on the CPU is minutes: not a useful figure
        t = training_speed(name, args.device, args.train_batches)
        out["training"].append(t)
        print(f"training {name}: batch {t['batch']} samples, {t['train_samples_per_s']:.1f} samples/s, "
              f"CPU {t['train_cpu_s_per_sample']:.3f} s/sample, peak RSS {t['peak_rss_mb_after_training']:.0f} MiB",
              flush=True)
    if args.collect:
        c = collection_speed(mesh, meta)
        out["collection"] = c
        parts = ", ".join(f"{k} {v:.2f} s" for k, v in c["env_timings_s"].items())
        print(f"collection (cpu preset): {c['collect_samples_per_s']:.1f} samples/s, "
              f"{c['collect_seconds_per_trajectory']:.1f} s wall / {c['collect_cpu_seconds_per_trajectory']:.1f} s CPU "
              f"per trajectory (env: {parts}), replay {c['replay_bytes_per_1000_samples'] / 1e6:.2f} MB per "
              f"1,000 samples, final coverage {c['final_coverage']:.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    from common import run_main

    run_main(main)
