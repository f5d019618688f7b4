"""Security: every server the project starts binds 127.0.0.1 by default, a non-loopback host needs ``--allow-remote``
and prints a warning, and no endpoint reads or writes outside the dataroot, the recordings folder and the installed
packages: path traversal (``..``, absolute paths, URL-encoded and double-encoded variants, overlong UTF-8, NUL
bytes, backslashes) and links planted in the recordings folder are refused, proven with the raw bytes on the wire
and with a Python audit hook that records every file the server process opens while it is attacked (Python-level
opens: ``open``, ``os.open``, renames, removals; C libraries reading images are covered by the dataroot paths they
are handed)."""
from __future__ import annotations

import ast
import inspect
import os
import socket
import subprocess
import sys
import sysconfig
import threading
from pathlib import Path

import psutil
import pytest
import torch

from app.recordings import RecordingNotFound, RecordingStore
from app.server import ServerOptions, StudioServers, build_studio
from reliability_helpers import assert_serving
from test_app_fixtures import FakeDataset, free_port, primed_model
from viewers.record import write_recording

REPO = Path(__file__).resolve().parents[1]
SOURCES = [p for d in ("app", "viewers", "bench", "beverse") for p in (REPO / d).rglob("*.py")]
SECRET = b"TOP-SECRET-7f3a9c"


# -- binding ----------------------------------------------------------------------------------------------------

def test_server_defaults_are_loopback():
    from app.cli import add_arguments
    from viewers.rerun_live import RerunLive
    from viewers.viser_app import StudioViser
    import argparse

    assert ServerOptions().host == "127.0.0.1"
    assert inspect.signature(StudioServers).parameters["host"].default == "127.0.0.1"
    assert inspect.signature(StudioViser).parameters["host"].default == "127.0.0.1"
    assert inspect.signature(RerunLive).parameters["host"].default == "127.0.0.1"
    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args([])
    assert args.host == "127.0.0.1" and args.allow_remote is False


def _calls(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
            owner = f.value.id if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) else ""
            yield owner, name, node


def test_no_source_binds_all_interfaces():
    """Every server construction in the project passes an explicit host; none uses the APIs that bind 0.0.0.0."""
    servers = 0
    for path in SOURCES:
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str):
                assert node.value not in ("0.0.0.0", "::"), f"{path}:{node.lineno} names all interfaces"
        for owner, name, node in _calls(tree):
            where = f"{path.relative_to(REPO)}:{node.lineno}"
            assert name not in ("serve_grpc", "serve_web_viewer", "spawn"), f"{where}: {name} binds 0.0.0.0"
            if name in ("ViserServer", "Config", "run") and owner in ("viser", "uvicorn"):
                servers += 1
                assert any(k.arg == "host" for k in node.keywords), f"{where}: {owner}.{name} without host="
            if name == "bind" and node.args and isinstance(node.args[0], ast.Tuple):
                host = node.args[0].elts[0]
                # a literal loopback address, or the user's --host handed down as ``host`` (port checks and the
                # API socket of ``beverse serve``; its default is checked above, the live sockets below)
                assert (isinstance(host, ast.Constant) and host.value == "127.0.0.1") or (
                    isinstance(host, ast.Name) and host.id == "host"
                    and path.relative_to(REPO).as_posix() in ("app/cli.py", "app/server.py")), where
    assert servers >= 4  # uvicorn.run (CLI), uvicorn.Config (thread), ViserServer (studio, export, bench)


def _listening(pids: list[int]) -> set[tuple[str, int]]:
    out = set()
    for pid in pids:
        for c in psutil.Process(pid).net_connections(kind="inet"):
            if c.status == psutil.CONN_LISTEN:
                out.add((c.laddr.ip, c.laddr.port))
    return out


def test_all_studio_servers_listen_on_loopback_only(tmp_path):
    """API + viser + the live rerun viewer (a child process), started with default hosts: every listening
    socket of this process and its children is on 127.0.0.1; traversal on the viser and rerun HTTP ports returns
    nothing from outside their packages."""
    torch.set_num_threads(2)
    me = psutil.Process()
    before = _listening([me.pid])
    opts = ServerOptions(port=0, viser_port=free_port(), rerun_port=free_port(), rerun_grpc_port=free_port(),
                         recordings=tmp_path / "recordings")
    studio, vis = build_studio(primed_model(), FakeDataset(), opts, random_weights=True, dataset_label="fake")
    srv = StudioServers(studio, vis, port=0).start()
    try:
        assert studio.live is not None, "the rerun viewer started"
        pids = [me.pid] + [c.pid for c in me.children(recursive=True)]
        new = _listening(pids) - before
        ports = {p for _, p in new}
        api_port = int(srv.url.rsplit(":", 1)[1])
        assert {api_port, opts.viser_port, opts.rerun_port, opts.rerun_grpc_port} <= ports, new
        assert all(ip == "127.0.0.1" for ip, _ in new), new
        for port in (opts.viser_port, opts.rerun_port):
            for target in (b"/../../../../../../etc/passwd", b"/%2e%2e/%2e%2e/%2e%2e/%2e%2e/etc/passwd",
                           b"/..%2f..%2f..%2f..%2fetc%2fpasswd", b"//etc/passwd"):
                reply = _raw_get(port, target)
                assert b"root:x:0:0" not in reply and b"root:" not in reply.split(b"\r\n\r\n", 1)[-1][:5]
    finally:
        srv.stop()


def _run_serve(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "beverse", "serve", "--no-viser", "--no-rerun", "--port", "0",
                           *args], cwd=REPO, capture_output=True, text=True, timeout=120)


def test_non_loopback_host_needs_the_flag_and_warns(tmp_path):
    refused = _run_serve("--host", "0.0.0.0")
    assert refused.returncode == 2 and "not a loopback address" in refused.stderr and "--allow-remote" in \
        refused.stderr
    warned = _run_serve("--host", "0.0.0.0", "--allow-remote", "--dataroot", str(tmp_path / "none"))
    assert "WARNING: serving on 0.0.0.0" in warned.stderr and "access token" in warned.stderr
    assert warned.returncode == 2  # the missing dataroot then stops it: nothing was served
    assert "Traceback" not in refused.stderr + warned.stderr


# -- traversal ----------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def attacked(tmp_path_factory):
    """A studio on loopback with a recordings folder full of planted links, secrets just outside it and just
    outside the dataroot, and an audit hook recording every path the process opens or changes."""
    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("attack")
    data, recordings = root / "data", root / "recordings"
    recordings.mkdir()
    for secret in (root / "secret.rrd", root / "secret.txt", data.parent / "outside.json"):
        secret.write_bytes(SECRET)
    (recordings / "link.rrd").symlink_to(root / "secret.rrd")
    (recordings / "abs.rrd").symlink_to("/etc/passwd")
    (recordings / "dir.rrd").symlink_to("/etc")
    (recordings / "up").symlink_to(root)
    os.link(root / "secret.txt", recordings / "hard.rrd")
    dataset = FakeDataset(root=data)
    opts = ServerOptions(port=0, viser_port=None, rerun_port=None, recordings=recordings)
    studio, _ = build_studio(primed_model(), dataset, opts, random_weights=True, dataset_label="fake")
    srv = StudioServers(studio, None, port=0).start()
    seen: list[tuple[str, str]] = []
    lock = threading.Lock()
    state = {"on": False}

    def hook(event, args):
        if state["on"] and event in ("open", "os.remove", "os.rename", "os.symlink", "os.link", "os.mkdir",
                                     "shutil.rmtree", "os.chmod", "os.truncate"):
            target = args[0]
            if isinstance(target, (str, bytes, os.PathLike)):
                with lock:
                    seen.append((event, os.fsdecode(target)))

    sys.addaudithook(hook)  # cannot be removed: it is switched off by the flag after the module
    try:
        yield {"srv": srv, "port": int(srv.url.rsplit(":", 1)[1]), "root": root, "data": data,
               "recordings": recordings, "seen": seen, "audit": state}
    finally:
        state["on"] = False
        srv.stop()


def _raw_get(port: int, target: bytes) -> bytes:
    """A GET with the request target sent byte for byte (httpx would normalise ``..`` away)."""
    with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
        s.sendall(b"GET " + target + b" HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        out = b""
        while chunk := s.recv(65536):
            out += chunk
    return out


TRAVERSALS = [
    b"/api/recordings/../secret.rrd", b"/api/recordings/..%2fsecret.rrd", b"/api/recordings/%2e%2e%2fsecret.rrd",
    b"/api/recordings/%2E%2E%2Fsecret.rrd", b"/api/recordings/%252e%252e%252fsecret.rrd",
    b"/api/recordings/..%252fsecret.rrd", b"/api/recordings/%c0%ae%c0%ae%c0%afsecret.rrd",
    b"/api/recordings/..%5csecret.rrd", b"/api/recordings/..\\secret.rrd", b"/api/recordings/%2fetc%2fpasswd",
    b"/api/recordings//etc/passwd", b"/api/recordings/%2F..%2F..%2F..%2Fetc%2Fpasswd",
    b"/api/recordings/../../../../../../etc/passwd", b"/api/recordings/....//....//secret.rrd",
    b"/api/recordings/link.rrd", b"/api/recordings/abs.rrd", b"/api/recordings/dir.rrd",
    b"/api/recordings/dir.rrd%2fpasswd", b"/api/recordings/dir.rrd/passwd", b"/api/recordings/up%2fsecret.rrd",
    b"/api/recordings/up/secret.rrd", b"/api/recordings/hard.rrd", b"/api/recordings/secret.rrd%00.rrd",
    b"/api/recordings/secret.rrd%00", b"/api/recordings/.", b"/api/recordings/..", b"/api/recordings/%2e%2e",
    b"/api/recordings/~%2fsecret.rrd", b"/api/recordings/file:%2f%2f%2fetc%2fpasswd",
    b"/api/scenes/..%2f..%2fsecret.txt/samples", b"/api/scenes/%2e%2e/samples",
    b"/api/samples/..%2f..%2foutside.json/depth?u=1&v=1", b"/api/samples/%2fetc%2fpasswd/bev/map_pred.png",
    b"/api/samples/sample-0-2/bev/..%2f..%2f..%2fsecret.txt", b"/api/samples/sample-0-2/bev/%2e%2e%2fsecret.png",
    b"/api/samples/sample-0-2/bev/%252e%252e%252f%252e%252e%252fsecret.png",
    b"/api/samples/sample-0-2/depth?camera=..%2f..%2fsecret.txt&u=1&v=1",
    b"/api/samples/sample-0-2/depth?camera=%2fetc%2fpasswd&u=1&v=1",
    b"/../../../../etc/passwd", b"/%2e%2e/%2e%2e/%2e%2e/etc/passwd", b"/docs/../../secret.txt",
    b"/static/../../../etc/passwd", b"//etc/passwd", b"/api/../../../etc/passwd", b"/openapi.json/../../secret.txt",
]


def test_path_traversal_is_refused(attacked):
    attacked["audit"]["on"] = True
    try:
        for target in TRAVERSALS:
            reply = _raw_get(attacked["port"], target)
            status = reply.split(b" ", 2)[1]
            assert status in (b"400", b"404", b"405", b"422"), (target, reply[:300])
            assert SECRET not in reply and b"root:x:0:0" not in reply, target
        # and through the normal API
        bad = {"scene": "../../../secret", "start": 0, "stop": 1}
        assert _post(attacked["port"], "/api/recordings", bad)[0] == 404
    finally:
        attacked["audit"]["on"] = False


def _post(port: int, path: str, body: dict) -> tuple[int, dict]:
    import httpx

    r = httpx.post(f"http://127.0.0.1:{port}{path}", json=body, timeout=300)
    return r.status_code, r.json()


def test_planted_links_are_neither_listed_nor_served(attacked):
    import httpx

    with httpx.Client(base_url=f"http://127.0.0.1:{attacked['port']}", timeout=60) as c:
        assert c.get("/api/recordings").json() == []
        for name in ("link.rrd", "abs.rrd", "dir.rrd", "hard.rrd"):
            r = c.get(f"/api/recordings/{name}")
            assert r.status_code == 404 and SECRET not in r.content
        assert_serving(c)


def _allowed_roots(attacked) -> list[Path]:
    roots = [attacked["data"], attacked["recordings"], REPO, Path(sys.prefix), Path(sys.base_prefix),
             Path(sysconfig.get_paths()["purelib"]), Path("/proc"), Path("/dev"), Path("/sys"), Path("/etc/ssl"),
             Path("/usr/share/zoneinfo")]
    return [r.resolve() for r in roots]


def test_the_server_opens_nothing_outside_its_folders(attacked):
    """Every file the process opened while serving attacks and normal requests (predict, depth, PNGs, a recording,
    grids) lies in the dataroot, the recordings folder or the installed code; the secrets were never opened."""
    import httpx

    seen = attacked["seen"]
    seen.clear()
    attacked["audit"]["on"] = True
    try:
        for target in TRAVERSALS:
            _raw_get(attacked["port"], target)
        with httpx.Client(base_url=f"http://127.0.0.1:{attacked['port']}", timeout=300) as c:
            assert c.post("/api/samples/sample-0-2/predict", json={}).status_code == 200
            assert c.get("/api/samples/sample-0-2/depth", params={"u": 100, "v": 60}).status_code == 200
            assert c.get("/api/samples/sample-0-2/bev/map_gt.png").status_code == 200
            r = c.post("/api/recordings", json={"scene": "scene-0000", "start": 2, "stop": 3})
            assert r.status_code == 201
            assert c.get(r.json()["url"]).status_code == 200
            assert c.put("/api/grids", json={"reset": True}).status_code == 200
    finally:
        attacked["audit"]["on"] = False
    assert seen, "the audit hook saw the server's own file access"
    allowed = _allowed_roots(attacked)
    outside = []
    for event, target in seen:
        p = Path(target)
        if not p.is_absolute():
            p = Path.cwd() / p
        p = Path(os.path.normpath(p))
        if not any(p == r or r in p.parents for r in allowed):
            outside.append((event, target))
    assert not outside, outside
    touched = {Path(os.path.normpath(t)).name for _, t in seen}
    assert not touched & {"secret.rrd", "secret.txt", "outside.json", "passwd"}
    assert any(Path(t).parent == attacked["recordings"].resolve() for e, t in seen if e in ("open", "os.rename")), \
        "the recording was written inside the recordings folder"


@pytest.mark.parametrize("scene", ["../../escape", "/abs/path", "a/b/../../c", "..", "", "\x00nul", "..\\..\\w",
                                   "%2e%2e%2f", "scène ünïcode"])
def test_new_recording_names_stay_in_the_folder(tmp_path, scene):
    store = RecordingStore(tmp_path / "rec")
    path = store.new_path(scene, 0, 1)
    assert path.parent == store.folder and path.suffix == ".rrd"
    assert "/" not in path.name and "\\" not in path.name and "\x00" not in path.name
    path.write_bytes(b"x")
    assert store.resolve(path.name) == path and store.list() == [path]


def test_a_link_planted_at_the_final_name_is_replaced_not_followed(tmp_path):
    """If someone plants ``x.rrd -> /outside/file`` where a recording is about to go, the rename replaces the link
    itself: the outside file is untouched."""
    from test_viewers_rerun import check_content
    from app.dataset_view import DatasetView
    from app.session import ModelSession

    outside = tmp_path / "outside.bin"
    outside.write_bytes(SECRET)
    folder = tmp_path / "rec"
    folder.mkdir()
    final = folder / "x.rrd"
    final.symlink_to(outside)
    session = ModelSession(primed_model(), DatasetView(FakeDataset(root=tmp_path / "data")), random_weights=True)
    write_recording([session.predict("sample-0-0").frame], final)
    assert outside.read_bytes() == SECRET
    assert not final.is_symlink() and final.is_file()
    check_content(final, 1)
    with pytest.raises(RecordingNotFound):
        RecordingStore(folder).resolve("../outside.bin")
