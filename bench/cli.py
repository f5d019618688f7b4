"""``beverse bench {pool,future,e2e,viewer,load,studio,data,train,boxes,velocity-cue}``: benchmarks (not tests; timings are reported, never asserted).

``--json`` prints exactly one JSON object; ``--quick`` runs tiny sizes with one repetition (smoke tests).
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import sys

from bench import common
from beverse import cli_args
from bench.common import setup_threads

BENCHES = {
    "pool": ("bench.pool", "BEV pooling: CSR plan vs LSS cumsum trick vs naive scatter-add"),
    "future": ("bench.future", "motion decoder training step: IterativeFlow vs FIERY future prediction"),
    "e2e": ("bench.e2e", "per-stage times, GFLOPs, streaming and single-task re-decode"),
    "viewer": ("bench.viewer", "build and push one frame to viser and rerun"),
    "load": ("bench.load", "16 concurrent clients against one studio API server: req/s, p50/p99, errors, RSS"),
    "data": ("bench.data", "open a dataroot's tables: index build / second open / plain reader / devkit, peak RSS "
                           "per subprocess, and loader-worker RSS over 200 batches"),
    "train": ("bench.train", "one training step (batch 2, real labels) in fp32 and bf16 autocast: bf16_step_speedup"),
    "boxes": ("bench.boxes", "predicted boxes shown per keyframe with and without the display de-duplication, and "
                             "the keyframe-to-keyframe jumps of that count (counts, not timings)"),
    "velocity-cue": ("bench.velocity_cue", "a small CNN probe trained on the frozen model's BEV stages under BEV "
                                           "flips: is the motion of objects readable, and at which stage (not a timing)"),
    "studio": ("bench.studio", "a fixed sequence of user actions through the real studio pipeline: grid change, "
                               "sample step, display toggle and probe latencies"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", required=True)
    for name, (module, help_text) in BENCHES.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--json", action="store_true", help="print exactly one JSON object")
        p.add_argument("--quick", action="store_true", help="tiny sizes, 1 repetition (smoke test)")
        p.add_argument("--reps", type=cli_args.positive_int, default=None,
                       help="timed repetitions (default per benchmark)")
        p.add_argument("--threads", type=cli_args.int_at_least(1, 1024), default=None,
                       help="torch threads (default: torch's)")
        p.add_argument("--save", type=cli_args.creatable_file, default=None, metavar="PATH",
                       help="also write the result object to PATH (JSON)")
        importlib.import_module(module).add_arguments(p)


def main(args: argparse.Namespace) -> int:
    setup_threads(args.threads)
    module = importlib.import_module(BENCHES[args.bench][0])
    if not args.json:
        return int(module.main(args) or 0)
    # --json: the one JSON object goes to the real stdout, anything else printed meanwhile (viser's banner, ...)
    # goes to stderr
    common.JSON_STREAM = sys.stdout
    try:
        with contextlib.redirect_stdout(sys.stderr):
            return int(module.main(args) or 0)
    finally:
        common.JSON_STREAM = None
