"""Assemble and run the studio's servers: FastAPI (uvicorn), viser and the live rerun viewer, in one process.

``StudioServers`` starts uvicorn on a background thread (tests, embedding); the CLI runs uvicorn in the main
thread instead. Every server binds the given host (loopback by default).
"""
from __future__ import annotations

import ipaddress
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import uvicorn

from beverse.checkpoint import load_checkpoint
from beverse.config import get_config
from beverse.model.beverse import BEVerse
from app.api import create_app
from app.dataset_view import DatasetView, SampleSource
from app.recordings import RecordingStore
from app.session import DEFAULT_CACHE_BYTES, ModelSession
from app.studio import Studio, ViewerLinks
from viewers.rerun_live import RerunLive
from viewers.viser_app import StudioViser


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def build_model(config: str, checkpoint: str | Path | None) -> tuple[BEVerse, bool]:
    """The model in eval mode and whether it has random weights (``checkpoint`` None or missing)."""
    model = BEVerse(get_config(config)).eval()
    if checkpoint is None:
        return model, True
    load_checkpoint(model, checkpoint, strict=True)
    return model, False


@dataclass
class ServerOptions:
    host: str = "127.0.0.1"
    port: int = 8000
    viser_port: int | None = 8080
    rerun_port: int | None = 9090
    rerun_grpc_port: int = 9876
    recordings: Path = Path("recordings")
    cache_bytes: int = DEFAULT_CACHE_BYTES


def build_studio(model: BEVerse, dataset: SampleSource, options: ServerOptions, random_weights: bool,
                 checkpoint: str | None = None, dataset_label: str = "") -> tuple[Studio, StudioViser | None]:
    """Session + studio + (optional) live rerun viewer and viser server, all bound to ``options.host``."""
    session = ModelSession(model, DatasetView(dataset), options.cache_bytes, random_weights=random_weights,
                           checkpoint=checkpoint)
    live = None
    links = ViewerLinks()
    if options.rerun_port is not None:
        try:
            live = RerunLive(options.host, options.rerun_port, options.rerun_grpc_port).start()
            links.rerun = live.viewer_url
        except (OSError, RuntimeError, TimeoutError) as exc:  # e.g. a port in use: run without the rerun viewer
            print(f"WARNING: the rerun web viewer did not start ({exc}); continuing without it", file=sys.stderr)
            live = None
    studio = Studio(session, RecordingStore(options.recordings), live, links, dataset_label)
    viser_app = None
    if options.viser_port is not None:
        viser_app = StudioViser(studio, options.host, options.viser_port)
        links.viser = f"http://{options.host}:{viser_app.port}/"
    return studio, viser_app


class StudioServers:
    """The API server on a background thread plus the studio's viewers; ``stop()`` closes everything."""

    def __init__(self, studio: Studio, viser_app: StudioViser | None, host: str = "127.0.0.1", port: int = 8000):
        self.studio, self.viser = studio, viser_app
        self.host = host
        self.app = create_app(studio)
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
