"""A real headless Chromium opens the studio's viser page: the GUI is there, the 3D canvas is not blank, and a
screenshot is kept at docs/studio_viser.png (written only with BEVERSE_UPDATE_DOCS=1). Skipped when /usr/bin/chromium or playwright is missing."""
from __future__ import annotations

import re
import os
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
REPO = Path(__file__).resolve().parents[1]
SCREENSHOT = REPO / "docs" / "studio_viser.png"
SAMPLE_DATA = REPO / "sample_data"
CHECKPOINT = SAMPLE_DATA / "checkpoints" / "nano.pth"

pytestmark = pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian chromium is not installed")


@pytest.fixture(scope="module")
def servers(tmp_path_factory):
    pytest.importorskip("playwright.sync_api")
    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("browser")
    opts = ServerOptions(port=0, viser_port=free_port(), rerun_port=None, recordings=root / "rec")
    model, dataset, random_weights, label = _model_and_data(root)
    checkpoint = None if random_weights else "sample_data/checkpoints/nano.pth"  # the label the GUI shows
    studio, vis = build_studio(model, dataset, opts, random_weights=random_weights, checkpoint=checkpoint,
                               dataset_label=label)
    srv = StudioServers(studio, vis, port=0).start()
    yield srv
    srv.stop()


def _model_and_data(root: Path):
    """sample_data (and its demo checkpoint) when present, else the in-test fake dataset; primed random weights
    without a checkpoint."""
    if (SAMPLE_DATA / "v1.0-mini" / "scene.json").is_file():
        from beverse.data.dataset import BEVerseDataset

        if CHECKPOINT.is_file():
            from app.server import build_model

            model, _ = build_model("nano", CHECKPOINT)
            return model, BEVerseDataset(SAMPLE_DATA, "v1.0-mini", model.cfg), False, "sample_data"
        model = primed_model()
        return model, BEVerseDataset(SAMPLE_DATA, "v1.0-mini", model.cfg), True, "sample_data"
    return primed_model(), FakeDataset(root=root / "data"), True, "fake"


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
    names = [s.name for s in servers.studio.scenes()]
    table = page.locator("#scenes").inner_text()
    assert all(n in table for n in names)
    href = page.locator("#viser-link").get_attribute("href")
    assert href == servers.studio.links.viser


@pytest.fixture(scope="module")
def tab_view(page, servers):
    """The viser page open in the browser; its server-side ClientView once it drew the first frame."""
    vis = servers.viser
    page.goto(servers.studio.links.viser, wait_until="load")
    t0 = time.monotonic()
    while not vis.clients and time.monotonic() - t0 < 120:
        time.sleep(0.1)
    assert vis.clients, "the browser tab never connected"
    view = next(iter(vis.clients.values()))
    assert view.wait_idle(600)
    return view


def test_viser_page_shows_gui_and_scene(page, servers, tab_view, tmp_path):
    view = tab_view
    for text in ("Sample", "Model", "Display", "Depth probe", "future timestep", "score threshold"):
        page.get_by_text(text, exact=True).first.wait_for(state="visible", timeout=60_000)
    if servers.studio.session.random_weights:
        assert page.get_by_text("RANDOM WEIGHTS", exact=False).first.is_visible()
    else:
        assert page.get_by_text("checkpoint sample_data/checkpoints/nano.pth", exact=False).first.is_visible()
    assert page.locator("canvas").count() >= 1
    _pose_for_screenshot(view, random_weights=servers.studio.session.random_weights)

    rgba = view.client.get_render(300, 480, transport_format="png", timeout=120)
    rgb = rgba[..., :3].astype(np.int32)
    assert rgb.std() > 10, "the 3D canvas is blank"
    # several distinct colours are drawn (map, motion instances, boxes, points), not one background
    quantised = {tuple(c) for c in (rgb.reshape(-1, 3)[::7] // 32)}
    assert len(quantised) > 12
    close_notifications(page)
    time.sleep(1.0)
    # the committed picture is refreshed only on request (BEVERSE_UPDATE_DOCS=1), never as a side effect of tests
    shot = SCREENSHOT if os.environ.get("BEVERSE_UPDATE_DOCS") == "1" else tmp_path / SCREENSHOT.name
    shot.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(shot), timeout=180_000)
    assert shot.stat().st_size > 50_000
    assert not page.outside_requests, f"the viser page tried to reach {page.outside_requests[:3]}"


def close_notifications(page) -> None:
    """Close the browser's own notices (e.g. viser's "software WebGL" warning in headless Chromium)."""
    page.evaluate("() => document.querySelectorAll('.mantine-Notification-closeButton').forEach(b => b.click())")
    time.sleep(1.5)  # the closing animation


def _pose_for_screenshot(view, random_weights: bool) -> None:
    """A keyframe with real past frames seen from the first view (the chase preset); with random weights show the
    GT map and no motion (meaningless)."""
    from viewers.viser_scene import INITIAL_PRESET, MapMode, Overlay

    view.apply_preset(INITIAL_PRESET)
    n = view.refreshes
    view.c.sample.value = min(6, int(view.c.sample.max))
    if random_weights:
        view.c.map_mode.value = MapMode.GT.value
        view.c.overlays[Overlay.MOTION_INSTANCES].value = False
        view.c.toggles["trajectories"].value = False
        view.c.score.value = 0.9
    assert view.wait_refresh(n, 600)


def test_bev_texture_orientation_in_the_browser(tab_view):
    """A tensor-layout BEV image ``[H = y, W = x]`` put on the ground the way SceneDrawer does lands with row 0 at
    -y and column W-1 at +x: seen from above (forward up, left on the left) the (row 0, col W-1) marker is at the
    top right and the (row H-1, col 0) marker at the bottom left."""
    view = tab_view
    bev = np.full((10, 20, 3), 128, np.uint8)  # opaque grey: hides the scene below
    bev[0:3, 16:20] = (255, 0, 255)  # -y (right), +x (front): magenta
    bev[7:10, 0:4] = (0, 255, 255)  # +y (left), -x (behind): cyan
    handle = view.client.scene.add_image("/test/orientation", bev, render_width=20.0, render_height=10.0,
                                         format="png", position=(0.0, 0.0, 80.0))
    from viewers.geometry3d import matrix_to_wxyz

    # OpenCV camera looking down: image up = +x (forward), image right = -y (the ego's right)
    rot = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    try:
        for _ in range(10):  # the browser decodes the texture asynchronously (slow on a loaded machine)
            time.sleep(3.0)
            img = view.client.get_render(200, 200, wxyz=tuple(float(v) for v in matrix_to_wxyz(rot)),
                                         position=(0.0, 0.0, 100.0), fov=float(2 * np.arctan(13 / 20)),
                                         transport_format="png", timeout=120)[..., :3]
            i = img.astype(np.int32)
            red = np.argwhere((i[..., 0] > 180) & (i[..., 2] > 180) & (i[..., 1] < 90))  # magenta
            green = np.argwhere((i[..., 1] > 180) & (i[..., 2] > 180) & (i[..., 0] < 90))  # cyan
            if len(red) > 20 and len(green) > 20:
                break
    finally:
        handle.remove()
    assert len(red) > 20 and len(green) > 20
    assert red[:, 0].mean() < 100 and red[:, 1].mean() > 100, "front-right marker at the top right"
    assert green[:, 0].mean() > 100 and green[:, 1].mean() < 100, "rear-left marker at the bottom left"
