"""Helpers of the reliability / security tests: a studio API server on loopback (viser and rerun off) around any
dataset, and the "still serving" check."""
from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Iterator

import httpx

from app.server import ServerOptions, StudioServers, build_studio


@contextlib.contextmanager
def studio_server(model, dataset, root: Path, label: str = "test", **options) -> Iterator[tuple[StudioServers,
                                                                                                 httpx.Client]]:
    """A real uvicorn server on 127.0.0.1 (free port) serving ``dataset`` with ``model``; yields (server, client)."""
    opts = ServerOptions(port=0, viser_port=None, rerun_port=None, recordings=root / "recordings", **options)
    studio, _ = build_studio(model, dataset, opts, random_weights=True, dataset_label=label)
    srv = StudioServers(studio, None, port=0).start()
    try:
        with httpx.Client(base_url=srv.url, timeout=300) as client:
            yield srv, client
    finally:
        srv.stop()


@contextlib.contextmanager
def fake_studio_server(tmp_path_factory, name: str, **options) -> Iterator[tuple[StudioServers, httpx.Client]]:
    """:func:`studio_server` with the primed random-weights model on the in-test fake dataset, in a fresh temp
    folder ``name``; torch on 2 threads."""
    import torch
    from test_app_fixtures import FakeDataset, primed_model

    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp(name)
    with studio_server(primed_model(), FakeDataset(root=root / "data"), root, **options) as pair:
        yield pair


def assert_serving(client: httpx.Client) -> None:
    """The server answers its cheap endpoints normally."""
    r = client.get("/api/health")
    assert r.status_code == 200 and r.json()["status"] == "ok"
    assert client.get("/api/scenes").status_code == 200
    assert client.get("/api/grids").status_code == 200
