"""Live rerun stream: a local ``rerun --serve-web`` process (gRPC proxy + web viewer, bound to one host, loopback by
default) and a recording stream connected to it. The Python ``serve_grpc`` / ``serve_web_viewer`` bind 0.0.0.0 with
no host argument, so the CLI binary that ships in the rerun-sdk wheel is used instead.
"""
from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from urllib.parse import quote

import rerun as rr

from viewers.frame import StudioFrame
from viewers.record import APPLICATION_ID
from viewers.rerun_log import blueprint, log_frame, log_static

STARTUP_TIMEOUT_S = 20.0


def rerun_executable() -> str:
    """The ``rerun`` CLI of the running interpreter's environment (falls back to PATH)."""
    beside = Path(sys.executable).with_name("rerun")
    if beside.is_file():
        return str(beside)
    found = shutil.which("rerun")
    if not found:
        raise FileNotFoundError("the rerun CLI (from rerun-sdk) is not installed")
    return found


def _wait_port(host: str, port: int, timeout: float, proc: subprocess.Popen) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            raise RuntimeError(f"rerun exited with code {proc.returncode} before listening on {host}:{port}")
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise TimeoutError(f"rerun did not listen on {host}:{port} within {timeout:.0f} s")


class RerunLive:
    """The web viewer at ``http://host:web_port`` fed live through the gRPC proxy at ``grpc_port``."""

    def __init__(self, host: str = "127.0.0.1", web_port: int = 9090, grpc_port: int = 9876,
                 memory_limit: str = "25%", score_threshold: float = 0.3) -> None:
        self.host, self.web_port, self.grpc_port = host, web_port, grpc_port
        self.memory_limit = memory_limit
        self.score_threshold = score_threshold
        self._proc: subprocess.Popen | None = None
        self._rec: rr.RecordingStream | None = None
        self._lock = threading.Lock()
        self.frames_logged = 0

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://{self.host}:{self.grpc_port}/proxy"

    @property
    def viewer_url(self) -> str:
        """The web viewer page, pointed at the live stream."""
        return f"http://{self.host}:{self.web_port}/?url={quote(self.grpc_url, safe='')}"

    def start(self) -> "RerunLive":
        cmd = [rerun_executable(), "--serve-web", "--bind", self.host, "--port", str(self.grpc_port),
               "--web-viewer-port", str(self.web_port), "--server-memory-limit", self.memory_limit]
        env = {**os.environ, "RERUN_ANALYTICS": "0"}
        self._proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        try:
            _wait_port(self.host, self.grpc_port, STARTUP_TIMEOUT_S, self._proc)
            _wait_port(self.host, self.web_port, STARTUP_TIMEOUT_S, self._proc)
        except Exception:
            self.stop()
            raise
        self._rec = rr.RecordingStream(APPLICATION_ID)
        self._rec.connect_grpc(self.grpc_url, default_blueprint=blueprint())
        log_static(self._rec)
        return self

    def log(self, frame: StudioFrame) -> None:
        """Stream one keyframe (thread-safe)."""
        with self._lock:
            if self._rec is None:
                return
            log_frame(self._rec, frame, self.score_threshold)
            self._rec.flush()
            self.frames_logged += 1

    def stop(self) -> None:
        with self._lock:
            if self._rec is not None:
                try:
                    self._rec.flush()
                    self._rec.disconnect()
                finally:
                    self._rec = None
            if self._proc is not None:
                self._proc.terminate()
                try:
                    self._proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
                    self._proc.wait()
                self._proc = None
