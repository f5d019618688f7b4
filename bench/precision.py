"""bf16 vs fp32 of the fused inference model, same weights, same inputs, interleaved in one process: what
``beverse bench e2e --json`` reports as ``bf16_frame_speedup`` (fp32 frame / bf16 frame, medians) and
``bf16_max_abs_diff`` (max |bf16 - fp32| over every decoder output).

bf16 is only fast on a CPU with native bf16 arithmetic (AMX-BF16 / AVX512-BF16, ``cpu_bf16`` in the result);
elsewhere oneDNN emulates it and the ratio is below 1.
"""
from __future__ import annotations

from typing import Any, Callable

import torch
from torch import nn

from bench.common import interleaved
from beverse.inference.fuse import fuse
from beverse.model.beverse import StageOutputs
from beverse.precision import Precision, cpu_has_bf16

TARGET_SPEEDUP = 1.8


def _tensors(x: Any) -> list[torch.Tensor]:
    if isinstance(x, torch.Tensor):
        return [x]
    if isinstance(x, dict):
        return [t for k in sorted(x) for t in _tensors(x[k])]
    if isinstance(x, (list, tuple)):
        return [t for v in x for t in _tensors(v)]
    return []


def bf16_frame_metrics(reference_model: nn.Module, frame: Callable[[nn.Module], StageOutputs], reps: int,
                       warmup: int, low: Precision = Precision.BF16) -> dict[str, Any]:
    """Time ``frame(model)`` (one frame of the benchmark, e.g. the streaming forward) with ``fuse(reference_model,
    fp32)`` and ``fuse(reference_model, low)`` round-robin; compare their decoder outputs."""
    models = {"fp32": fuse(reference_model, Precision.FP32), "bf16": fuse(reference_model, low)}
    with torch.inference_mode():
        t = interleaved({name: (lambda m=m: frame(m)) for name, m in models.items()}, reps=reps, warmup=warmup)
        a, b = (_tensors(frame(m).outputs) for m in models.values())
    diff = max(float((x.float() - y.float()).abs().max()) for x, y in zip(a, b))
    scale = max(float(x.abs().max()) for x in a)
    return {"bf16_frame_speedup": t["fp32"].median / t["bf16"].median,
            "bf16_frame_s": t["bf16"].as_dict(), "fp32_frame_s": t["fp32"].as_dict(),
            "bf16_max_abs_diff": diff, "bf16_max_abs_output": scale, "bf16_precision": low.value,
            "target_bf16_frame_speedup": TARGET_SPEEDUP, "cpu_bf16": cpu_has_bf16()}
