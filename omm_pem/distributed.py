"""One process or many under ``torchrun``: the process group, the device, and the collectives.

:func:`setup_distributed` reads the variables ``torchrun`` sets (``WORLD_SIZE``, ``RANK``,
``LOCAL_RANK``); with more than one process it joins the group, over gloo on CPU and NCCL on CUDA.
Without them it returns a one-process context, and every helper here becomes a no-op, so the same
training code runs either way.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import distributed as dist
from torch import nn

__all__ = ["DistributedContext", "setup_distributed", "teardown_distributed", "resolve_device",
           "barrier", "all_reduce_sum", "all_gather_objects", "broadcast_buffers"]  # fmt: skip


@dataclass(frozen=True)
class DistributedContext:
    """Where this process stands in the run.

    Attributes:
        rank (int): global rank; 0 does all file I/O. world_size (int): processes.
        local_rank (int): rank on this machine (picks the GPU). device (torch.device).
        owns_group (bool): this context initialised the process group (and destroys it).
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    owns_group: bool = False

    @property
    def distributed(self) -> bool:
        """More than one process."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: writes checkpoints, logs and progress bars."""
        return self.rank == 0


def resolve_device(device: str, local_rank: int = 0) -> torch.device:
    """``"auto"`` (CUDA when available), ``"cpu"`` or ``"cuda"`` as this process's device."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        if not torch.cuda.is_available():
            from .config import ConfigError

            raise ConfigError("train.device: 'cuda' was requested but no CUDA device is available")
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    if device != "cpu":
        from .config import ConfigError

        raise ConfigError(f"train.device: expected 'auto', 'cpu' or 'cuda', got {device!r}")
    return torch.device("cpu")


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    try:
        return default if value is None else int(value)
    except ValueError:
        raise ValueError(f"environment: {name} must be an integer, got {value!r}") from None


def setup_distributed(device: str = "auto") -> DistributedContext:
    """The context of this process; joins the process group when run by ``torchrun``."""
    world, local = _env_int("WORLD_SIZE", 1), _env_int("LOCAL_RANK", 0)
    target = resolve_device(device, local)
    if world <= 1:
        return DistributedContext(device=target)
    owns = not dist.is_initialized()
    if target.type == "cuda":
        torch.cuda.set_device(target)
    if owns:
        dist.init_process_group("nccl" if target.type == "cuda" else "gloo")
    return DistributedContext(dist.get_rank(), dist.get_world_size(), local, target, owns)


def teardown_distributed(context: DistributedContext) -> None:
    """Leave the process group if this context joined it."""
    if context.owns_group and dist.is_initialized():
        dist.destroy_process_group()


def barrier(context: DistributedContext) -> None:
    """Wait for every process (no-op on one process)."""
    if context.distributed:
        dist.barrier()


def all_reduce_sum(values: torch.Tensor, context: DistributedContext) -> torch.Tensor:
    """The element-wise sum of ``values`` over all processes (a copy on one process)."""
    values = values.clone()
    if context.distributed:
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
    return values


def all_gather_objects(value: Any, context: DistributedContext) -> list[Any]:
    """``[value of rank 0, value of rank 1, ...]`` on every process."""
    if not context.distributed:
        return [value]
    gathered: list[Any] = [None] * context.world_size
    dist.all_gather_object(gathered, value)
    return gathered


def broadcast_buffers(module: nn.Module, context: DistributedContext) -> None:
    """Copy rank 0's buffers (BatchNorm running statistics) to every process.

    DDP broadcasts buffers at the start of each training forward pass, and each process then
    updates them with its own share of the batch; this makes them identical again before a
    validation pass or a checkpoint.
    """
    if context.distributed:
        for buffer in module.buffers():
            dist.broadcast(buffer, src=0)
