"""Distributed-run helpers: who am I, which device, per-step random streams, are the replicas equal.

Under ``torchrun`` (WORLD_SIZE > 1) training uses DistributedDataParallel: gloo
on CPU, NCCL on GPUs; rank 0 evaluates and writes.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    world: int = 1
    rank: int = 0
    local_rank: int = 0

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def dist_info() -> DistInfo:
    return DistInfo(int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("RANK", "0")),
                    int(os.environ.get("LOCAL_RANK", "0")))


def pick_device(name: str = "auto", local_rank: int = 0) -> torch.device:
    """"auto": this process's GPU if there is one, else the CPU. "cuda" under torchrun means cuda:LOCAL_RANK."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        name = f"cuda:{local_rank}"
    return torch.device(name)


def init_distributed(info: DistInfo, device: torch.device) -> bool:
    """Join the process group if there are several processes; True if this call created it."""
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if not info.distributed or dist.is_initialized():
        return False
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return True


def step_seed(seed: int, step: int, rank: int = 0) -> int:
    """The seed of step ``step`` on ``rank``: a resumed run draws what the uninterrupted one drew."""
    return (seed * 1_000_003 + step) * 1_009 + rank


def step_generator(seed: int, step: int, rank: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(step_seed(seed, step, rank))


def step_numpy_rng(seed: int, step: int, rank: int = 0) -> np.random.Generator:
    return np.random.default_rng(step_seed(seed, step, rank))


def any_rank(flag: bool, info: DistInfo, device: torch.device) -> bool:
    """True on every rank if it is true on any (so all stop at the same step)."""
    if not info.distributed:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(t)
    return bool(t.item() > 0)


def replica_check(model: torch.nn.Module) -> dict:
    """Do all ranks hold identical weights (what DDP promises; checked, not assumed)? Collective."""
    flat = torch.cat([p.detach().flatten().double() for p in model.parameters()])
    idx = torch.arange(len(flat), dtype=torch.float64, device=flat.device)
    sig = torch.stack([flat.sum(), flat.abs().sum(), (flat * idx).sum()])
    lo, hi = sig.clone(), sig.clone()
    dist.all_reduce(lo, op=dist.ReduceOp.MIN)
    dist.all_reduce(hi, op=dist.ReduceOp.MAX)
    return {"world_size": dist.get_world_size(), "backend": dist.get_backend(),
            "params_in_sync": bool(torch.equal(lo, hi)), "signature": sig.tolist()}
