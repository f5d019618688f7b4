"""The API docs work offline: headless Chromium, with every request that leaves the studio's own address aborted,
renders Swagger UI at /docs and ReDoc at /redoc from the assets packaged in fastapi-offline (no CDN).
Skipped when /usr/bin/chromium or playwright is missing."""
from __future__ import annotations

from pathlib import Path
from urllib.parse import urlparse

import pytest
import torch

from app.server import ServerOptions, StudioServers, build_studio
from test_app_fixtures import FakeDataset, primed_model

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync"]

pytestmark = pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian chromium is not installed")


@pytest.fixture(scope="module")
def base_url(tmp_path_factory):
    pytest.importorskip("playwright.sync_api")
    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("docs")
    opts = ServerOptions(port=0, viser_port=None, rerun_port=None, recordings=root / "rec")
    studio, vis = build_studio(primed_model(), FakeDataset(root=root / "data"), opts, random_weights=True)
    srv = StudioServers(studio, vis, port=0).start()
    yield srv.url.rstrip("/")
    srv.stop()


def _offline_page(base_url: str, path: str, ready_selector: str) -> tuple[str, list[str], list[str]]:
    """Open ``path`` with only the studio's own host:port reachable; returns (visible text, blocked, loaded)."""
    from playwright.sync_api import sync_playwright

    own = urlparse(base_url).netloc
    blocked: list[str] = []
    loaded: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=FLAGS)
        try:
            page = browser.new_page()

            def route(r):
                if urlparse(r.request.url).netloc == own:
                    loaded.append(r.request.url)
                    r.continue_()
                else:
                    blocked.append(r.request.url)
                    r.abort()

            page.route("**/*", route)
            page.goto(base_url + path, wait_until="load")
            page.wait_for_selector(ready_selector, timeout=30_000)
            text = page.inner_text("body")
        finally:
            browser.close()
    return text, blocked, loaded


def test_swagger_ui_renders_offline(base_url):
    text, blocked, loaded = _offline_page(base_url, "/docs", ".swagger-ui .opblock")
    assert "BEVerse Studio" in text
    assert "/api/health" in text  # the operations come from our own /openapi.json
    assert any(u.endswith("/openapi.json") for u in loaded)
    assert any("swagger-ui-bundle.js" in u for u in loaded)
    assert not [u for u in blocked if not u.startswith("data:")], blocked


def test_redoc_renders_offline(base_url):
    text, blocked, loaded = _offline_page(base_url, "/redoc", "[role=menuitem], .menu-content")
    assert "BEVerse Studio" in text
    assert any("redoc.standalone.js" in u for u in loaded)
    assert not [u for u in blocked if not u.startswith("data:")], blocked
