"""A real headless Chromium opens the studio's viser page: the GUI is there, the 3D canvas is not blank, and a
screenshot is kept at docs/studio_viser.png. Skipped when /usr/bin/chromium or playwright is missing."""
from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from app.server import ServerOptions, StudioServers, build_studio
from test_app_fixtures import FakeDataset, free_port, primed_model

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync"]
SCREENSHOT = Path(__file__).resolve().parents[1] / "docs" / "studio_viser.png"

pytestmark = pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian chromium is not installed")


@pytest.fixture(scope="module")
def servers(tmp_path_factory):
    pytest.importorskip("playwright.sync_api")
    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("browser")
    opts = ServerOptions(port=0, viser_port=free_port(), rerun_port=None, recordings=root / "rec")
    studio, vis = build_studio(primed_model(), FakeDataset(root=root / "data"), opts, random_weights=True,
                               dataset_label="fake")
    srv = StudioServers(studio, vis, port=0).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def page(servers):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=FLAGS)
        pg = browser.new_page(viewport={"width": 1400, "height": 860})
        outside: list[str] = []

        def block(route):
            outside.append(route.request.url)
            route.abort()

        pg.route(re.compile(r"^(?!https?://127\.0\.0\.1[:/]|data:|blob:)"), block)
        pg.outside_requests = outside
        yield pg
        browser.close()


def test_landing_page_links_to_viser(page, servers):
    page.goto(servers.url + "/", wait_until="load")
    assert page.locator("#scenes").inner_text().count("scene-000") == 2
    href = page.locator("#viser-link").get_attribute("href")
    assert href == servers.studio.links.viser


def test_viser_page_shows_gui_and_scene(page, servers):
    vis = servers.viser
    page.goto(servers.studio.links.viser, wait_until="load")
    t0 = time.monotonic()
    while not vis.clients and time.monotonic() - t0 < 120:
        time.sleep(0.1)
    assert vis.clients, "the browser tab never connected"
    view = next(iter(vis.clients.values()))
    assert view.wait_idle(600)
    for text in ("Sample", "Model", "Display", "Depth probe", "future timestep", "score threshold"):
        page.get_by_text(text, exact=True).first.wait_for(state="visible", timeout=60_000)
    assert page.get_by_text("RANDOM WEIGHTS", exact=False).first.is_visible()
    assert page.locator("canvas").count() >= 1

    rgba = view.client.get_render(300, 480, transport_format="png", timeout=120)
    rgb = rgba[..., :3].astype(np.int32)
    assert rgb.std() > 10, "the 3D canvas is blank"
    # several distinct colours are drawn (map, motion instances, boxes, points), not one background
    quantised = {tuple(c) for c in (rgb.reshape(-1, 3)[::7] // 32)}
    assert len(quantised) > 12
    time.sleep(1.0)
    SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOT))
    assert SCREENSHOT.stat().st_size > 50_000
    assert not page.outside_requests, f"the viser page tried to reach {page.outside_requests[:3]}"
