"""Assemble and run the studio's servers: FastAPI (uvicorn), viser and the live rerun viewer, in one process.

``StudioServers`` starts uvicorn on a background thread (tests, embedding); the CLI runs uvicorn in the main
thread instead. Every server binds the given host (loopback by default) and every one is guarded by the same
:class:`app.security.AccessPolicy` (Host allow-list, Origin checks, optional token). A viewer that fails to start
(port taken, rerun missing) is reported (:attr:`ViewerLinks.problems`, the landing page, ``/api/health``) and the
API serves on without it.
"""
from __future__ import annotations

import errno
import ipaddress
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
import uvicorn

from beverse.loading import load_model
from beverse.model.beverse import BEVerse
from beverse.postprocess.display import DisplayDedupConfig
from app.api import create_app
from app.dataset_view import DatasetView, SampleSource
from app.recordings import DEFAULT_QUOTA_BYTES, RecordingStore
from app.security import AccessPolicy, install_viser_guard
from app.worker import DEFAULT_MAX_PENDING
from app.session import DEFAULT_CACHE_BYTES, ModelSession
from app.studio import Studio, ViewerLinks
from viewers.frame_builder import FrameOptions
from viewers.rerun_live import DEFAULT_MEMORY_LIMIT, RerunLive
from viewers.viser_app import StudioViser


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def build_model(config: str, checkpoint: str | Path | None, device: str = "cpu",
                precision: str = "fp32") -> tuple[BEVerse, bool]:
    """The model in eval mode and whether it has random weights (``checkpoint`` None); see
    :func:`beverse.loading.load_model`."""
    loaded = load_model(config, checkpoint, device=device, precision=precision)
    return loaded.model, loaded.random_weights


@dataclass
class ServerOptions:
    host: str = "127.0.0.1"
    port: int = 8000
    viser_port: int | None = 8080
    rerun_port: int | None = 9090
    rerun_grpc_port: int = 9876
    recordings: Path = Path("recordings")
    cache_bytes: int = DEFAULT_CACHE_BYTES
    recordings_quota_bytes: int = DEFAULT_QUOTA_BYTES
    rerun_memory_limit: str = DEFAULT_MEMORY_LIMIT
    rerun_host: str | None = None
    """Bind address of the rerun child (default: ``host``); rerun has no access control, so a remote studio keeps
    it on loopback."""
    policy: AccessPolicy | None = None
    """Who may use the servers (default: the loopback policy of ``host``)."""
    max_pending: int = DEFAULT_MAX_PENDING
    """HTTP model requests queued or running at once (past it: 503 + Retry-After)."""
    prefetch: bool = True
    """A viser tab that is idle has the next keyframe of its scene computed in the background (:class:`app.studio.Studio`)."""
    raw_boxes: bool = False
    """Show the official post-processing's boxes as decoded (no display de-duplication: :class:`viewers.frame_builder.FrameOptions`)."""

    def access_policy(self) -> AccessPolicy:
        return self.policy if self.policy is not None else AccessPolicy.create(self.host)


# -- ports ------------------------------------------------------------------------------------------------------

class PortBusy(OSError):
    """A port the user asked for explicitly is taken; names the flag to change."""

    def __init__(self, flag: str, host: str, port: int, reason: str) -> None:
        super().__init__(errno.EADDRINUSE, f"port {port} on {host} ({flag}) is not available ({reason}); "
                                           f"pass another {flag} (or {flag} 0 for any free port)")
        self.flag, self.port = flag, port

    def __str__(self) -> str:
        return str(self.args[1])


def probe_port(host: str, port: int) -> str | None:
    """None if a server could listen on ``host:port`` now, else why not (e.g. 'Address already in use')."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn, viser and rerun bind
        try:
            s.bind((host, port))  # (no listen: nothing is ever accepted here; Linux refuses the bind already)
        except OSError as exc:
            return exc.strerror or str(exc)
    return None


def free_port(host: str = "127.0.0.1", avoid: set[int] = frozenset()) -> int:
    """A port nothing listens on now (the OS picks it), not in ``avoid``."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    for _ in range(50):
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.bind((host, 0))
            port = s.getsockname()[1]
        if port not in avoid:
            return port
    raise OSError(errno.EADDRINUSE, "no free port found")


@dataclass
class PortRequest:
    flag: str
    port: int
    explicit: bool
    """False: the user left the flag at its default, so a busy port is replaced by a free one."""


@dataclass
class PortPlan:
    ports: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    """One line per default port that was busy and replaced."""


def plan_ports(host: str, requests: list[PortRequest]) -> PortPlan:
    """Check every port before anything starts: an explicit busy port raises :class:`PortBusy` naming its flag; a
    busy default port (or 0) becomes a free port, with a note. The ports returned are distinct."""
    plan, taken = PortPlan(), set()
    for r in requests:
        reason = None if r.port == 0 else ("used twice" if r.port in taken else probe_port(host, r.port))
        if reason is None and r.port != 0:
            plan.ports[r.flag] = r.port
        elif r.explicit and r.port != 0:
            raise PortBusy(r.flag, host, r.port, reason or "")
        else:
            port = free_port(host, taken)
            plan.ports[r.flag] = port
            if r.port != 0:
                plan.notes.append(f"note: port {r.port} ({r.flag}, the default) is not available ({reason}); "
                                  f"using {port} instead")
        taken.add(plan.ports[r.flag])
    return plan


def build_studio(model: BEVerse, dataset: SampleSource, options: ServerOptions, random_weights: bool,
                 checkpoint: str | None = None, dataset_label: str = "",
                 on_start: Callable[[Callable[[], None]], None] | None = None) -> tuple[Studio, StudioViser | None]:
    """Session + studio + (optional) live rerun viewer and viser server, all bound to ``options.host``.

    A viewer that cannot start is left out: the reason goes to stderr and to ``studio.links.problems``.
    ``on_start(stop)`` is called with the stop function of everything started, as soon as it has started (the CLI
    registers them on its exit stack, so a failure later in the start-up still ends them)."""
    register = on_start or (lambda _: None)
    frame_options = FrameOptions(display_dedup=DisplayDedupConfig(enabled=not options.raw_boxes))
    session = ModelSession(model, DatasetView(dataset), options.cache_bytes, frame_options=frame_options,
                           random_weights=random_weights, checkpoint=checkpoint)
    policy = options.access_policy()
    live = None
    links = ViewerLinks()
    if options.rerun_port is not None:
        try:
            live = RerunLive(options.rerun_host or options.host, options.rerun_port, options.rerun_grpc_port,
                             memory_limit=options.rerun_memory_limit)
            register(live.stop)
            live.start()
            links.rerun = live.viewer_url
        except Exception as exc:  # a port in use, rerun missing, ...: run without the rerun viewer
            links.problems["rerun"] = f"the rerun web viewer did not start: {exc}"
            print(f"WARNING: {links.problems['rerun']}; continuing without it", file=sys.stderr)
            live = None
    studio = Studio(session, RecordingStore(options.recordings, quota_bytes=options.recordings_quota_bytes), live,
                    links, dataset_label, max_pending=options.max_pending, prefetch=options.prefetch)
    register(studio.close)
    viser_app = None
    if options.viser_port is not None:
        install_viser_guard(options.viser_port, policy) if options.viser_port else install_viser_guard()
        try:
            viser_app = StudioViser(studio, options.host, options.viser_port)
        except Exception as exc:
            links.problems["viser"] = f"the viser viewer did not start: {exc}"
            print(f"WARNING: {links.problems['viser']}; continuing without it", file=sys.stderr)
        else:
            register(viser_app.stop)
            install_viser_guard(viser_app.port, policy)  # the port bound (0, or viser moved past a busy one)
            query = f"?token={policy.token}" if policy.token else ""
            links.viser = f"http://{_url_host(options.host)}:{viser_app.port}/{query}"
    return studio, viser_app


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


class StudioServers:
    """The API server on a background thread plus the studio's viewers; ``stop()`` closes everything."""

    def __init__(self, studio: Studio, viser_app: StudioViser | None, host: str = "127.0.0.1", port: int = 8000,
                 policy: AccessPolicy | None = None):
        self.studio, self.viser = studio, viser_app
        self.host = host
        self.app = create_app(studio, policy=AccessPolicy.create(host) if policy is None else policy)
        self._uvicorn = uvicorn.Server(uvicorn.Config(self.app, host=host, port=port, log_level="warning"))
        self._thread = threading.Thread(target=self._uvicorn.run, name="uvicorn", daemon=True)

    @property
    def url(self) -> str:
        port = self._uvicorn.servers[0].sockets[0].getsockname()[1] if self._uvicorn.servers else 0
        return f"http://{self.host}:{port}"

    def start(self, timeout: float = 20.0) -> "StudioServers":
        self._thread.start()
        t0 = time.monotonic()
        while not self._uvicorn.started:
            if time.monotonic() - t0 > timeout or not self._thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        self._uvicorn.should_exit = True
        self._thread.join(timeout=10)
        if self.viser is not None:
            self.viser.stop()
        self.studio.close()


def set_torch_threads(n: int | None = None) -> None:
    torch.set_num_threads(n or min(torch.get_num_threads(), 2))
