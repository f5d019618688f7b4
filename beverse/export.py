"""``beverse export``: a training checkpoint -> a small weights-only file (the demo checkpoint's format).

``beverse export --checkpoint runs/x/latest.pth --out sample_data/checkpoints/nano.pth --config nano --note "..."``
drops the optimizer and schedule state, stores floating weights as float16 (``--fp32`` keeps them), and checks
that the result loads strictly into the preset's model. ``--resumable`` keeps the schedule position (not the
optimizer moments): a small file a long CPU training run can be committed as and resumed from on another machine.
"""
from __future__ import annotations

import argparse

from beverse import cli_args
from beverse.config import PRESETS
from beverse.checkpoint import export_weights
from beverse.loading import load_model


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, type=cli_args.existing_file,
                        help="checkpoint written by `beverse train`")
    parser.add_argument("--out", required=True, type=cli_args.creatable_file, help="file to write (atomically)")
    parser.add_argument("--config", required=True, type=cli_args.choice_of(*PRESETS),
                        help="preset the weights belong to (checked by a strict load)")
    parser.add_argument("--note", default="", help="free text stored in the file's meta")
    parser.add_argument("--fp32", action="store_true", help="keep float32 storage")
    parser.add_argument("--resumable", action="store_true",
                        help="also keep the schedule position (iteration, one-cycle state; no optimizer moments): "
                             "`beverse train --resume OUT` continues the schedule from it")


def main(args: argparse.Namespace) -> int:
    size = export_weights(args.checkpoint, args.out, {"config": args.config, "note": args.note}, half=not args.fp32,
                          resumable=args.resumable)
    model = load_model(args.config, args.out, device="cpu", fuse=False).model  # strict: raises if it does not fit
    print(f"{args.out}: {size / 1e6:.1f} MB, {len(model.state_dict())} tensors, loads strictly into {args.config}")
    return 0
