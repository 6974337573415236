"""Multi-GPU and multi-node training through PyTorch's own launcher.

``torchrun --nproc_per_node N -m sspn_ops train ...`` (or ``--nnodes``/``--rdzv-endpoint`` for
several machines) sets RANK, WORLD_SIZE and LOCAL_RANK; :func:`setup` joins the process group
from them (NCCL for CUDA, gloo for CPU) and picks this process's device. Without them it is a
single process and nothing is initialised.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Context:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup(device: str = "auto") -> Context:
    """Joins the torchrun process group if WORLD_SIZE > 1; ``device`` "auto", "cpu" or "cuda"
    (with torchrun, process LOCAL_RANK takes GPU LOCAL_RANK)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r} asked for, but torch sees no CUDA device")
        if dev.index is None:
            dev = torch.device("cuda", local % torch.cuda.device_count())
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo", device_id=dev if dev.type == "cuda" else None)
    return Context(rank, world, local, dev)


def all_mean(value: torch.Tensor, ctx: Context) -> torch.Tensor:
    """Mean of a tensor over the processes (itself when single)."""
    if not ctx.distributed:
        return value
    out = value.detach().clone()
    dist.all_reduce(out)
    return out / ctx.world_size


def barrier(ctx: Context) -> None:
    if ctx.distributed:
        dist.barrier()


def teardown(ctx: Context) -> None:
    if ctx.distributed and dist.is_initialized():
        dist.destroy_process_group()
