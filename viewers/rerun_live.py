"""Live rerun stream: a local ``rerun --serve-web`` process (gRPC proxy + web viewer, bound to one host, loopback by
default) and a recording stream connected to it. The Python ``serve_grpc`` / ``serve_web_viewer`` bind every
interface (the unspecified address) with no host argument, so the CLI binary that ships in the rerun-sdk wheel is
used instead.
"""
from __future__ import annotations

import collections
import ctypes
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
from viewers.rerun_log import SceneMetrics, blueprint, log_frame, log_static

STARTUP_TIMEOUT_S = 20.0
DEFAULT_MEMORY_LIMIT = "25%"
"""rerun's ``--server-memory-limit``: past it the server drops the oldest data of the live stream (a long session
never grows the child without bound). ``beverse serve --rerun-memory-limit`` sets it."""
STDERR_LINES = 40
"""The last lines of rerun's own output kept for error messages."""


class RerunStartError(RuntimeError):
    """rerun did not come up; the message holds rerun's own last output lines."""


def _prctl():
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _prctl() if sys.platform == "linux" else None
PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """``preexec_fn`` of the rerun child (Linux): the kernel sends it SIGKILL when the thread that started it
    exits, so even a SIGKILLed studio leaves no rerun behind (start rerun from a thread that lives as long as the
    studio: the main thread in ``beverse serve``). ``prctl`` is looked up before the fork: the child only calls it."""
    if _PRCTL is not None:
        _PRCTL(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)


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


def _listens(pid: int, port: int) -> bool:
    """Whether process ``pid`` (or a child of it) has a listening TCP socket on ``port``."""
    import psutil

    try:
        root = psutil.Process(pid)
        procs = [root, *root.children(recursive=True)]  # the ``rerun`` entry point may run the binary as a child
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        return False
    for proc in procs:
        try:
            conns = proc.net_connections(kind="tcp")
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
        if any(c.status == psutil.CONN_LISTEN and c.laddr and c.laddr.port == port for c in conns):
            return True
    return False


def _wait_port(host: str, port: int, timeout: float, proc: subprocess.Popen, output: "_Output") -> None:
    """Until the child ``proc`` itself listens on ``port`` (a server of someone else answering on that port does
    not count: the studio never attaches to a rerun it did not start)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            output.join(2.0)
            raise RerunStartError(f"rerun exited with code {proc.returncode} before listening on {host}:{port}"
                                  f"{output.reason()}")
        if _listens(proc.pid, port):
            return
        time.sleep(0.1)
    raise RerunStartError(f"rerun did not listen on {host}:{port} within {timeout:.0f} s{output.reason()}")


class _Output:
    """Drains the child's merged stdout/stderr on a daemon thread, keeping the last lines."""

    def __init__(self, stream) -> None:
        self.lines: collections.deque[str] = collections.deque(maxlen=STDERR_LINES)
        self._thread = threading.Thread(target=self._drain, args=(stream,), name="rerun-output", daemon=True)
        self._thread.start()

    def _drain(self, stream) -> None:
        for raw in iter(stream.readline, b""):
            self.lines.append(raw.decode("utf-8", "replace").rstrip())
        stream.close()

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)

    def reason(self) -> str:
        """rerun's own last lines (ANSI colours removed), as an error-message suffix."""
        import re

        text = [re.sub(r"\x1b\[[0-9;]*m", "", line) for line in self.lines if line.strip()]
        return (": " + " | ".join(text[-6:]))[:1200] if text else ""


class RerunLive:
    """The web viewer at ``http://host:web_port`` fed live through the gRPC proxy at ``grpc_port``."""

    def __init__(self, host: str = "127.0.0.1", web_port: int = 9090, grpc_port: int = 9876,
                 memory_limit: str = DEFAULT_MEMORY_LIMIT, score_threshold: float = 0.3,
                 save_to: Path | None = None) -> None:
        """``save_to``: also write everything streamed to this ``.rrd`` (a second sink of the same stream)."""
        self.host, self.web_port, self.grpc_port = host, web_port, grpc_port
        self.save_to = save_to
        self.memory_limit = memory_limit
        self.score_threshold = score_threshold
        self._proc: subprocess.Popen | None = None
        self._output: _Output | None = None
        self._rec: rr.RecordingStream | None = None
        self._lock = threading.Lock()
        self.frames_logged = 0
        self._metrics: dict[str, SceneMetrics] = {}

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
        # own process group: stop() ends the server and anything it started, nothing else; the kernel kills it
        # if this process dies without running stop() (SIGKILL); its output is kept for the error messages
        self._proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, env=env, start_new_session=True,
                                      preexec_fn=_die_with_parent if sys.platform == "linux" else None)
        self._output = _Output(self._proc.stdout)
        try:
            _wait_port(self.host, self.grpc_port, STARTUP_TIMEOUT_S, self._proc, self._output)
            _wait_port(self.host, self.web_port, STARTUP_TIMEOUT_S, self._proc, self._output)
        except BaseException:
            self.stop()
            raise
        return self

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def _connect(self) -> None:
        self._rec = rr.RecordingStream(APPLICATION_ID)
        if self.save_to is None:
            self._rec.connect_grpc(self.grpc_url, default_blueprint=blueprint())
        else:
            Path(self.save_to).parent.mkdir(parents=True, exist_ok=True)
            self._rec.set_sinks(rr.GrpcSink(self.grpc_url), rr.FileSink(str(self.save_to)),
                                default_blueprint=blueprint())
        log_static(self._rec)

    def log(self, frame: StudioFrame) -> None:
        """Stream one keyframe into this object's own recording (thread-safe), connected on first use: the studio
        streams per-client recordings (``viewers.rerun_stream``) and never calls this, so its viewer shows no
        extra empty recording."""
        with self._lock:
            if self._proc is None:
                return
            if self._rec is None:
                self._connect()
            log_frame(self._rec, frame, self.score_threshold,
                      self._metrics.setdefault(frame.scene_name, SceneMetrics()))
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
