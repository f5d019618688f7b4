"""Live rerun stream: a local ``rerun --serve-web`` process (gRPC proxy + web viewer, bound to one host, loopback by
default) and a recording stream connected to it. The Python ``serve_grpc`` / ``serve_web_viewer`` bind every
interface (the unspecified address) with no host argument, so the CLI binary that ships in the rerun-sdk wheel is
used instead.
"""
from __future__ import annotations

import os
import shutil
import signal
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
    """The ``rerun`` binary shipped in the rerun-sdk wheel (``rerun_cli/rerun``), so that stopping the process
    stops the server itself; else the ``rerun`` entry point beside the interpreter or on PATH (a Python wrapper
    that runs the binary as a child)."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    try:
        import rerun_cli

        binary = Path(rerun_cli.__file__).with_name("rerun")
        if binary.is_file() and os.access(binary, os.X_OK):
            return str(binary)
    except ImportError:
        pass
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
                 memory_limit: str = "25%", score_threshold: float = 0.3, save_to: Path | None = None) -> None:
        """``save_to``: also write everything streamed to this ``.rrd`` (a second sink of the same stream)."""
        self.host, self.web_port, self.grpc_port = host, web_port, grpc_port
        self.save_to = save_to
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
        # own process group: stop() ends the server and anything it started, nothing else
        self._proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                                      start_new_session=True)
        try:
            _wait_port(self.host, self.grpc_port, STARTUP_TIMEOUT_S, self._proc)
            _wait_port(self.host, self.web_port, STARTUP_TIMEOUT_S, self._proc)
        except Exception:
            self.stop()
            raise
        self._rec = rr.RecordingStream(APPLICATION_ID)
        if self.save_to is None:
            self._rec.connect_grpc(self.grpc_url, default_blueprint=blueprint())
        else:
            Path(self.save_to).parent.mkdir(parents=True, exist_ok=True)
            self._rec.set_sinks(rr.GrpcSink(self.grpc_url), rr.FileSink(str(self.save_to)),
                                default_blueprint=blueprint())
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
                _end_group(self._proc)
                self._proc = None


def _end_group(proc: subprocess.Popen) -> None:
    """SIGTERM the process group of ``proc`` (started with its own session), SIGKILL after 5 s."""
    try:
        pgid = os.getpgid(proc.pid)
    except ProcessLookupError:
        proc.wait()
        return
    for sig, wait in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(pgid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(timeout=wait)
            break
        except subprocess.TimeoutExpired:
            continue
