"""Data-parallel training over several processes (``torchrun``), gloo on CPU and NCCL on GPUs.

``nbp train`` launched by ``torchrun --nproc-per-node N`` (``WORLD_SIZE`` > 1 in the environment)
trains with ``N`` processes, on one node or several (docs/distributed-training.md). The division of
the work:

- Rank 0 alone collects, validates, selects and writes the run folder (checkpoints, logs, state,
  the replay memory); the other ranks wait for it (:meth:`Ranks.from_main`), then read the memory
  from disk, so the run folder must be on a file system every node sees.
- Every rank optimises. An optimiser step's global batch is ``batch_size * accum_steps`` samples in
  ``accum_steps`` passes of ``batch_size``, the same passes a single process makes; pass ``j`` runs
  on rank ``j % N``, weighted by its share of the step's samples, and one all-reduce per step sums
  the gradients of the network and of the loss's uncertainty weights, the logged loss parts and the
  batch-norm running statistics (:class:`BatchNormSteps`). Every rank then takes the same AdamW
  step, so the weights stay the same everywhere, and the run's losses, weights and checkpoints are
  those of the single process with the same ``batch_size`` and ``accum_steps`` (float tolerance).

Not :class:`torch.nn.parallel.DistributedDataParallel`: its hooks average the network's gradients
at every backward, which needs the same number of passes on every rank (the last step of an epoch,
``accum_steps`` not a multiple of ``N``), leaves out the loss's learned weights (outside the
network) and keeps rank 0's batch-norm statistics; summing once per step keeps every step exact.
It is what DDP does with ``no_sync`` until the last pass, less the overlap of that pass's backward
with the communication.

Timeouts: a collective of the optimisation waits ``NBP_DIST_TIMEOUT`` seconds (default 1800); a
rank waiting for rank 0's collection or validation waits 48 hours, or ``NBP_DIST_TIMEOUT`` where set
(tests set a small one).
"""

from __future__ import annotations

import datetime
import os
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch
from torch import nn

from nbp.errors import NbpError

BACKENDS = ("auto", "gloo", "nccl")


class MainFailed(NbpError):
    """Raised on the other ranks when rank 0 failed in a step it does alone (it reports the error)."""


def env_world() -> tuple[int, int, int]:
    """``(world size, rank, local rank)`` of the environment ``torchrun`` sets (``(1, 0, 0)`` without it)."""
    try:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", str(rank)))
    except ValueError:
        raise NbpError("WORLD_SIZE, RANK and LOCAL_RANK must be integers (torchrun sets them)") from None
    if world < 1 or not 0 <= rank < world or local < 0:
        raise NbpError(f"RANK {rank} / WORLD_SIZE {world} / LOCAL_RANK {local} are not a process of a group")
    return world, rank, local


def is_main_process() -> bool:
    """Whether this process is rank 0 (or the only one)."""
    return env_world()[1] == 0


def _timeouts() -> tuple[datetime.timedelta, datetime.timedelta]:
    raw = os.environ.get("NBP_DIST_TIMEOUT")
    if raw is None:
        return datetime.timedelta(seconds=1800), datetime.timedelta(hours=48)
    try:
        seconds = float(raw)
    except ValueError:
        seconds = -1.0
    if not seconds > 0:
        raise NbpError(f"NBP_DIST_TIMEOUT must be a positive number of seconds, got {raw!r}")
    return datetime.timedelta(seconds=seconds), datetime.timedelta(seconds=seconds)


@dataclass
class Ranks:
    """This process's place in the group: ``world`` processes, this one ``rank`` (``local`` on its
    node), training on ``device``; ``main`` is rank 0. With ``world == 1`` every method is the plain
    single-process one, so the training loop has one code path."""

    world: int = 1
    rank: int = 0
    local: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    backend: str | None = None
    waits: object = None  # the gloo group of the waits for rank 0 (long timeout)

    @property
    def main(self) -> bool:
        return self.rank == 0

    def from_main(self, fn, *, share=None):
        """Run ``fn()`` on rank 0 only, the others waiting; return on every rank what ``share``
        (a function of ``fn``'s result, run on rank 0; default: the result itself) gives. An
        error on rank 0 is raised there and as :class:`MainFailed` on the others."""
        if self.world == 1:
            return fn()
        payload = [None]
        error = None
        if self.main:
            try:
                result = fn()
                payload = [("ok", share(result) if share else result)]
            except BaseException as exc:  # noqa: BLE001 - reported to the others, then raised here
                error = exc
                payload = [("error", str(exc) if isinstance(exc, NbpError) else type(exc).__name__)]
        if error is not None:
            try:  # the others may be gone already (torchrun stops them all on a failure)
                torch.distributed.broadcast_object_list(payload, src=0, group=self.waits)
            except Exception:  # noqa: BLE001 - the error of rank 0 is the one to report
                pass
            raise error
        with _collective("a wait for rank 0"):
            torch.distributed.broadcast_object_list(payload, src=0, group=self.waits)
        kind, value = payload[0]
        if kind == "error":
            raise MainFailed(f"rank 0 failed: {value}")
        return result if self.main else value

    def barrier(self) -> None:
        """Every rank here before any goes on (the long-timeout group)."""
        if self.world > 1:
            with _collective("a barrier"):
                torch.distributed.barrier(group=self.waits)

    def broadcast_modules(self, *modules: nn.Module) -> None:
        """Rank 0's parameters and buffers on every rank."""
        if self.world == 1:
            return
        with _collective("the broadcast of the weights"):
            for m in modules:
                for t in list(m.parameters()) + list(m.buffers()):
                    torch.distributed.broadcast(t.data, src=0)

    def reduce_step(self, params: list[nn.Parameter], parts: dict, bn: "BatchNormSteps | None") -> None:
        """Sum over the ranks, in one all-reduce: the gradients of ``params`` (each rank's passes
        weighted by their global share), the loss ``parts`` (in place) and the batch-norm running
        statistics of the step (``bn``). A rank without a pass this step adds zeros."""
        if self.world == 1:
            return
        pieces = [p.grad.reshape(-1) if p.grad is not None else torch.zeros(p.numel(), device=p.device)
                  for p in params]
        keys = sorted(parts)
        pieces.append(torch.tensor([parts[k] for k in keys], dtype=torch.float32, device=self.device))
        if bn is not None:
            pieces.extend(bn.pieces())
        flat = torch.cat([x.float() for x in pieces])
        with _collective("an optimiser step's all-reduce"):
            torch.distributed.all_reduce(flat)
        at = 0
        for p in params:
            g = flat[at:at + p.numel()].view_as(p).to(p.dtype)
            p.grad = g.clone() if p.grad is None else p.grad.copy_(g)
            at += p.numel()
        summed = flat[at:at + len(keys)].tolist()
        at += len(keys)
        for k, v in zip(keys, summed):
            parts[k] = v
        if bn is not None:
            bn.finish(flat[at:])


@contextmanager
def _collective(what: str):
    """A collective that fails (a process gone, a timeout) as one line."""
    try:
        yield
    except RuntimeError as exc:  # torch.distributed.DistError and its kinds are RuntimeErrors
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise NbpError(f"the process group failed in {what} (rank {torch.distributed.get_rank()}): "
                       f"{first[:200]}") from None


class BatchNormSteps:
    """Batch-norm running statistics of an optimiser step whose ``n_passes`` passes run on several
    ranks, made equal to those of the passes run one after the other on one process.

    A pass ``j`` moves a running statistic ``r`` to ``(1 - m) r + m s_j`` (momentum ``m``, ``s_j``
    the pass's batch statistic), so after the step ``r = (1 - m)^n r_0 + sum_j (1 - m)^(n-1-j) m s_j``.
    Each rank runs its passes from zeroed statistics (the pass leaves ``m s_j`` behind), adds them
    up with their decay, and the all-reduce sums the ranks' shares."""

    def __init__(self, model: nn.Module, n_passes: int):
        self.layers = [m for m in model.modules()
                       if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.track_running_stats]
        for m in self.layers:
            if m.momentum is None:
                raise NbpError("batch norm with a cumulative average (momentum None) cannot be trained on "
                               "several processes")
        self.n = n_passes
        self.start = [(m.running_mean.clone(), m.running_var.clone(), m.num_batches_tracked.clone())
                      for m in self.layers]
        self.acc = [(torch.zeros_like(m.running_mean), torch.zeros_like(m.running_var)) for m in self.layers]

    @classmethod
    def of(cls, model: nn.Module, n_passes: int, ranks: Ranks) -> "BatchNormSteps | None":
        """The bookkeeping for ``model`` when it has batch norm and ``ranks`` are several, else ``None``."""
        if ranks.world == 1 or not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in model.modules()):
            return None
        return cls(model, n_passes)

    def before(self) -> None:
        for m in self.layers:
            m.running_mean.zero_()
            m.running_var.zero_()

    def after(self, j: int) -> None:
        for m, (mean, var) in zip(self.layers, self.acc):
            decay = (1.0 - m.momentum) ** (self.n - 1 - j)
            mean.add_(m.running_mean, alpha=decay)
            var.add_(m.running_var, alpha=decay)

    def pieces(self) -> list[torch.Tensor]:
        return [t for pair in self.acc for t in pair]

    def finish(self, summed: torch.Tensor) -> None:
        at = 0
        for m, (mean0, var0, count0) in zip(self.layers, self.start):
            k = mean0.numel()
            decay = (1.0 - m.momentum) ** self.n
            m.running_mean.copy_(mean0 * decay + summed[at:at + k].to(mean0.dtype))
            m.running_var.copy_(var0 * decay + summed[at + k:at + 2 * k].to(var0.dtype))
            m.num_batches_tracked.copy_(count0 + self.n)
            at += 2 * k


def _device_of(device: str | None, local: int, world: int) -> torch.device:
    """The training device of a process of the group: ``cuda:LOCAL_RANK`` for CUDA, else the CPU."""
    from nbp.model.checkpoint import resolve_device

    dev = resolve_device(device)
    if dev.type != "cuda":
        return dev
    if dev.index is not None and world > 1:
        raise NbpError(f"--device {device} names one GPU; under torchrun each process trains on the GPU of its "
                       "LOCAL_RANK: give --device cuda")
    count = torch.cuda.device_count()
    if local >= count:
        raise NbpError(f"LOCAL_RANK {local} but this node has {count} CUDA device(s): give --nproc-per-node "
                       f"{count} or fewer")
    return torch.device("cuda", local)


@contextmanager
def session(device: str | None, backend: str = "auto"):
    """The :class:`Ranks` of this process for the block: one process without ``torchrun``; with
    it, the process group initialised (``backend`` ``auto``: NCCL for CUDA, gloo for the CPU) and
    destroyed after the block. Every refusal is one line, before the group starts."""
    if backend not in BACKENDS:
        raise NbpError(f"--dist-backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    world, rank, local = env_world()
    if world == 1:
        from nbp.model.checkpoint import resolve_device

        yield Ranks(device=resolve_device(device))
        return
    import torch.distributed as dist

    if not dist.is_available():
        raise NbpError("this torch has no torch.distributed: it cannot train on several processes")
    dev = _device_of(device, local, world)
    if backend == "auto":
        backend = "nccl" if dev.type == "cuda" else "gloo"
    if backend == "nccl":
        if dev.type != "cuda":
            raise NbpError("--dist-backend nccl needs CUDA devices and this run trains on the cpu: use gloo "
                           "(--dist-backend auto or gloo), or --device cuda on a node with GPUs")
        if not dist.is_nccl_available():
            raise NbpError("--dist-backend nccl: this torch was built without NCCL; use gloo")
    elif not dist.is_gloo_available():
        raise NbpError("--dist-backend gloo: this torch was built without gloo")
    timeout, wait_timeout = _timeouts()
    owned = not dist.is_initialized()
    try:
        if owned:
            kwargs = {"device_id": dev} if dev.type == "cuda" else {}
            if dev.type == "cuda":
                torch.cuda.set_device(dev)
            dist.init_process_group(backend, timeout=timeout, **kwargs)
        waits = dist.new_group(backend="gloo", timeout=wait_timeout)
    except (RuntimeError, ValueError) as exc:  # an unreachable MASTER_ADDR, a port in use, a timeout
        raise NbpError(f"the process group ({backend}, rank {rank} of {world}) did not start: "
                       f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    try:
        yield Ranks(world, rank, local, dev, backend, waits)
    finally:
        if owned and dist.is_initialized():
            dist.destroy_process_group()
