"""``beverse bench train``: one training step (forward, fp32 losses, backward, clip, AdamW) in fp32 and in bf16
autocast, interleaved in the same process on the same batch; prints ``bf16_step_speedup`` = fp32 step / bf16 step,
and ``channels_last_step_speedup`` = fp32 step of a trainer with standard-layout conv weights
(``--contiguous-weights``) / fp32 step of the default (channels-last) trainer.

The batch is real: ``--batch-size`` (default 2, the demo recipe's) training samples of ``--dataroot`` (default the
bundled ``sample_data``) with their labels and depth targets, collated once (data loading is not timed). The step
is the demo recipe's (``--depth-weight 1.0 --no-past-grad``; ``--past-grad`` / ``--depth-weight 0`` change it).
The same trainer runs both precisions (the weights move a little between steps; the cost does not depend on them).

bf16 is only fast on a CPU with native bf16 arithmetic (AMX-BF16 / AVX512-BF16: ``cpu_bf16`` in the result);
elsewhere oneDNN emulates it and the "speed-up" is below 1.
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

from bench.common import emit, interleaved, machine, peak_rss_mib, table
from bench.e2e import quick_config
from beverse.config import get_config
from beverse.data.dataset import BEVerseDataset, collate
from beverse.data.versions import resolve_version
from beverse.loading import add_runtime_arguments, resolve_device
from beverse.precision import Precision, cpu_has_bf16
from beverse.train import Trainer, parse_args

REPO = Path(__file__).resolve().parents[1]
SAMPLE_DATA = REPO / "sample_data"
TARGET_SPEEDUP = 1.8


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="nano", help="preset (default nano)")
    p.add_argument("--dataroot", default=str(SAMPLE_DATA), help="nuScenes-schema dataroot (default sample_data)")
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--depth-weight", type=float, default=1.0)
    p.add_argument("--past-grad", action="store_true", help="past frames with autograd (the recipe has none)")
    add_runtime_arguments(p, default_precision="bf16")  # --precision: the low precision timed against fp32


def main(args: argparse.Namespace) -> int:
    device = resolve_device(args.device)
    low = Precision.FP16 if args.precision == "fp16" else Precision.BF16
    reps = 1 if args.quick else (args.reps or 3)
    warmup = 0 if args.quick else 1
    cfg = quick_config(args.config) if args.quick else get_config(args.config)
    version = resolve_version(args.dataroot)
    dataset = BEVerseDataset(args.dataroot, version, cfg, None, train=True, seed=0,
                             depth_targets=args.depth_weight > 0)
    batch = collate([dataset[i] for i in range(args.batch_size)])
    with tempfile.TemporaryDirectory() as out:
        argv = ["--config", args.config, "--dataroot", args.dataroot, "--out", out, "--batch-size",
                str(args.batch_size), "--max-iters", "1000", "--depth-weight", str(args.depth_weight),
                "--device", str(device), "--precision", "fp32"] + ([] if args.past_grad else ["--no-past-grad"])
        trainer = Trainer(cfg, parse_args(argv), dataset=dataset)
        plain = Trainer(cfg, parse_args(argv + ["--contiguous-weights"]), dataset=dataset)

        def step(precision: Precision, runner: Trainer = trainer):
            def run() -> None:
                runner.precision = precision
                runner.train_step(batch)
            return run

        t = interleaved({"fp32": step(Precision.FP32), "bf16": step(low),
                         "fp32_contiguous": step(Precision.FP32, plain)}, reps=reps, warmup=warmup)
    res: dict[str, Any] = {
        "bench": "train", "config": cfg.name, "device": str(device), "low_precision": low.value, "quick": bool(args.quick), "reps": reps, "warmup": warmup,
        "batch_size": args.batch_size, "depth_weight": args.depth_weight, "past_grad": bool(args.past_grad),
        "fp32_step_s": t["fp32"].as_dict(), "bf16_step_s": t["bf16"].as_dict(),
        "bf16_step_speedup": t["fp32"].median / t["bf16"].median,
        "bf16_step_speedup_min": t["fp32"].min / t["bf16"].min,
        "fp32_contiguous_step_s": t["fp32_contiguous"].as_dict(),
        "channels_last_step_speedup": t["fp32_contiguous"].median / t["fp32"].median,
        "target_bf16_step_speedup": TARGET_SPEEDUP, "cpu_bf16": cpu_has_bf16(),
        "peak_rss_mib": peak_rss_mib(), "machine": machine(),
    }
    emit(res, args, render)
    return 0


def render(r: dict[str, Any]) -> str:
    rows = [[p, r[f"{p}_step_s"]["min"], r[f"{p}_step_s"]["median"]] for p in ("fp32", "bf16", "fp32_contiguous")]
    return "\n".join([f"training step, {r['config']}, batch {r['batch_size']} ({r['reps']} reps, interleaved):", "",
                      table(["precision", "min (s)", "median (s)"], rows), "",
                      f"bf16_step_speedup {r['bf16_step_speedup']:.2f} (target >= {r['target_bf16_step_speedup']}; "
                      f"CPU with native bf16: {r['cpu_bf16']})",
                      f"channels_last_step_speedup {r['channels_last_step_speedup']:.2f} (fp32 with NCHW conv weights "
                      "/ fp32 with the trainer's channels-last weights)"])
