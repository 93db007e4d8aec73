"""Data-parallel training under torchrun (nbp.train.distributed): two gloo processes on the CPU give
the single process's loss curve and weights, and a run killed on either number of processes resumes
on the other."""

import json
import os
import re
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from nbp.errors import NbpError
from nbp.model import preset
from nbp.model.network import NbpNet
from nbp.train.distributed import BatchNormSteps, Ranks, session

from test_train import _write_scene  # the tiny two-room scenes of the training tests


def test_batch_norm_statistics_of_passes_spread_over_ranks_are_those_of_one_process():
    torch.manual_seed(0)
    mcfg, _ = preset("tiny")
    model = NbpNet(mcfg).train()
    passes = [torch.rand(3, mcfg.in_channels, mcfg.input_size, mcfg.input_size) * 5 for _ in range(3)]
    one = NbpNet(mcfg).train()
    one.load_state_dict(model.state_dict())
    with torch.no_grad():
        for x in passes:  # one process: the passes one after the other
            one(x)
    # two ranks (copies of the model): rank 0 runs passes 0 and 2, rank 1 pass 1; their sums added
    copies = [NbpNet(mcfg).train() for _ in range(2)]
    books = []
    for r, m in enumerate(copies):
        m.load_state_dict(model.state_dict())
        bn = BatchNormSteps(m, len(passes))
        with torch.no_grad():
            for j, x in enumerate(passes):
                if j % 2 == r:
                    bn.before()
                    m(x)
                    bn.after(j)
        books.append(bn)
    summed = sum(torch.cat([t.reshape(-1) for t in bn.pieces()]) for bn in books)
    for m, bn in zip(copies, books):
        bn.finish(summed)
        for (k, a), b in zip(one.state_dict().items(), m.state_dict().values()):
            if "running" in k or "num_batches" in k:
                assert torch.allclose(a.float(), b.float(), rtol=1e-5, atol=1e-6), k
    assert BatchNormSteps.of(model, 3, Ranks()) is None  # one process: nothing to do


def test_process_group_refusals_are_one_line(monkeypatch, tmp_path):
    from nbp.model.config import replace
    from nbp.train.loop import check_processes

    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("LOCAL_RANK", "0")
    for backend, message in (("nccl", "nccl needs CUDA devices"), ("mpi", "--dist-backend must be one of")):
        with pytest.raises(NbpError, match=message) as err, session("cpu", backend):
            pass
        assert "\n" not in str(err.value)
    monkeypatch.setenv("NBP_DIST_TIMEOUT", "soon")
    with pytest.raises(NbpError, match="NBP_DIST_TIMEOUT"), session("cpu"):
        pass
    if not torch.cuda.is_available():
        with pytest.raises(NbpError, match="CUDA is not available"), session("cuda"):
            pass
    tcfg = preset("tiny")[1]  # accum_steps 2: at most 2 processes
    check_processes(tmp_path, tcfg, False, 2)
    with pytest.raises(NbpError, match="train.accum_steps=3"):
        check_processes(tmp_path, tcfg, False, 3)
    with pytest.raises(NbpError, match="accum_steps 1"):
        check_processes(tmp_path, replace(tcfg, accum_steps=1), False, 2)


KILLER = """\
import os, sys
from nbp.model.loss import UncertaintyLoss

calls, orig = [0], UncertaintyLoss.forward

def dying(self, *a, **k):  # rank 0 dies at its {die_at}th training pass, as a killed process does
    calls[0] += 1
    if os.environ.get("RANK") == "0" and calls[0] == {die_at}:
        raise KeyboardInterrupt
    return orig(self, *a, **k)

UncertaintyLoss.forward = dying
from nbp.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _torchrun(args: list[str], log, script=None) -> subprocess.Popen:
    """``nbp`` (or ``script``) on 2 gloo processes, in the background."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    cmd += [str(script)] if script else ["-m", "nbp.cli"]
    env = dict(os.environ, NBP_DIST_TIMEOUT="300", OMP_NUM_THREADS="1")
    return subprocess.Popen(cmd + args, stdout=log, stderr=subprocess.STDOUT, env=env)


def _steps(run):
    return np.genfromtxt(run / "steps.csv", delimiter=",", names=True)


@pytest.mark.slow
def test_two_gloo_processes_train_as_one_and_resume_on_either_count(tmp_path, monkeypatch):
    from nbp.cli import main
    from nbp.model.loss import UncertaintyLoss

    scenes = tmp_path / "scenes"
    _write_scene(scenes / "a", False)
    _write_scene(scenes / "b", True)
    # 18 samples, global batch 8 x 2 = 16: an epoch is a step of 2 passes (one a process) and a
    # step of 2 samples in 1 pass (rank 1 idles); 2 epochs
    base = ["train", "--scenes", str(scenes), "--model-preset", "tiny", "--sim-preset", "tiny", "--no-progress",
            "--iterations", "1", "--set", "train.epochs=2", "--device", "cpu"]
    killer = tmp_path / "killer.py"
    killer.write_text(KILLER.format(die_at=3))  # rank 0's 3rd pass: epoch 1's first step
    one, two, two_then_one, one_then_two = (tmp_path / k for k in ("one", "two", "two_then_one", "one_then_two"))
    # A fresh run on 2 processes, killed in its second epoch (in the background while the single
    # process runs here).
    log_two = (tmp_path / "two.log").open("w")
    t0 = time.perf_counter()
    proc = _torchrun(base + ["--out", str(two)], log_two, killer)

    # One process, killed after its first 3 passes (epoch 0), resumed on 1 process (the reference)
    # and, from a copy, on 2 processes.
    calls = {"n": 0}
    orig = UncertaintyLoss.forward

    def dying(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return orig(self, *a, **k)

    monkeypatch.setattr(UncertaintyLoss, "forward", dying)
    assert main(base + ["--out", str(one)]) == 130
    monkeypatch.setattr(UncertaintyLoss, "forward", orig)
    assert len(_steps(one)) == 2  # epoch 0 saved
    shutil.copytree(one, one_then_two)
    assert main(base + ["--out", str(one), "--resume"]) == 0
    log_resume = (tmp_path / "one_then_two.log").open("w")
    resumed = _torchrun(base + ["--out", str(one_then_two), "--resume"], log_resume)

    assert proc.wait(timeout=900) != 0, (tmp_path / "two.log").read_text()[-3000:]
    seconds_two = time.perf_counter() - t0
    assert resumed.wait(timeout=900) == 0, (tmp_path / "one_then_two.log").read_text()[-3000:]
    out = (tmp_path / "two.log").read_text()
    # each process says what happened in one line (the rest is torchrun's own report)
    assert "interrupted: the run is saved" in out and "error: the process group failed" in out
    assert not re.search(r'File ".*[/\\]nbp[/\\]', out), out  # no traceback through nbp
    # the 2-process run saved its first epoch; resumed on 1 process
    assert len(_steps(two)) == 2
    shutil.copytree(two, two_then_one)
    assert main(base + ["--out", str(two_then_one), "--resume"]) == 0

    ref = _steps(one)
    assert len(ref) == 4
    for run in (two, two_then_one, one_then_two):
        st = _steps(run)
        for col in ("iteration", "epoch", "opt_step", "lr"):
            assert np.array_equal(st[col], ref[col][:len(st)]), (run.name, col)
        for col in ("loss", "mse", "bce"):  # float32 sums of the ranks' parts against float64 ones
            assert np.allclose(st[col], ref[col][:len(st)], rtol=1e-5, atol=1e-7), (run.name, col, st[col], ref[col])
    log_ref = np.genfromtxt(one / "log.csv", delimiter=",", names=True)
    for run in (two_then_one, one_then_two):
        log = np.genfromtxt(run / "log.csv", delimiter=",", names=True)
        for col in ("train_loss", "val_loss", "val_mse", "val_bce", "sigma1", "sigma2", "val_obstacle_acc"):
            assert np.isclose(log[col], log_ref[col], rtol=1e-5), (run.name, col)
        a = torch.load(one / "final.pt", weights_only=True)
        b = torch.load(run / "final.pt", weights_only=True)
        for k, v in a["state_dict"].items():  # batch-norm running statistics included
            assert torch.allclose(v.float(), b["state_dict"][k].float(), rtol=1e-4, atol=1e-5), (run.name, k)
        for k, v in a["loss_state"].items():
            assert torch.allclose(v, b["loss_state"][k], atol=1e-6)
        assert a["meta"]["obstacle_threshold"] == pytest.approx(b["meta"]["obstacle_threshold"], abs=1e-6)
    # the memory rank 0 collected is the single process's; one writer: no row twice
    index = [json.loads((r / "memory" / "index.json").read_text()) for r in (one, two)]
    assert [s["name"] for s in index[0]["shards"]] == [s["name"] for s in index[1]["shards"]]
    assert index[0]["val"] == index[1]["val"]
    print(f"\n2 gloo processes, fresh run to its kill: {seconds_two:.1f} s; whole test "
          f"{time.perf_counter() - t0:.1f} s")
