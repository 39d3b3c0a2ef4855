"""Data-parallel training under ``torchrun`` (torch.distributed), and the single-process default.

``torchrun --nproc_per_node G -m t2s_train.cli diffusion --store S --vqvae V --out R`` starts G
processes; each reads ``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` from the environment (set by
torchrun), joins the process group (NCCL on CUDA, gloo on CPU) and:

- takes its share of every global batch: the step's ``world_size × batch_size`` indices of the
  step-seeded batch sampler, rank r keeping rows r, r + W, … (so a run's data order depends only on
  the seed, not on scheduling; with one process it is the single-process run exactly);
- draws its noise from ``seed, step, rank`` (rank 0 draws exactly what a single process draws);
- computes the loss through ``DistributedDataParallel``, which averages the gradients over ranks;
- writes config, checkpoints and metrics on rank 0 only; the others wait at a barrier.

Without those environment variables nothing changes: one process, no process group.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import nn

log = logging.getLogger(__name__)

ENV_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK")


@dataclass(frozen=True)
class DistContext:
    """Where this process stands in a data-parallel run (``enabled`` False: a plain single process)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    enabled: bool = False
    owns_group: bool = False  # this module initialised the process group (and tears it down)

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def from_env() -> DistContext:
    """The context torchrun's environment describes; a plain context without it."""
    if "WORLD_SIZE" not in os.environ or "RANK" not in os.environ:
        return DistContext()
    world = int(os.environ["WORLD_SIZE"])
    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", rank))
    if not 0 <= rank < world:
        raise ValueError(f"RANK {rank} outside 0…WORLD_SIZE−1 ({world})")
    return DistContext(rank, world, local, True)


def setup(device: torch.device) -> tuple[DistContext, torch.device]:
    """Join the process group when launched by torchrun; returns (context, this rank's device)."""
    import torch.distributed as dist

    ctx = from_env()
    if not ctx.enabled:
        return ctx, device
    if device.type == "cuda":
        device = torch.device("cuda", ctx.local_rank)
        torch.cuda.set_device(device)
    owns = False
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo", rank=ctx.rank, world_size=ctx.world_size)
        owns = True
    log.info("data-parallel rank %d/%d on %s", ctx.rank, ctx.world_size, device)
    return DistContext(ctx.rank, ctx.world_size, ctx.local_rank, True, owns), device


def launch(device: torch.device, train):
    """``train(context, device)`` inside the process group of a torchrun launch (joined, then left)."""
    ctx, device = setup(device)
    try:
        return train(ctx, device)
    finally:
        teardown(ctx)


def teardown(ctx: DistContext) -> None:
    import torch.distributed as dist

    if ctx.owns_group and dist.is_initialized():
        dist.destroy_process_group()


def barrier(ctx: DistContext) -> None:
    import torch.distributed as dist

    if ctx.enabled:
        dist.barrier()


def shard(batch: Sequence[int], ctx: DistContext) -> list[int]:
    """This rank's rows of a global batch."""
    return list(batch)[ctx.rank::ctx.world_size] if ctx.enabled else list(batch)


class ShardedBatches:
    """A batch sampler's batches, each cut to this rank's rows (``shard``)."""

    def __init__(self, sampler, ctx: DistContext):
        self.sampler, self.ctx = sampler, ctx

    def __iter__(self):
        for b in self.sampler:
            yield shard(b, self.ctx)

    def __len__(self) -> int:
        return len(self.sampler)


def rank_seed(seed: int, ctx: DistContext) -> int:
    """Seed of this rank's random draws: the run's seed on rank 0 (= the single-process run)."""
    return seed + 7_777_777 * ctx.rank


def wrap(module: nn.Module, ctx: DistContext, device: torch.device) -> nn.Module:
    """``DistributedDataParallel(module)`` in a data-parallel run, the module itself otherwise.

    ``find_unused_parameters``: condition dropout (classifier-free guidance, TV modality dropout)
    leaves some encoder parameters without a gradient in some steps.
    """
    if not ctx.enabled:
        return module
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(module, device_ids=[device.index] if device.type == "cuda" else None,
                                   find_unused_parameters=True)


def mean(value: float, ctx: DistContext, device: torch.device) -> float:
    """The mean of a per-rank scalar over the ranks (for logging the global loss)."""
    if not ctx.enabled:
        return float(value)
    import torch.distributed as dist

    t = torch.tensor([float(value)], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return float(t.item()) / ctx.world_size


def check_in_sync(model: nn.Module, ctx: DistContext, device: torch.device) -> None:
    """Raise if the ranks' parameters differ (DDP keeps them identical; a divergence is a bug)."""
    if not ctx.enabled:
        return
    import torch.distributed as dist

    with torch.no_grad():
        s = torch.stack([p.detach().double().sum() for p in model.parameters()]).sum().reshape(1).to(device)
        lo, hi = s.clone(), s.clone()
        dist.all_reduce(lo, op=dist.ReduceOp.MIN)
        dist.all_reduce(hi, op=dist.ReduceOp.MAX)
    if float(hi - lo) > 1e-9 * max(1.0, abs(float(s))):
        raise RuntimeError(f"data-parallel ranks diverged: parameter sums span [{float(lo)}, {float(hi)}]")


def require_single_process(command: str, why: str) -> None:
    """ConfigError when launched by torchrun with more than one process (for recipes that are not data-parallel)."""
    ctx = from_env()
    if ctx.enabled and ctx.world_size > 1:
        from .errors import ConfigError

        raise ConfigError(f"{command} is not data-parallel ({why}); run it as one process, not under torchrun with "
                          f"WORLD_SIZE={ctx.world_size} (docs/distributed.md)")
