"""``beverse bench future``: one training step of the motion decoder with IterativeFlow vs FIERY future prediction.

The step is what the motion decoder does in training (docs/PAPER_TO_CODE.md §4.8): present + future distributions (future labels
random), latent sample, future predictor, the four output heads on 1 + n_future states, the project's
``motion_loss`` (segmentation, centerness, offset, flow, KL) on random labels, ``backward()`` (input gradient
included, as when the encoder is trained end to end). No optimizer step.

Variants (same input, same heads and distributions, only ``future_prediction`` differs):

* ``iterative_flow``: BEVerse's ResFuturePrediction (1 ConvGRU block, flow warp, detached state).
* ``fiery``: FIERY's FuturePrediction with FIERY's default 3 ConvGRU blocks, each followed by 3 Bottlenecks
  (the module BEVerse's paper compares against; its base class is built with 3 blocks, docs/QUIRKS.md #22).
* ``fiery_1block``: the same with a single block (extra row: isolates the effect of the block count).

Memory: every variant runs in a fresh Python process. ``tracemalloc`` does not see torch's allocator, so the peak is
the RSS high-water mark (VmHWM) reset through ``/proc/self/clear_refs`` just before the timed steps (after a warm-up
step, so ``.grad`` buffers exist, as in training). ``peak_delta`` = peak - RSS before the step: the step's
activations, gradients of activations and workspace. The paper's figure (about 12 GB vs 22 GB on GPU, batch 1 per
GPU, full model at 200x200 and 256 ch) is for the whole network; here only the motion decoder is measured.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from typing import Any

import torch

from bench.common import emit, machine, peak_rss_mib, reset_peak_rss, rss_mib, table
from beverse import cli_args

VARIANTS = {
    "iterative_flow": ("iterative_flow", 1),
    "fiery": ("fiery", 3),
    "fiery_1block": ("fiery", 1),
}


@dataclass(frozen=True)
class FutureShape:
    name: str
    channels: int
    latent_dim: int
    size: int  # BEV cells per side
    n_future: int = 4


SHAPES = {
    "nano": FutureShape("nano", 32, 8, 100),  # the nano preset's motion decoder (1.0 m grid)
    "tiny-reduced": FutureShape("tiny-reduced", 256, 32, 64),  # Tiny's channels, 64x64 instead of 200x200
    "quick": FutureShape("quick", 16, 4, 32, 2),
}


def _worker(spec: dict[str, Any]) -> dict[str, Any]:
    """Runs inside the fresh process: build, warm up, then time ``reps`` steps and record the RSS peak."""
    from torch.utils.flop_counter import FlopCounterMode

    from beverse.config import MOTION_GRID, MotionHeadConfig
    from beverse.losses import CENTERNESS, FLOW, OFFSET, SEGMENTATION, motion_loss
    from beverse.model.heads.motion import FUTURE_LABEL_DIM, MotionHead

    if spec.get("threads"):
        torch.set_num_threads(spec["threads"])
    shape = FutureShape(**spec["shape"])
    predictor, blocks = VARIANTS[spec["variant"]]
    size, c, t = shape.size, shape.channels, shape.n_future + 1
    step_m = 100.0 / size
    cfg = MotionHeadConfig(grid=MOTION_GRID.with_resolution(step_m), n_future=shape.n_future,
                           latent_dim=shape.latent_dim, future_predictor=predictor, n_gru_blocks=blocks)
    torch.manual_seed(0)
    head = MotionHead(c, cfg).train()
    g = torch.Generator().manual_seed(1)
    x = torch.randn(1, c, size, size, generator=g)
    fut = torch.randn(1, FUTURE_LABEL_DIM * shape.n_future, size, size, generator=g)
    labels = {
        SEGMENTATION: (torch.rand(1, t, size, size, generator=g) < 0.1).long(),
        CENTERNESS: torch.rand(1, t, 1, size, size, generator=g),
        OFFSET: torch.randn(1, t, 2, size, size, generator=g),
        FLOW: torch.randn(1, t, 2, size, size, generator=g),
    }
    valid = torch.ones(1, 2 + t, dtype=torch.bool)

    def step(size_div: int = 1) -> float:
        s = slice(0, size // size_div)
        xi = x[..., s, s].clone().requires_grad_(True)
        preds = head(xi, future_distribution_inputs=fut[..., s, s])
        losses = motion_loss(preds, {k: v[..., s, s] for k, v in labels.items()}, None, valid, cfg)
        loss = sum(losses.values())
        loss.backward()
        return float(loss.detach())

    # warm-up at 1/4 size: loads the kernels / thread pools (about 100 MiB of one-time RSS) and allocates .grad
    step(4)
    head.zero_grad(set_to_none=False)
    with FlopCounterMode(display=False):  # its first use imports ~70 MiB of Python modules
        torch.ones(2, 2) @ torch.ones(2, 2)

    # Peak of every step relative to the RSS after building and warming up (model, inputs, .grad buffers). The first
    # full-size step starts from that clean baseline; later steps may start higher (glibc keeps freed blocks).
    baseline = rss_mib()
    can_reset = reset_peak_rss()
    t0 = time.perf_counter()
    with FlopCounterMode(display=False) as fc:  # forward + backward FLOPs (bookkeeping only, no extra tensors)
        loss0 = step()
    first_s = time.perf_counter() - t0
    peaks = [peak_rss_mib()]
    head.zero_grad(set_to_none=False)
    times, losses, before = [], [], []
    for _ in range(spec["reps"]):
        before.append(rss_mib())
        reset_peak_rss()
        t0 = time.perf_counter()
        losses.append(step())
        times.append(time.perf_counter() - t0)
        peaks.append(peak_rss_mib())
        head.zero_grad(set_to_none=False)
    peak = max(p for p in peaks if p is not None) if peaks[0] is not None else None
    rss_before = baseline
    params = sum(p.numel() for p in head.parameters())
    pred_params = sum(p.numel() for p in head.future_prediction.parameters())
    return {"variant": spec["variant"], "shape": shape.name, "times_s": times, "first_step_s": first_s,
            "loss_first": loss0, "losses": losses, "rss_before_steps_mib": before, "peaks_mib": peaks,
            "rss_before_mib": rss_before, "peak_rss_mib": peak,
            "peak_delta_mib": (peak - rss_before) if (peak is not None and rss_before is not None and can_reset) else None,
            "hwm_reset": can_reset, "params": params, "predictor_params": pred_params,
            "gflop_step": fc.get_total_flops() / 1e9}


def run_variant(variant: str, shape: FutureShape, reps: int, threads: int | None, mmap_malloc: bool = False
                ) -> dict[str, Any]:
    spec = {"variant": variant, "shape": asdict(shape), "reps": reps, "threads": threads}
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    if mmap_malloc:  # every block >= 256 KiB mmapped and unmapped on free: RSS = live memory (slow, page faults)
        env["MALLOC_MMAP_THRESHOLD_"] = "262144"
    proc = subprocess.run([sys.executable, "-m", "bench.future", "--worker", json.dumps(spec)],
                          capture_output=True, text=True, env=env, cwd=os.path.dirname(os.path.dirname(__file__)))
    if proc.returncode != 0:
        raise RuntimeError(f"future-bench worker {variant}/{shape.name} failed:\n{proc.stderr[-4000:]}")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    ts = sorted(res["times_s"])
    res["min_s"], res["median_s"] = ts[0], ts[len(ts) // 2] if len(ts) % 2 else 0.5 * (ts[len(ts) // 2 - 1] + ts[len(ts) // 2])
    return res


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--shapes", default="nano,tiny-reduced", type=cli_args.comma_list_of(*SHAPES),
                   help="comma list of: " + ", ".join(SHAPES))
    p.add_argument("--variants", default=",".join(VARIANTS), type=cli_args.comma_list_of(*VARIANTS),
                   help="comma list of: " + ", ".join(VARIANTS))
    p.add_argument("--size", type=cli_args.int_at_least(8, 4096), default=None,
                   help="override the BEV size of every shape")
    p.add_argument("--mmap-malloc", action="store_true",
                   help="run the workers with MALLOC_MMAP_THRESHOLD_=256KiB so freed blocks leave the RSS at once "
                        "(RSS peak = live-memory peak; times are then not representative)")


def main(args: argparse.Namespace) -> int:
    reps = 1 if args.quick else (args.reps or 3)
    names = ["quick"] if args.quick else [s for s in args.shapes.split(",") if s]
    variants = ["iterative_flow", "fiery"] if args.quick else [v for v in args.variants.split(",") if v]
    rows: list[dict[str, Any]] = []
    for name in names:
        shape = SHAPES[name]
        if args.size:
            shape = FutureShape(shape.name, shape.channels, shape.latent_dim, args.size, shape.n_future)
        for v in variants:
            r = run_variant(v, shape, reps, args.threads, args.mmap_malloc)
            r["shape_desc"] = f"{shape.channels} ch, latent {shape.latent_dim}, {shape.size}x{shape.size}, " \
                              f"{shape.n_future} future"
            rows.append(r)

    def get(shape: str, variant: str) -> dict[str, Any] | None:
        return next((r for r in rows if r["shape"] == shape and r["variant"] == variant), None)

    ratios: dict[str, dict[str, float | None]] = {}
    for name in names:
        it, fi = get(name, "iterative_flow"), get(name, "fiery")
        if it and fi:
            ratios[name] = {
                "memory_ratio_iterflow_vs_fiery": (it["peak_delta_mib"] / fi["peak_delta_mib"]
                                                   if it["peak_delta_mib"] and fi["peak_delta_mib"] else None),
                "peak_rss_ratio": it["peak_rss_mib"] / fi["peak_rss_mib"] if it["peak_rss_mib"] else None,
                "time_ratio_iterflow_vs_fiery": it["median_s"] / fi["median_s"],
            }
    head_shape = "tiny-reduced" if "tiny-reduced" in ratios else next(iter(ratios), None)
    res = {"bench": "future", "quick": bool(args.quick), "reps": reps, "mmap_malloc": bool(args.mmap_malloc), "machine": machine(), "results": rows,
           "ratios": ratios, "headline_shape": head_shape,
           "memory_ratio_iterflow_vs_fiery": ratios[head_shape]["memory_ratio_iterflow_vs_fiery"] if head_shape else None,
           "time_ratio_iterflow_vs_fiery": ratios[head_shape]["time_ratio_iterflow_vs_fiery"] if head_shape else None,
           "paper_memory_ratio": 12.0 / 22.0}
    emit(res, args, render)
    return 0


def render(res: dict[str, Any]) -> str:
    rows = res["results"]
    lines = [f"## Motion decoder training step ({res['reps']} timed steps per variant, each variant in a fresh "
             f"process; {res['machine']['torch_threads']} threads)\n",
             table(["shape", "variant", "predictor params", "GFLOP fwd+bwd", "min s", "median s", "RSS before MiB",
                    "peak RSS MiB", "peak - before MiB"],
                   [[r["shape"] + f" ({r['shape_desc']})", r["variant"], f"{r['predictor_params']:,}", r["gflop_step"],
                     r["min_s"], r["median_s"], r["rss_before_mib"], r["peak_rss_mib"], r["peak_delta_mib"]]
                    for r in rows])]
    for name, rr in res["ratios"].items():
        m = rr["memory_ratio_iterflow_vs_fiery"]
        lines.append(f"\n{name}: memory (peak - before) iterative_flow / fiery = "
                     f"{'n/a' if m is None else f'{m:.2f}'} (paper, whole model on GPU: {12 / 22:.2f}); "
                     f"time ratio {rr['time_ratio_iterflow_vs_fiery']:.2f}")
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        print(json.dumps(_worker(json.loads(sys.argv[2]))))
    else:
        raise SystemExit("usage: python -m bench.future --worker SPEC_JSON (use `beverse bench future`)")
