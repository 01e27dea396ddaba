"""Numeric precision of training and planning: bf16 autocast where the hardware has it, fp32 otherwise.

One switch for every model family and the planner: ``precision`` is "auto" (the default), "bf16" or
"fp32". "auto" picks bf16 autocast on CUDA devices that support it and on CPUs with bf16 matrix
instructions (AMX or AVX-512 BF16, read from /proc/cpuinfo), fp32 elsewhere: on a CPU without them
bf16 is emulated and slower than fp32. Weights, optimiser state and the loss stay fp32 (autocast runs
only the matmuls and convolutions in bf16), so no loss scaling is needed and checkpoints are the same
format in either precision.
"""

from __future__ import annotations

import contextlib
import functools
from pathlib import Path

import torch

PRECISIONS = ("auto", "bf16", "fp32")


@functools.lru_cache(maxsize=1)
def cpu_bf16_flags() -> tuple[str, ...]:
    """The CPU's bf16 matrix features (e.g. ("amx_bf16", "avx512_bf16")); empty if none or not Linux."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return ()
    for line in text.splitlines():
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[1].split())
            return tuple(f for f in ("amx_bf16", "avx512_bf16") if f in flags)
    return ()


def check_precision(name: str) -> str:
    if name not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {name!r}")
    return name


def resolve_precision(name: str, device: torch.device | str) -> str:
    """"bf16" or "fp32": what ``name`` means on ``device``."""
    check_precision(name)
    device = torch.device(device)
    if name != "auto":
        return name
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    if device.type == "cpu":
        return "bf16" if cpu_bf16_flags() else "fp32"
    return "fp32"


def autocast(device: torch.device | str, precision: str):
    """A context that runs the forward pass in ``precision`` ("bf16" or "fp32", as resolve_precision gives)."""
    device = torch.device(device)
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    if precision == "fp32":
        return contextlib.nullcontext()
    raise ValueError(f"resolve the precision first (bf16 or fp32), got {precision!r}")


def describe_precision(device: torch.device | str, precision: str) -> dict:
    """What a run records about its arithmetic (summary.json, benchmark output)."""
    device = torch.device(device)
    out = {"precision": precision, "device": device.type}
    if device.type == "cpu":
        out["cpu_bf16"] = list(cpu_bf16_flags())
    return out
