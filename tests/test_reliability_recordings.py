"""Recordings under faults: a full disk (ENOSPC from the writer, and a real file-size limit on a child process) or a
writer killed mid-write never leaves a half-written ``.rrd`` under the final name; the API says 507 and serves on;
leftover temp files are never listed or served and stale ones are removed; two simultaneous requests never share a
file."""
from __future__ import annotations

import errno
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

import viewers.record as record
from app.dataset_view import DatasetView
from app.recordings import STALE_TEMP_S, RecordingStore
from app.session import ModelSession
from reliability_helpers import assert_serving, fake_studio_server
from test_app_fixtures import FakeDataset, primed_model
from test_viewers_rerun import check_content

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    with fake_studio_server(tmp_path_factory, "recordings") as pair:
        yield pair


@pytest.fixture(scope="module")
def frames_file(served, tmp_path_factory) -> Path:
    """Two predicted frames, pickled for the child processes (which then need no model)."""
    session = ModelSession(primed_model(), DatasetView(FakeDataset(root=tmp_path_factory.mktemp("fd"))),
                           random_weights=True)
    path = tmp_path_factory.mktemp("frames") / "frames.pkl"
    path.write_bytes(pickle.dumps([session.predict(t).frame for t in ("sample-0-1", "sample-0-2")]))
    return path


def _files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


@pytest.mark.parametrize("where", ["write", "log"])
def test_disk_full_is_507_and_leaves_nothing(served, monkeypatch, where):
    srv, client = served
    folder = srv.studio.recordings.folder
    before = _files(folder)

    def full(*_a, **_k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(record, "_write_all" if where == "write" else "log_frame", full)
    r = client.post("/api/recordings", json={"scene": "scene-0000", "start": 0, "stop": 2})
    assert r.status_code == 507, r.text
    assert "disk" in r.json()["detail"] and "full" in r.json()["detail"]
    assert _files(folder) == before, "no .rrd and no temp file"
    assert client.get("/api/recordings").json() == [p for p in before if p.endswith(".rrd")]
    assert_serving(client)
    monkeypatch.undo()
    ok = client.post("/api/recordings", json={"scene": "scene-0000", "start": 0, "stop": 2})
    assert ok.status_code == 201
    check_content(folder / ok.json()["name"], 2)


def test_other_write_errors_are_a_clear_500(served, monkeypatch):
    srv, client = served
    before = _files(srv.studio.recordings.folder)

    def denied(*_a, **_k):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))

    monkeypatch.setattr(record, "_write_all", denied)
    r = client.post("/api/recordings", json={"scene": "scene-0000", "stop": 1})
    assert r.status_code == 500 and "was not written" in r.json()["detail"]
    assert _files(srv.studio.recordings.folder) == before
    assert_serving(client)


def test_two_simultaneous_requests_get_two_files(served):
    srv, client = served
    results = []

    def post():
        results.append(client.post("/api/recordings", json={"scene": "scene-0001", "start": 0, "stop": 1}))

    threads = [threading.Thread(target=post) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [r.status_code for r in results] == [201, 201]
    names = {r.json()["name"] for r in results}
    assert len(names) == 2
    for name in names:
        check_content(srv.studio.recordings.folder / name, 1)


CHILD = textwrap.dedent("""
    import os, pickle, resource, signal, sys, time
    import viewers.record as record
    frames = pickle.load(open(sys.argv[1], "rb"))
    out, mode = sys.argv[2], sys.argv[3]
    if mode == "fsize":  # a real full disk: the kernel refuses writes past the limit (EFBIG)
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))
        try:
            record.write_recording(frames, out)
        except OSError as exc:
            print("OSError", exc.errno, flush=True)
            sys.exit(3)
        sys.exit(0)
    if mode == "kill-logging":  # killed while frames are logged
        def on_frame(_):
            print("READY", flush=True)
            time.sleep(60)
        record.write_recording(frames, out, on_frame=on_frame)
    if mode == "kill-writing":  # killed half-way through writing the bytes
        real = record._write_all
        def half(fd, data):
            real(fd, data[: len(data) // 2])
            os.fsync(fd)
            print("READY", flush=True)
            time.sleep(60)
        record._write_all = half
        record.write_recording(frames, out)
""")


def _child(frames_file: Path, out: Path, mode: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", CHILD, str(frames_file), str(out), mode], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_real_file_size_limit_in_a_child(frames_file, tmp_path):
    out = tmp_path / "rec" / "big.rrd"
    proc = _child(frames_file, out, "fsize")
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 3, (stdout, stderr)
    assert f"OSError {errno.EFBIG}" in stdout
    assert not out.exists() and not list(out.parent.iterdir()), "nothing under the final name, no temp left"


@pytest.mark.parametrize("mode", ["kill-logging", "kill-writing"])
def test_killed_writer_leaves_no_final_file(frames_file, tmp_path, mode):
    folder = tmp_path / "rec"
    out = folder / "scene_0-2.rrd"
    proc = _child(frames_file, out, mode)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "READY", (line, proc.stderr.read() if proc.poll() is not None else "")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not out.exists()
    temps = list(folder.glob("*.tmp")) if folder.exists() else []
    if mode == "kill-writing":
        assert len(temps) == 1 and temps[0].stat().st_size > 0  # the half-written bytes, under a temp name only
    store = RecordingStore(folder)
    assert store.list() == [] and store.removed_temps == []  # fresh: kept (it could be a live writer's)
    for t in temps:
        with pytest.raises(FileNotFoundError):
            store.resolve(t.name)
        old = time.time() - STALE_TEMP_S - 60
        os.utime(t, (old, old))
    assert sorted(RecordingStore(folder).removed_temps) == sorted(t.name for t in temps)
    assert not list(folder.glob("*.tmp"))
