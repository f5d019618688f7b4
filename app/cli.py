"""``beverse serve``: BEVerse Studio (FastAPI JSON API + viser 3D viewer + live rerun web viewer).

Start-up order: every flag is checked by argparse (one ``error:`` line, exit 2); then every port (an explicit busy
port is an error naming its flag, a busy default is replaced by a free port and printed); then the model, the
dataset and the viewers. Everything started is registered on one :class:`contextlib.ExitStack` the moment it
starts, and SIGTERM / SIGINT / SIGHUP unwind that stack (uvicorn re-raises the signal after its own shutdown; the
handler installed here turns it into an exception), so no exit path leaves the rerun child behind. The rerun child
also dies with this process if it is SIGKILLed (``PR_SET_PDEATHSIG``).
"""
from __future__ import annotations

import argparse
import contextlib
import signal
import socket
import sys
import threading
from pathlib import Path
from typing import Iterator

import uvicorn

from beverse import cli_args
from beverse.checkpoint import CheckpointError

DEFAULT_DATAROOT = Path("sample_data")
DEFAULT_VERSION = "v1.0-mini"
DEFAULT_CHECKPOINT = Path("sample_data/checkpoints/nano.pth")
DEFAULT_PORTS = {"--port": 8000, "--viser-port": 8080, "--rerun-port": 9090, "--rerun-grpc-port": 9876}
DEFAULT_RECORDINGS_QUOTA_MB = 1024
EXIT_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
GRACEFUL_SHUTDOWN_S = 10


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from beverse.config import PRESETS
    from viewers.rerun_live import DEFAULT_MEMORY_LIMIT
    from app.worker import DEFAULT_MAX_PENDING

    parser.add_argument("--dataroot", type=Path, default=DEFAULT_DATAROOT, help="nuScenes-schema dataroot")
    parser.add_argument("--version", default=DEFAULT_VERSION, help="table folder inside the dataroot")
    parser.add_argument("--split", default=None, help="split name (default: all scenes)")
    parser.add_argument("--config", default="nano", type=cli_args.choice_of(*PRESETS),
                        help=f"model preset: {', '.join(PRESETS)}")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help=f"weights (default: {DEFAULT_CHECKPOINT} if it exists, else random weights)")
    parser.add_argument("--host", type=cli_args.host, default="127.0.0.1", help="bind address of every server")
    ports = ((
        "--port", "HTTP API / landing page"), ("--viser-port", "viser 3D viewer"),
        ("--rerun-port", "rerun web viewer (HTTP)"), ("--rerun-grpc-port", "rerun live stream (gRPC proxy)"))
    for flag, what in ports:
        parser.add_argument(flag, type=cli_args.port, default=None,
                            help=f"{what} (default {DEFAULT_PORTS[flag]}, or a free port if that one is taken; "
                                 f"0 = any free port; a port given here must be free)")
    parser.add_argument("--no-viser", action="store_true", help="do not start the viser viewer")
    parser.add_argument("--no-rerun", action="store_true", help="do not start the rerun web viewer")
    parser.add_argument("--recordings", type=cli_args.creatable_dir, default=Path("recordings"),
                        help="folder for .rrd files (created if missing)")
    parser.add_argument("--recordings-quota-mb", type=cli_args.megabytes, default=DEFAULT_RECORDINGS_QUOTA_MB,
                        help="bytes the recordings folder may hold; past it POST /api/recordings answers 507 "
                             f"(default {DEFAULT_RECORDINGS_QUOTA_MB} MiB)")
    parser.add_argument("--cache-mb", type=cli_args.megabytes, default=1024, help="stage cache budget (MiB)")
    parser.add_argument("--max-queue", type=cli_args.int_at_least(1, 10_000), default=DEFAULT_MAX_PENDING,
                        help="HTTP model requests queued or running at once; past it 503 with Retry-After "
                             f"(default {DEFAULT_MAX_PENDING})")
    parser.add_argument("--threads", type=cli_args.int_at_least(1, 1024), default=None,
                        help="torch CPU threads (default: up to 2)")
    parser.add_argument("--raw-boxes", action="store_true",
                        help="draw the boxes as the official post-processing decodes them (no display-only removal of "
                             "duplicates, docs/DEMO_MODEL_DEFECTS.md)")
    parser.add_argument("--no-prefetch", action="store_true",
                        help="do not compute the next keyframe of an idle viser tab's scene in the background")
    parser.add_argument("--rerun-memory-limit", type=cli_args.percent_or_bytes, default=DEFAULT_MEMORY_LIMIT,
                        help="memory the rerun child may use for the live stream before it drops the oldest data "
                             f"(rerun's --server-memory-limit: N%% of the RAM or a size like 2GB; "
                             f"default {DEFAULT_MEMORY_LIMIT.replace('%', '%%')})")
    parser.add_argument("--allow-remote", action="store_true",
                        help="allow a non-loopback --host: the API and viser then accept connections from the "
                             "network and require the access token printed at start (rerun stays on 127.0.0.1)")
    parser.add_argument("--require-token", action="store_true",
                        help="require the access token on loopback too (a machine shared with other users)")
    parser.add_argument("--allow-host", action="append", type=cli_args.host, default=[], metavar="NAME",
                        help="also accept requests whose Host / Origin names NAME (repeatable; e.g. a name that "
                             "points at this machine)")
    try:
        from beverse.loading import add_runtime_arguments
    except ImportError:  # the runtime options arrive with beverse.loading
        return
    add_runtime_arguments(parser, default_precision="fp32")


class Terminated(BaseException):
    """A termination signal arrived (raised by the handler so that every ``finally`` / exit-stack callback runs)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _raise(signum: int, _frame: object) -> None:
    raise Terminated(signum)


@contextlib.contextmanager
def exit_on_signals() -> Iterator[None]:
    """Turn SIGTERM / SIGINT / SIGHUP into :class:`Terminated` in the main thread (while uvicorn runs, it has its
    own handlers; it restores these and re-raises the signal after its graceful shutdown)."""
    if threading.current_thread() is not threading.main_thread():  # embedded: signals are the host's business
        yield
        return
    old = {s: signal.signal(s, _raise) for s in EXIT_SIGNALS}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _listening_socket(host: str, port: int) -> socket.socket:
    """The API's socket, bound now and handed to uvicorn (nobody can take the port in between)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
        sock.listen(2048)
    except OSError:
        sock.close()
        raise
    sock.set_inheritable(False)
    return sock


def _url_host(host: str) -> str:
    import ipaddress

    try:
        if ipaddress.ip_address(host).is_unspecified:  # bound to every interface: name the machine
            return socket.gethostname()
    except ValueError:
        pass
    return f"[{host}]" if ":" in host else host


def main(args: argparse.Namespace) -> int:
    try:
        with exit_on_signals():
            return _serve(args)
    except Terminated as stop:  # everything started has been stopped by the exit stack
        print(f"beverse serve: stopped by {signal.Signals(stop.signum).name}", file=sys.stderr)
        return 128 + stop.signum


def _serve(args: argparse.Namespace) -> int:
    from app.security import AccessPolicy
    from app.server import (PortBusy, PortRequest, ServerOptions, build_studio, create_app, is_loopback,
                            plan_ports, set_torch_threads)
    from beverse.data.dataset import BEVerseDataset

    remote = not is_loopback(args.host)
    if remote:
        if not args.allow_remote:
            print(f"error: --host {args.host} is not a loopback address; pass --allow-remote to serve the studio "
                  f"to the network", file=sys.stderr)
            return 2
        print(f"WARNING: serving on {args.host}: anyone who can reach this machine and has the access token "
              f"printed below can use the studio, its API and its viewer", file=sys.stderr)
    if args.recordings.exists() and not args.recordings.is_dir():  # re-checked: it may have changed since parsing
        print(f"error: argument --recordings: {str(args.recordings)!r} is not a folder", file=sys.stderr)
        return 2
    wanted = [("--port", args.port)]
    if not args.no_viser:
        wanted.append(("--viser-port", args.viser_port))
    if not args.no_rerun:
        wanted += [("--rerun-port", args.rerun_port), ("--rerun-grpc-port", args.rerun_grpc_port)]
    rerun_host = "127.0.0.1" if remote else args.host  # rerun has no access control: never on the network
    try:
        plan = plan_ports(args.host, [PortRequest(f, DEFAULT_PORTS[f] if p is None else p, p is not None)
                                      for f, p in wanted if f not in ("--rerun-port", "--rerun-grpc-port")])
        if not args.no_rerun:
            rerun_plan = plan_ports(rerun_host, [PortRequest(f, DEFAULT_PORTS[f] if p is None else p, p is not None)
                                                 for f, p in wanted if f in ("--rerun-port", "--rerun-grpc-port")])
            clash = set(rerun_plan.ports.values()) & set(plan.ports.values())
            if clash:
                raise PortBusy("--rerun-port", rerun_host, min(clash), "used twice")
            plan.ports.update(rerun_plan.ports)
            plan.notes += rerun_plan.notes
    except PortBusy as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for note in plan.notes:
        print(note, file=sys.stderr)

    policy = AccessPolicy.create(args.host, args.allow_host, remote=remote,
                                 token=AccessPolicy.new_token() if remote or args.require_token else None,
                                 cookie_name=f"beverse_token_{plan.ports['--port']}")
    with contextlib.ExitStack() as stack:
        set_torch_threads(args.threads)
        checkpoint = args.checkpoint
        if checkpoint is None and DEFAULT_CHECKPOINT.is_file():
            checkpoint = DEFAULT_CHECKPOINT
        try:
            model, random_weights = _load(args, checkpoint)
        except (CheckpointError, KeyError, ValueError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        if random_weights:
            print("WARNING: no checkpoint found: the model runs with RANDOM WEIGHTS (the UI says so)",
                  file=sys.stderr)
        try:
            dataset = BEVerseDataset(args.dataroot, args.version, model.cfg, split=args.split, train=False)
        except Exception as exc:  # missing / corrupt dataroot: say which and stop
            print(f"error: cannot open the dataset at {args.dataroot} ({args.version}): {exc}", file=sys.stderr)
            return 2
        try:
            api_socket = _listening_socket(args.host, plan.ports["--port"])
        except OSError as exc:
            print(f"error: port {plan.ports['--port']} on {args.host} (--port) is not available "
                  f"({exc.strerror or exc}); pass another --port", file=sys.stderr)
            return 2
        stack.callback(api_socket.close)
        options = ServerOptions(
            host=args.host, port=plan.ports["--port"],
            viser_port=None if args.no_viser else plan.ports["--viser-port"],
            rerun_port=None if args.no_rerun else plan.ports["--rerun-port"],
            rerun_grpc_port=plan.ports.get("--rerun-grpc-port", DEFAULT_PORTS["--rerun-grpc-port"]),
            rerun_host=rerun_host, recordings=args.recordings, cache_bytes=args.cache_mb * 2 ** 20,
            recordings_quota_bytes=args.recordings_quota_mb * 2 ** 20, rerun_memory_limit=args.rerun_memory_limit,
            policy=policy, max_pending=args.max_queue, prefetch=not args.no_prefetch,
            raw_boxes=args.raw_boxes)
        label = f"{args.dataroot} ({args.version}, {len(dataset.scenes)} scenes)"
        try:
            studio, viser_app = build_studio(model, dataset, options, random_weights,
                                             None if checkpoint is None else str(checkpoint), label,
                                             on_start=stack.callback)
        except OSError as exc:  # e.g. the recordings folder cannot be created
            print(f"error: the studio did not start: {exc}", file=sys.stderr)
            return 2
        query = f"?token={policy.token}" if policy.token else ""
        print(f"BEVerse Studio: http://{_url_host(args.host)}:{options.port}/{query}   (API docs at /docs)",
              flush=True)
        if policy.token:
            print(f"  access token: {policy.token} (every request needs it: open the URL above once, or send "
                  f"'Authorization: Bearer <token>')", flush=True)
        if studio.links.viser:
            print(f"  viser 3D viewer: {studio.links.viser}", flush=True)
        if studio.links.rerun:
            where = " (no access token: rerun has no access control; on this machine only)" if policy.token else ""
            print(f"  rerun web viewer (live): {studio.links.rerun}{where}", flush=True)
        # a request still running 10 s after the signal is dropped (its cancellation token fires, so the model
        # stops at its next stage boundary); a second signal ends at once
        config = uvicorn.Config(create_app(studio, policy=policy), host=args.host, port=options.port,
                                log_level="warning", timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S)
        uvicorn.Server(config).run(sockets=[api_socket])
    return 0


def _load(args: argparse.Namespace, checkpoint: Path | None):
    """(model, random_weights) through :func:`app.server.build_model` (= :func:`beverse.loading.load_model`)."""
    from app.server import build_model

    runtime = {k: getattr(args, k) for k in ("device", "precision") if getattr(args, k, None) is not None}
    return build_model(args.config, checkpoint, **runtime)
