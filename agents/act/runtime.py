"""Devices, precision and threads: what the hardware supports, decided once.

bf16 autocast pays off only where the hardware has native bf16 arithmetic
(CPUs with AVX512-BF16 or AMX, CUDA GPUs from Ampere on).  On a CPU without
it, oneDNN emulates bf16 and a ResNet18 runs several times *slower* than in
fp32 (measured on this project's AVX2 build machine: docs/act.md), so
``precision = "auto"`` picks bf16 only on such hardware.
"""

from __future__ import annotations

import contextlib
import os
from functools import lru_cache
from typing import ContextManager

from squeezelab.agents.act._torch import torch


class RuntimeSetupError(ValueError):
    """A device or precision the machine cannot provide; one line."""


@lru_cache(maxsize=1)
def cpu_native_bf16() -> bool:
    """True when the CPU computes bf16 natively (x86 AVX512-BF16 / AMX-BF16, ARM BF16)."""
    flags: set[str] = set()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                key = line.split(":", 1)[0].strip().lower()
                if key in ("flags", "features"):
                    flags.update(line.split(":", 1)[1].split())
                    break
    except OSError:
        pass
    if flags:
        return bool({"avx512_bf16", "amx_bf16", "bf16"} & flags)
    # No /proc/cpuinfo (macOS, Windows): no cheap reliable test; fp32 is the safe choice.
    return False


def native_float(native_bf16: bool) -> str:
    """The float precision a CPU runs fastest without losing range: bf16 where it has bf16 natively."""
    return "bf16" if native_bf16 else "fp32"


def resolve_device(name: str) -> torch.device:
    name = name.lower()
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise RuntimeSetupError("--device cuda: no CUDA GPU is available to this PyTorch build")
        return torch.device(name)
    if name != "cpu":
        raise RuntimeSetupError(f"unknown device {name!r} (cpu or cuda)")
    return torch.device("cpu")


def resolve_precision(preference: str, device: torch.device) -> str:
    """'fp32' or 'bf16' for ``preference`` in auto/fp32/bf16 on ``device``."""
    if preference not in ("auto", "fp32", "bf16"):
        raise RuntimeSetupError(f"unknown precision {preference!r} (auto, fp32 or bf16)")
    if preference != "auto":
        return preference
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return native_float(cpu_native_bf16())


def autocast(device: torch.device, precision: str) -> ContextManager:
    """bf16 autocast on ``device`` when ``precision`` is bf16, else a no-op context."""
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def default_threads() -> int:
    """Threads for inference: the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)
