"""The ``beverse`` command line: one sub-command per module, each with ``add_arguments`` and ``main``."""
from __future__ import annotations

import argparse
import importlib
import os
import sys

# OpenMP threads that spin while waiting burn the other core whenever anything else runs on these small machines
# (measured: a nano streaming frame 2.4-5.9 s with the default policy under load, 0.82 s with PASSIVE; bench/README).
# Must be set before torch is imported; a user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

# sub-command -> (module implementing add_arguments(parser) and main(args) -> int, help)
COMMANDS: dict[str, tuple[str, str]] = {
    "info": ("beverse.info", "model summary: parameters, state-dict keys, GFLOPs"),
    "generate": ("beverse.synth.cli", "write a synthetic nuScenes-schema dataroot"),
    "train": ("beverse.train", "train a preset"),
    "eval": ("beverse.evaluate", "evaluate a checkpoint (det / map / motion metrics)"),
    "export": ("beverse.export", "write a training checkpoint's weights as a small (fp16) file"),
    "serve": ("app.cli", "run BEVerse Studio (FastAPI + viser + rerun)"),
    "record": ("viewers.record_cli", "write a rerun .rrd recording of a scene, or one per scene of a split"),
    "export-video": ("viewers.video", "write an MP4 of a scene for stakeholders (cameras, top-down, BEV, legend)"),
    "bench": ("bench.cli", "run a benchmark"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="beverse", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        build_parser().parse_args(argv)  # prints usage / error and exits
        return 2
    name, rest = argv[0], argv[1:]
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"beverse {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)
    try:
        args = parser.parse_args(rest)  # a bad value: one "error: argument --flag: ..." line (beverse.cli_args)
    except SystemExit as exc:  # argparse exits 2 on errors, 0 after --help
        return exc.code if isinstance(exc.code, int) else 2
    return int(module.main(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
