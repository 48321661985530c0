"""Data-parallel training with ``torch.distributed`` (launched by ``torchrun``), CPU (gloo) or GPU (NCCL).

Every wait has a timeout: a missing rendezvous or a peer that never arrives ends with a clear
error instead of a hang.

Example (two CPU processes)::

    torchrun --nproc_per_node 2 recipes/pretrain/pretrain.py data=data/highway-mixture out=runs/ddp
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


class DistributedConfigError(RuntimeError):
    """A distributed run is misconfigured (world size, batch, rendezvous)."""


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(backend: str | None = None, timeout_s: float = 60.0) -> DistInfo:
    """Join the process group when started by torchrun (WORLD_SIZE > 1); a no-op otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    missing = [k for k in ("RANK", "MASTER_ADDR", "MASTER_PORT") if k not in os.environ]
    if missing:
        raise DistributedConfigError(
            f"WORLD_SIZE={world} but {', '.join(missing)} not set: launch with torchrun (no rendezvous to join)"
        )
    backend = backend or ("nccl" if torch.cuda.is_available() else "gloo")
    try:
        dist.init_process_group(backend=backend, timeout=datetime.timedelta(seconds=timeout_s))
    except Exception as e:  # the rendezvous timed out or failed
        raise DistributedConfigError(
            f"could not join the process group ({backend}, timeout {timeout_s:.0f} s): {e}"
        ) from e
    return DistInfo(
        rank=dist.get_rank(), world_size=dist.get_world_size(), local_rank=int(os.environ.get("LOCAL_RANK", "0"))
    )


def shard_batch(indices: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """This rank's contiguous slice of a global batch; the global batch must divide evenly."""
    if not info.enabled:
        return indices
    n = indices.numel()
    if n % info.world_size:
        raise DistributedConfigError(f"global batch {n} is not divisible by the world size {info.world_size}")
    per = n // info.world_size
    return indices[info.rank * per : (info.rank + 1) * per]


def check_divisible(batch_size: int, info: DistInfo) -> None:
    if info.enabled and batch_size % info.world_size:
        raise DistributedConfigError(
            f"train.batch_size {batch_size} is not divisible by the world size {info.world_size}: "
            "use a multiple of the number of processes"
        )


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()


def cleanup(info: DistInfo) -> None:
    if info.enabled and dist.is_initialized():
        dist.destroy_process_group()


def average_gradients(params, info: DistInfo) -> None:
    """All-reduce and average the gradients of ``params`` across ranks (data parallelism by hand,
    for loss modules that are not a plain ``forward``); a no-op in a single process."""
    if not info.enabled:
        return
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= info.world_size
    offset = 0
    for g in grads:
        n = g.numel()
        g.copy_(flat[offset : offset + n].view_as(g))
        offset += n
