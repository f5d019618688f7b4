"""Load: a few seconds of ``bench.load`` (16 concurrent httpx clients mixing predict, depth probes, BEV PNGs and
grid changes) against a real studio server on loopback: zero errors, zero 5xx, every kind of request served, the
stage cache within its limit; the bench CLI against a running server; and three viser tabs moving their own
sliders while the HTTP load runs keep their own state."""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import threading

import pytest
import torch

from app.server import ServerOptions, StudioServers, build_studio
from bench import load as load_bench
from reliability_helpers import assert_serving, studio_server
from test_app_fixtures import FakeDataset, ViserWsClient, free_port, primed_model

CACHE_BYTES = 256 * 2 ** 20


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("load")
    with studio_server(primed_model(), FakeDataset(root=root / "data"), root, cache_bytes=CACHE_BYTES) as pair:
        yield pair


def _assert_clean(res: dict) -> None:
    assert res["errors"] == 0, res["error_examples"]
    assert res["server_errors_5xx"] == 0
    assert res["ok"] > 0 and res["requests_per_s"] > 0
    assert all(v["n"] > 0 for v in res["by_kind"].values()), res["by_kind"]
    assert res["latency"]["p50_ms"] <= res["latency"]["p99_ms"]
    assert res["health_after"] == 200
    assert res["cache_within_limit"]


def test_quick_load_has_no_errors(served):
    srv, client = served
    res = asyncio.run(load_bench.run_load(srv.url, clients=16, duration=5.0, samples=2, seed=1,
                                          server_pid=os.getpid(), rss_every=1.0, max_grid_choices=2))
    print(f"\nload: {res['requests']} requests, {res['requests_per_s']} req/s, p50 {res['latency']['p50_ms']} ms, "
          f"p99 {res['latency']['p99_ms']} ms, errors {res['errors']}, RSS peak {res['rss_mib']['peak']} MiB")
    _assert_clean(res)
    assert res["clients"] == 16 and len(res["memory"]) >= 3
    assert all(m["cache_mib"] <= CACHE_BYTES / 2 ** 20 for m in res["memory"])
    assert_serving(client)


def test_bench_cli_against_a_running_server(served, tmp_path, capsys):
    srv, _ = served
    p = argparse.ArgumentParser()
    load_bench.add_arguments(p)
    args = p.parse_args(["--url", srv.url, "--clients", "4", "--samples", "2", "--duration", "2", "--grid-choices", "2",
                         "--rss-every", "1"])
    args.quick, args.json, args.save = False, False, str(tmp_path / "load.json")
    assert load_bench.main(args) == 0
    out = capsys.readouterr().out
    assert "req/s" in out and "errors 0" in out and "| predict |" in out
    saved = json.loads((tmp_path / "load.json").read_text())
    assert saved["bench"] == "load" and saved["errors"] == 0 and saved["clients"] == 4


def test_viser_tabs_keep_their_own_sliders_under_http_load(tmp_path):
    torch.set_num_threads(2)
    opts = ServerOptions(port=0, viser_port=free_port(), rerun_port=None, recordings=tmp_path / "rec")
    studio, vis = build_studio(primed_model(), FakeDataset(root=tmp_path / "data"), opts, random_weights=True,
                               dataset_label="fake")
    srv = StudioServers(studio, vis, port=0).start()
    tabs = []
    try:
        for _ in range(3):
            tabs.append(ViserWsClient(vis.port))
        for t in tabs:
            t.wait_for(lambda m: m.get("name") == "/lss/points", timeout=300)
        views = [v for _, v in sorted(vis.clients.items())]
        assert len(views) == 3 and all(v.wait_idle(300) for v in views)
        result: dict = {}
        def http_load() -> None:
            result.update(asyncio.run(load_bench.run_load(srv.url, clients=8, duration=6.0, samples=2, seed=2,
                                                          warmup=False, rss_every=2.0, max_grid_choices=2)))

        load = threading.Thread(target=http_load)
        load.start()
        counts = [v.refreshes for v in views]
        for i, t in enumerate(tabs):  # each tab its own sample and its own future timestep
            t.set_value("sample", i + 1)
            t.set_value("future timestep", i)
        for v, n in zip(views, counts):
            assert v.wait_refresh(n, 300)
        for i, v in enumerate(views):
            v.wait_idle(300)
        load.join(timeout=600)
        for i, v in enumerate(views):
            assert v.current_token() == f"sample-0-{i + 1}", (i, v.current_token())
            assert v.c.timestep.value == i and v.c.sample.value == i + 1, (i, v.c.timestep.value)
        _assert_clean(result)
    finally:
        for t in tabs:
            t.close()
        srv.stop()
