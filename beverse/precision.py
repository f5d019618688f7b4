"""Numeric precision of a forward or a training step: fp32, or autocast to bf16 / fp16, and which one a machine
runs best (``auto``): bf16 on a CPU with native bf16 (AMX-BF16 or AVX512-BF16 in ``/proc/cpuinfo``), fp32 on other
CPUs, bf16 (or fp16 where bf16 is missing) on CUDA. Weights stay float32 under autocast (the master weights of
training); convolutions and matmuls run in the low precision.
"""
from __future__ import annotations

import contextlib
import enum
import platform
from collections.abc import Iterable
from pathlib import Path

import torch

PRECISION_CHOICES = ("auto", "fp32", "bf16", "fp16")
CPU_BF16_FLAGS = frozenset({"amx_bf16", "avx512_bf16"})
"""``/proc/cpuinfo`` flags of CPUs with native bf16 arithmetic (Sapphire Rapids AMX tiles, Cooper Lake / Zen 4
AVX512-BF16); without them oneDNN emulates bf16 and it is slower than fp32."""


class Precision(str, enum.Enum):
    """Numeric precision of a forward (and a training step): fp32, or autocast to bf16 / fp16."""

    FP32 = "fp32"
    BF16 = "bf16"
    FP16 = "fp16"

    @property
    def dtype(self) -> torch.dtype:
        return {Precision.FP32: torch.float32, Precision.BF16: torch.bfloat16, Precision.FP16: torch.float16}[self]

    def autocast(self, device: torch.device | str = "cpu") -> contextlib.AbstractContextManager:
        """``torch.autocast`` for this precision on ``device`` (a no-op context for fp32)."""
        if self is Precision.FP32:
            return contextlib.nullcontext()
        return torch.autocast(torch.device(device).type, dtype=self.dtype)


def cpu_flags(cpuinfo: str | Path = "/proc/cpuinfo") -> frozenset[str]:
    """The CPU feature flags of the first processor in ``cpuinfo`` (empty where the file does not exist, e.g. not
    Linux)."""
    try:
        text = Path(cpuinfo).read_text(errors="replace")
    except OSError:
        return frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return frozenset(value.split())
    return frozenset()


def cpu_has_bf16(flags: Iterable[str] | None = None) -> bool:
    """True when the CPU has native bf16 arithmetic: an AMX-BF16 or AVX512-BF16 flag in ``flags`` (default: read
    from ``/proc/cpuinfo``; elsewhere torch's reported CPU capability)."""
    if flags is None:
        flags = cpu_flags()
        if not flags and platform.system() != "Linux":
            capability = str(torch.backends.cpu.get_cpu_capability()).upper()
            return "AMX" in capability or "BF16" in capability
    return bool(CPU_BF16_FLAGS & {f.lower() for f in flags})


def resolve_precision(name: str | Precision = "auto", device: str | torch.device = "cpu",
                      flags: Iterable[str] | None = None) -> Precision:
    """``auto`` | ``fp32`` | ``bf16`` | ``fp16`` for ``device`` -> :class:`Precision`.

    auto: bf16 on a CPU with native bf16 (``flags`` as :func:`cpu_has_bf16`; injectable for tests), fp32 on other
    CPUs; on CUDA bf16 if supported, else fp16. fp16 on the CPU is refused (``ValueError``): CPU autocast's fp16
    has no fast kernels here and the pooling / losses are written for bf16 or fp32."""
    device = torch.device(device)
    if isinstance(name, Precision):
        precision = name
    else:
        text = str(name).strip().lower()
        if text == "auto":
            if device.type == "cuda":
                return Precision.BF16 if torch.cuda.is_bf16_supported() else Precision.FP16
            return Precision.BF16 if cpu_has_bf16(flags) else Precision.FP32
        try:
            precision = Precision(text)
        except ValueError:
            raise ValueError(f"unknown precision {name!r}; choose one of {', '.join(PRECISION_CHOICES)}") from None
    if precision is Precision.FP16 and device.type != "cuda":
        raise ValueError("--precision fp16 needs a CUDA device; on the CPU use bf16 (fast where the CPU has "
                         "AMX-BF16 / AVX512-BF16) or fp32")
    return precision
