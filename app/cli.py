"""``beverse serve``: BEVerse Studio (FastAPI JSON API + viser 3D viewer + live rerun web viewer)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import uvicorn

from beverse.checkpoint import CheckpointError

DEFAULT_DATAROOT = Path("sample_data")
DEFAULT_VERSION = "v1.0-mini"
DEFAULT_CHECKPOINT = Path("sample_data/checkpoints/nano.pth")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataroot", type=Path, default=DEFAULT_DATAROOT, help="nuScenes-schema dataroot")
    parser.add_argument("--version", default=DEFAULT_VERSION, help="table folder inside the dataroot")
    parser.add_argument("--split", default=None, help="split name (default: all scenes)")
    parser.add_argument("--config", default="nano", help="model preset")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help=f"weights (default: {DEFAULT_CHECKPOINT} if it exists, else random weights)")
    parser.add_argument("--host", default="127.0.0.1", help="bind address of every server")
    parser.add_argument("--port", type=int, default=8000, help="HTTP API / landing page")
    parser.add_argument("--viser-port", type=int, default=8080)
    parser.add_argument("--rerun-port", type=int, default=9090, help="rerun web viewer (HTTP)")
    parser.add_argument("--rerun-grpc-port", type=int, default=9876, help="rerun live stream (gRPC proxy)")
    parser.add_argument("--no-viser", action="store_true", help="do not start the viser viewer")
    parser.add_argument("--no-rerun", action="store_true", help="do not start the rerun web viewer")
    parser.add_argument("--recordings", type=Path, default=Path("recordings"), help="folder for .rrd files")
    parser.add_argument("--cache-mb", type=int, default=1024, help="stage cache budget")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: up to 2)")
    parser.add_argument("--allow-remote", action="store_true",
                        help="allow a non-loopback --host (the servers then accept connections from the network)")


def main(args: argparse.Namespace) -> int:
    from app.server import (ServerOptions, build_model, build_studio, create_app, is_loopback,
                            set_torch_threads)
    from beverse.data.dataset import BEVerseDataset

    if not is_loopback(args.host):
        if not args.allow_remote:
            print(f"error: --host {args.host} is not a loopback address; pass --allow-remote to serve the studio "
                  f"to the network", file=sys.stderr)
            return 2
        print(f"WARNING: serving on {args.host}: anyone who can reach this machine can use the studio, its API and "
              f"its viewers (there is no authentication)", file=sys.stderr)
    set_torch_threads(args.threads)
    checkpoint = args.checkpoint
    if checkpoint is None and DEFAULT_CHECKPOINT.is_file():
        checkpoint = DEFAULT_CHECKPOINT
    try:
        model, random_weights = build_model(args.config, checkpoint)
    except (CheckpointError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if random_weights:
        print("WARNING: no checkpoint found: the model runs with RANDOM WEIGHTS (the UI says so)", file=sys.stderr)
    try:
        dataset = BEVerseDataset(args.dataroot, args.version, model.cfg, split=args.split, train=False)
    except Exception as exc:  # missing / corrupt dataroot: say which and stop
        print(f"error: cannot open the dataset at {args.dataroot} ({args.version}): {exc}", file=sys.stderr)
        return 2
    options = ServerOptions(host=args.host, port=args.port, viser_port=None if args.no_viser else args.viser_port,
                            rerun_port=None if args.no_rerun else args.rerun_port,
                            rerun_grpc_port=args.rerun_grpc_port, recordings=args.recordings,
                            cache_bytes=args.cache_mb * 2 ** 20)
    label = f"{args.dataroot} ({args.version}, {len(dataset.scenes)} scenes)"
    studio, viser_app = build_studio(model, dataset, options, random_weights,
                                     None if checkpoint is None else str(checkpoint), label)
    print(f"BEVerse Studio: http://{args.host}:{args.port}/   (API docs at /docs)")
    if studio.links.viser:
        print(f"  viser 3D viewer: {studio.links.viser}")
    if studio.links.rerun:
        print(f"  rerun web viewer (live): {studio.links.rerun}")
    try:
        uvicorn.run(create_app(studio), host=args.host, port=args.port, log_level="warning")
    finally:
        if viser_app is not None:
            viser_app.stop()
        studio.close()
    return 0
