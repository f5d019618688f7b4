"""Start-up and shutdown of a real ``beverse serve`` process (sample_data, loopback): SIGTERM / SIGINT end every
child and free every port; a SIGKILLed studio takes its rerun child with it; a failed start leaves nothing
behind; busy default ports are replaced by free ones (printed), a busy explicit port is one ``error:`` line naming
its flag (exit 2); rerun's own error output reaches stderr, ``/api/health`` and the landing page; a studio never
attaches to a rerun it did not start.

:class:`Serve` (used by the other ``test_server_*`` modules) runs the command and reads its output on a thread.
"""
from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import psutil
import pytest

REPO = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 240.0


class Serve:
    """``python -m beverse serve ARGS`` with its merged output collected line by line."""

    def __init__(self, *args: str, env: dict[str, str] | None = None) -> None:
        self.args = list(args)
        self.proc = subprocess.Popen([sys.executable, "-m", "beverse", "serve", *args], cwd=REPO,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env={**os.environ, **(env or {})})
        self.lines: list[str] = []
        self._new = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.url: str | None = None
        self._children: list[psutil.Process] = []

    def _read(self) -> None:
        for line in self.proc.stdout:
            with self._new:
                self.lines.append(line.rstrip("\n"))
                self._new.notify_all()
        with self._new:
            self._new.notify_all()

    @property
    def output(self) -> str:
        return "\n".join(self.lines)

    def wait_for(self, pattern: str, timeout: float = START_TIMEOUT_S) -> re.Match:
        rx = re.compile(pattern)
        t0 = time.monotonic()
        with self._new:
            while True:
                for line in self.lines:
                    m = rx.search(line)
                    if m:
                        return m
                if self.proc.poll() is not None and not self._reader.is_alive():
                    raise AssertionError(f"beverse serve exited ({self.proc.returncode}) before {pattern!r}:\n"
                                         f"{self.output}")
                left = timeout - (time.monotonic() - t0)
                assert left > 0, f"no {pattern!r} within {timeout} s:\n{self.output}"
                self._new.wait(min(left, 0.5))

    def ready(self, timeout: float = START_TIMEOUT_S) -> "Serve":
        """Wait for the start line, then for ``/api/health``; remembers the URL and the children."""
        m = self.wait_for(r"BEVerse Studio: (http://\S+?)/(\?token=\S+)?\s", timeout)
        self.url = m.group(1)
        self.token = (m.group(2) or "")[len("?token="):] or None
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        t0 = time.monotonic()
        while True:
            try:
                if httpx.get(self.url + "/api/health", headers=headers, timeout=5).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert self.proc.poll() is None, self.output
            assert time.monotonic() - t0 < 60, "the API did not answer"
            time.sleep(0.2)
        self._children = psutil.Process(self.proc.pid).children(recursive=True)
        return self

    def children(self) -> list[psutil.Process]:
        return list(self._children)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 60.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"beverse serve ignored {signal.Signals(sig).name}:\n{self.output}")

    @contextlib.contextmanager
    def running(self):
        """``with Serve(...).running() as srv``: the server ready inside; stopped (SIGTERM) and cleaned up after,
        whatever happened inside (for fixtures that share one server)."""
        try:
            self.ready()
            yield self
        finally:
            self.stop()
            self.kill()

    def kill(self) -> None:
        """Test cleanup: SIGKILL the server and anything left of its children."""
        for p in [*self._children]:
            try:
                p.kill()
            except psutil.NoSuchProcess:
                pass
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=30)


def listening_ports(pids: list[int]) -> set[int]:
    out = set()
    for pid in pids:
        try:
            conns = psutil.Process(pid).net_connections(kind="tcp")
        except psutil.NoSuchProcess:
            continue
        out |= {c.laddr.port for c in conns if c.status == psutil.CONN_LISTEN}
    return out


def port_listens(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(1.0)
        return s.connect_ex(("127.0.0.1", port)) == 0


def gone(procs: list[psutil.Process], timeout: float = 10.0) -> list[psutil.Process]:
    """The processes of ``procs`` still alive after ``timeout`` (zombies count as gone)."""
    t0 = time.monotonic()
    while True:
        alive = []
        for p in procs:
            try:
                if p.status() != psutil.STATUS_ZOMBIE:
                    alive.append(p)
            except psutil.NoSuchProcess:
                pass
        if not alive or time.monotonic() - t0 > timeout:
            return alive
        time.sleep(0.2)


def free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _full_args(tmp_path: Path) -> tuple[list[str], list[int]]:
    api, vis, web, grpc = free_ports(4)
    return (["--port", str(api), "--viser-port", str(vis), "--rerun-port", str(web), "--rerun-grpc-port", str(grpc),
             "--recordings", str(tmp_path / "rec")], [api, vis, web, grpc])


# -- shutdown ---------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_ends_every_child_and_frees_every_port(sig, tmp_path):
    """Before the fix, SIGTERM left the rerun child running on its ports (uvicorn re-raised the signal and the
    clean-up never ran)."""
    args, ports = _full_args(tmp_path)
    srv = Serve(*args)
    try:
        srv.ready()
        kids = srv.children()
        assert any("rerun" in " ".join(p.cmdline()) for p in kids), "the rerun child runs"
        assert set(ports) <= listening_ports([srv.proc.pid] + [p.pid for p in kids])
        rc = srv.stop(sig)
        assert rc == 128 + sig, srv.output
        assert not gone(kids), "a child outlived beverse serve"
        assert not [p for p in ports if port_listens(p)], "a port still listens"
        assert "Traceback" not in srv.output
        assert f"stopped by {signal.Signals(sig).name}" in srv.output
    finally:
        srv.kill()


def test_a_killed_studio_takes_its_rerun_child_with_it(tmp_path):
    """SIGKILL runs no clean-up at all: the rerun child is started with PR_SET_PDEATHSIG, so the kernel ends it."""
    args, ports = _full_args(tmp_path)
    srv = Serve(*args)
    try:
        srv.ready()
        kids = srv.children()
        assert kids
        srv.proc.kill()
        srv.proc.wait(timeout=30)
        assert not gone(kids), "the rerun child survived a SIGKILLed studio"
        assert not port_listens(ports[3]) and not port_listens(ports[2])
    finally:
        srv.kill()


# -- failed starts --------------------------------------------------------------------------------------------

def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "beverse", "serve", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def _one_error_line(stderr: str) -> str:
    errors = [l for l in stderr.splitlines() if "error:" in l]
    assert len(errors) == 1 and "Traceback" not in stderr, stderr
    return errors[0]


def test_recordings_pointing_at_a_file_is_refused_before_anything_starts(tmp_path):
    a_file = tmp_path / "not-a-folder"
    a_file.write_text("x")
    args, ports = _full_args(tmp_path)
    args[args.index("--recordings") + 1] = str(a_file)
    r = _run(*args)
    assert r.returncode == 2
    assert "--recordings" in _one_error_line(r.stderr) and "not a folder" in r.stderr
    assert not [p for p in ports if port_listens(p)]


def test_an_explicit_busy_port_is_one_error_naming_its_flag(tmp_path):
    args, ports = _full_args(tmp_path)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", ports[3]))
        taken.listen(1)
        t0 = time.monotonic()
        r = _run(*args)
        elapsed = time.monotonic() - t0
    assert r.returncode == 2, r.stderr
    line = _one_error_line(r.stderr)
    assert "--rerun-grpc-port" in line and str(ports[3]) in line and "in use" in line.lower(), line
    assert elapsed < 60  # refused before the model and the dataset were loaded
    assert not [p for p in ports[:3] if port_listens(p)]


def test_busy_default_ports_are_replaced_and_printed(tmp_path):
    """rerun's default ports (9876, 9090) and viser's 8080 are held by another process: the studio comes up with
    both viewers on free ports, prints them, and streams into its own rerun."""
    held = []
    holder = subprocess.Popen([sys.executable, "-c", (
        "import socket, sys, time\n"
        "socks = []\n"
        "for p in (9876, 9090, 8080):\n"
        "    s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)\n"
        "    try:\n"
        "        s.bind(('127.0.0.1', p)); s.listen(8); socks.append(s)\n"
        "    except OSError:\n"
        "        pass\n"  # already taken by someone else: still taken, which is the point
        "print('held', flush=True)\n"
        "time.sleep(600)\n")], stdout=subprocess.PIPE, text=True)
    srv = None
    try:
        assert holder.stdout.readline().strip() == "held"
        held = [p for p in (9876, 9090, 8080) if port_listens(p)]
        assert held == [9876, 9090, 8080]
        srv = Serve("--port", "0", "--recordings", str(tmp_path / "rec"))
        srv.ready()
        out = srv.output
        for flag, port in (("--rerun-grpc-port", 9876), ("--rerun-port", 9090), ("--viser-port", 8080)):
            assert re.search(rf"note: port {port} \({flag}, the default\) is not available .*using \d+ instead",
                             out), out
        health = httpx.get(srv.url + "/api/health", timeout=10).json()
        assert health["viewer_problems"] == {}, health
        viser_url, rerun_url = health["viewers"]["viser"], health["viewers"]["rerun"]
        assert viser_url and rerun_url and ":8080/" not in viser_url and ":9090/" not in rerun_url
        assert f"viser 3D viewer: {viser_url}" in out and f"rerun web viewer (live): {rerun_url}" in out
        vport = int(re.search(r":(\d+)/", viser_url).group(1))
        wport = int(re.search(r"127\.0\.0\.1:(\d+)/\?url", rerun_url).group(1))
        gport = int(re.search(r"127\.0\.0\.1%3A(\d+)%2Fproxy", rerun_url).group(1))
        assert httpx.get(viser_url, timeout=10).status_code == 200
        rerun_child = [p for p in srv.children() if "rerun" in " ".join(p.cmdline())]
        assert rerun_child and {wport, gport} <= listening_ports([p.pid for p in rerun_child])
        assert vport in listening_ports([srv.proc.pid])
        assert srv.stop() == 128 + signal.SIGTERM
    finally:
        if srv is not None:
            srv.kill()
        holder.kill()
        holder.wait(timeout=10)


FAKE_RERUN = """#!/bin/sh
echo "[2026-01-01T00:00:00Z ERROR re_grpc_server] Failed to bind address 127.0.0.1:$4: \
Address already in use (os error 98)" >&2
exit 1
"""


def test_a_failing_rerun_is_reported_and_the_api_serves_on(tmp_path):
    """rerun's own error output reaches stderr, /api/health and the landing page; viser and the API still run."""
    fake = tmp_path / "rerun"
    fake.write_text(FAKE_RERUN)
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    args, ports = _full_args(tmp_path)
    srv = Serve(*args, env={"RERUN_CLI_PATH": str(fake)})
    try:
        srv.ready()
        assert "Address already in use" in srv.output and "WARNING: the rerun web viewer did not start" in srv.output
        health = httpx.get(srv.url + "/api/health", timeout=10).json()
        assert health["status"] == "ok" and health["viewers"]["rerun"] is None
        assert health["viewers"]["viser"] is not None
        problem = health["viewer_problems"]["rerun"]
        assert "exited with code 1" in problem and "Address already in use (os error 98)" in problem, problem
        page = httpx.get(srv.url + "/", timeout=10).text
        assert 'id="rerun-problem"' in page and "Address already in use" in page
        assert srv.stop() == 128 + signal.SIGTERM
    finally:
        srv.kill()


def test_the_studio_never_attaches_to_a_rerun_it_did_not_start(tmp_path, monkeypatch):
    """Someone else listens on the gRPC port and our rerun child (a stand-in that never binds) stays up: the
    studio does not take the other server for its own."""
    import viewers.rerun_live as rl

    fake = tmp_path / "rerun"
    fake.write_text("#!/bin/sh\nexec sleep 60\n")
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("RERUN_CLI_PATH", str(fake))
    monkeypatch.setattr(rl, "STARTUP_TIMEOUT_S", 2.0)
    web, grpc = free_ports(2)
    with socket.socket() as other:
        other.bind(("127.0.0.1", grpc))
        other.listen(1)
        live = rl.RerunLive("127.0.0.1", web, grpc)
        with pytest.raises(rl.RerunStartError, match=f"did not listen on 127.0.0.1:{grpc}"):
            live.start()
    assert live.pid is None  # the stand-in was stopped


def test_a_failure_after_rerun_started_still_ends_it(tmp_path, monkeypatch):
    """Anything that fails once the rerun child runs (here: the API server itself) unwinds the exit stack: the
    child is stopped before the error propagates."""
    import argparse

    import uvicorn

    from app import cli

    seen: dict = {}

    def fail(self, sockets=None):
        seen["rerun"] = []
        for c in psutil.Process().children(recursive=True):
            try:
                if "rerun" in " ".join(c.cmdline()):
                    seen["rerun"].append(c)
            except psutil.NoSuchProcess:
                pass
        raise RuntimeError("the API server failed to start")

    monkeypatch.setattr(uvicorn.Server, "run", fail)
    api, web, grpc = free_ports(3)
    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    args = p.parse_args(["--port", str(api), "--no-viser", "--rerun-port", str(web), "--rerun-grpc-port", str(grpc),
                         "--recordings", str(tmp_path / "rec")])
    with pytest.raises(RuntimeError, match="failed to start"):
        cli.main(args)
    rerun = seen["rerun"]
    assert rerun, "the rerun child had started"
    assert not gone(rerun), "the rerun child outlived the failed start"
    assert not port_listens(web) and not port_listens(grpc) and not port_listens(api)
