"""The viser studio's views in a real headless Chromium (software WebGL), on sample_data and the demo checkpoint
when present (else the fake dataset): the legend panel exists for what is shown and its colours are the colours
drawn, labels stay few on a crowded frame, sliders show their values in metres / seconds, camera presets move the
camera and arrow keys on a focused slider do not, the depth-debugging panels are shown at full size and a click
on a camera image probes that pixel, the worst-frames list is computed with progress and one click jumps to a
frame. Skipped when /usr/bin/chromium or playwright is missing."""
from __future__ import annotations

import dataclasses
import os
import re
import time

import numpy as np
import pytest

from test_viewers_browser import CHROMIUM, FLAGS, page, servers, tab_view  # noqa: F401  (shared fixtures)

pytestmark = pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian chromium is not installed")

LEGENDS_JS = """() => Array.from(document.querySelectorAll('.beverse-legend')).map(e => ({
    key: e.dataset.key,
    swatches: Array.from(e.querySelectorAll('[data-color]')).map(s => [s.dataset.color, s.textContent.trim()]),
    gradient: Array.from(e.querySelectorAll('div')).map(d => d.style.background || '')
        .filter(b => b.includes('gradient'))[0] || null}))"""


def _hex(c) -> str:
    return "#{:02x}{:02x}{:02x}".format(*(int(v) for v in c))


def _set(view, handle, value, timeout=600):
    """Set a GUI value from the server (fires its callbacks like a browser change) and wait for the redraw."""
    n = view.refreshes
    handle.value = value
    assert view.wait_refresh(n, timeout), f"no refresh after {handle.label} = {value}"


def _wait(predicate, timeout=120.0, what="condition"):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def _click(page, text, exact=True):
    """Click a GUI element by its text (the software-rendered page can be slow to settle: long timeouts)."""
    el = page.get_by_text(text, exact=exact).first
    el.wait_for(state="visible", timeout=180_000)
    el.click(timeout=180_000)


def _docs_screenshot(page, name: str) -> None:
    """docs/<name> on request (BEVERSE_UPDATE_DOCS=1), never as a side effect of a test run."""
    if os.environ.get("BEVERSE_UPDATE_DOCS") != "1":
        return
    from test_viewers_browser import REPO, close_notifications

    close_notifications(page)
    time.sleep(2.0)
    page.screenshot(path=str(REPO / "docs" / name), timeout=180_000)


def _legends(page):
    return {d["key"]: d for d in page.evaluate(LEGENDS_JS)}


def test_labels_stay_few_and_apart_on_a_crowded_frame(tab_view):
    from viewers.frame import Boxes
    from viewers.legend import box_label
    from viewers.viser_scene import LABEL_MAX_DISTANCE_M, LABEL_MIN_SEPARATION_M, MAX_LABELS

    view = tab_view
    frame = view.frame
    xs, ys = np.meshgrid(np.arange(-50.0, 50.0, 2.5), np.arange(-50.0, 50.0, 2.5))
    n = xs.size  # 1600 boxes, 2.5 m apart: every label would overlap its neighbours
    rng = np.random.default_rng(0)
    boxes = Boxes(centers=np.stack([xs.ravel(), ys.ravel(), np.full(n, 0.8)], 1).astype(np.float32),
                  sizes=np.tile(np.array([[2.0, 1.0, 1.6]], np.float32), (n, 1)), yaw=np.zeros(n, np.float32),
                  velocity=np.zeros((n, 2), np.float32), labels=np.arange(n) % 10,
                  scores=rng.uniform(0.5, 1.0, n).astype(np.float32))
    layer = dataclasses.replace(frame.layers["3dod"], boxes=boxes)
    crowded = dataclasses.replace(frame, pred_boxes=boxes, layers={**frame.layers, "3dod": layer})
    state = view._view_state()
    try:
        with view.client.atomic():
            view.drawer.draw(crowded, state)
        shown = [h for h in view.drawer._labels if h.visible]
        assert len(shown) == MAX_LABELS, "the top-N labels, no more"
        pos = np.array([h.position for h in shown])[:, :2]
        d = np.hypot(*(pos[:, None] - pos[None]).transpose(2, 0, 1))
        assert d[~np.eye(len(pos), dtype=bool)].min() >= LABEL_MIN_SEPARATION_M, "labels never stacked"
        assert np.hypot(*pos.T).max() <= LABEL_MAX_DISTANCE_M
        for h in shown:  # class + score, e.g. "traffic cone 0.97"
            assert re.fullmatch(r"[a-z ]+ \d\.\d\d", h.text), h.text
        labelled = {h.text for h in shown}
        top = sorted(range(n), key=lambda i: -boxes.scores[i])[0]
        if np.hypot(*boxes.centers[top, :2]) <= LABEL_MAX_DISTANCE_M:
            assert box_label(int(boxes.labels[top]), float(boxes.scores[top])) in labelled, "best box labelled"
        # fewer on request
        _set(view, view.c.max_labels, 3)
        with view.client.atomic():
            view.drawer.draw(crowded, view._view_state())
        assert len([h for h in view.drawer._labels if h.visible]) == 3
    finally:
        with view.client.atomic():
            view.drawer.draw(frame, view._view_state())
        _set(view, view.c.max_labels, MAX_LABELS)


def test_legend_panel_matches_the_drawn_colours(page, tab_view):
    from viewers import legend as L
    from viewers.viser_scene import Overlay, legend_keys, rgba_layer

    view = tab_view
    _set(view, view.c.overlays[Overlay.DET_HEATMAP], True)
    try:
        want = legend_keys(view.frame, view._view_state())
        legends = _wait(lambda: (lambda d: d if list(d) == want else None)(_legends(page)), 60,
                        f"legends {want} in the page")
        assert "det_heatmap" in legends and "map_pred" in legends and "pred_boxes" in legends
        # predicted boxes: every drawn colour is the legend's colour of that class
        pred_legend = dict((name, col) for col, name in legends["pred_boxes"]["swatches"])
        pred = view.frame.pred_boxes.above(view.view_score())
        h = view.drawer._h["/boxes/pred"]
        drawn = {_hex(c) for c in np.asarray(h.colors).reshape(-1, 3)}
        if len(pred):
            assert drawn == {pred_legend[L.CLASS_NAMES[int(k)]] for k in np.unique(pred.labels)}
        # GT boxes: dashed, every drawn colour is a GT legend colour, none equal to any prediction colour
        gt_legend = dict((name, col) for col, name in legends["gt_boxes"]["swatches"])
        assert len(gt_legend) == len(pred_legend) == len(L.CLASS_NAMES)
        assert not set(gt_legend.values()) & set(pred_legend.values()), "pred and GT differ for every class"
        gt = view.frame.gt_boxes
        if gt is not None and len(gt):
            g = view.drawer._h["/boxes/gt"]
            assert {_hex(c) for c in np.asarray(g.colors).reshape(-1, 3)} == \
                {gt_legend[L.CLASS_NAMES[int(k)]] for k in np.unique(gt.labels)}
            assert len(np.asarray(g.points)) > 12 * len(gt), "GT edges are cut into dashes"
        # map: every opaque pixel of the drawn texture is a legend colour
        from viewers.frame import BevLayer

        rgba = rgba_layer(BevLayer.MAP_PRED, view.frame.bev[BevLayer.MAP_PRED].at(0))
        opaque = {_hex(c) for c in rgba[rgba[..., 3] > 0][:, :3]}
        assert opaque and opaque <= {c for c, _ in legends["map_pred"]["swatches"]}
        # heatmap: the colour bar's gradient is the layer's colour map at 11 stops
        grad = legends["det_heatmap"]["gradient"]
        stops = [tuple(int(v) for v in m) for m in re.findall(r"rgb\((\d+), (\d+), (\d+)\)", grad)]
        bar = L.legend_for(BevLayer.DET_HEATMAP).bar
        assert stops == [tuple(int(v) for v in c) for c in bar.colors(np.linspace(0, 1, 11))]
    finally:
        _set(view, view.c.overlays[Overlay.DET_HEATMAP], False)
    _wait(lambda: "det_heatmap" not in _legends(page), 60, "the heatmap legend to go with its layer")


def test_camera_preset_buttons_move_the_camera(page, tab_view):
    from viewers.viser_scene import CAMERA_PRESETS, CameraPreset

    view = tab_view
    for preset in (CameraPreset.TOP_DOWN, CameraPreset.DRIVER, CameraPreset.FOLLOW_EGO):
        _click(page, preset.value)
        pose = CAMERA_PRESETS[preset]
        _wait(lambda: np.allclose(view.client.camera.position, pose.position, atol=0.05), 60,
              f"the camera at the {preset.value} pose")


def test_arrow_keys_on_a_focused_slider_do_not_move_the_camera(page, tab_view):
    view = tab_view
    start = np.array(view.client.camera.position)
    wxyz = np.array(view.client.camera.wxyz)
    found = page.evaluate("""() => { const s = Array.from(document.querySelectorAll('[role=slider]'))
        .find(e => e.getAttribute('aria-valuemax') === '30');
        if (!s) return false; s.focus(); return document.activeElement === s; }""")
    assert found, "the max-labels slider thumb was not found / focusable"
    before = int(view.c.max_labels.value)
    page.keyboard.down("ArrowRight")  # held: viser's camera controls would orbit 50 deg/s
    time.sleep(1.0)
    page.keyboard.up("ArrowRight")
    _wait(lambda: int(view.c.max_labels.value) > before, 30, "the slider to move")
    time.sleep(1.5)  # any camera motion would have been reported by now
    assert np.allclose(view.client.camera.position, start, atol=1e-3)
    assert np.allclose(view.client.camera.wxyz, wxyz, atol=1e-3)
    # the guard is scoped to GUI controls: the same key on the page body still moves the camera
    page.evaluate("() => document.activeElement && document.activeElement.blur()")
    page.keyboard.down("ArrowRight")
    time.sleep(1.0)
    page.keyboard.up("ArrowRight")
    _wait(lambda: not np.allclose(view.client.camera.wxyz, wxyz, atol=1e-3), 30, "the camera to orbit")
    _set(view, view.c.max_labels, before)
    view.apply_preset(__import__("viewers.viser_scene", fromlist=["INITIAL_PRESET"]).INITIAL_PRESET)


def _open_folder(page, title):
    _click(page, title)
    time.sleep(0.5)


def test_sliders_show_their_values(page, tab_view):
    from viewers.viser_app import grid_markdown

    view = tab_view
    _open_folder(page, "grid sampler: map")

    def shown(g):
        text = grid_markdown(g).replace("**", "")
        return page.get_by_text(text, exact=False).count() > 0

    _wait(lambda: shown(view.frame.grids["map"]), 60, "the trained map grid in metres")
    try:
        _set(view, view.c.grids["map"].x, (-20.0, 20.0))
        assert view.frame.grids["map"].xbound[:2] == (-20.0, 20.0)
        _wait(lambda: page.get_by_text("x -20.0 … 20.0 m", exact=False).count() > 0, 60, "the new x range")
        assert shown(view.frame.grids["map"])
        # the horizon in seconds: marks on the slider and the value beside it
        for mark in ("now", "+0.5 s", "+1.0 s", "+1.5 s", "+2.0 s"):
            assert page.get_by_text(mark, exact=True).count() > 0, mark
        _set(view, view.c.timestep, 3)
        _wait(lambda: page.get_by_text("future timestep shown: +1.5 s", exact=False).count() > 0, 60,
              "the timestep in seconds")
    finally:
        _set(view, view.c.timestep, 0)
        n = view.refreshes
        view._reset_grids()
        assert view.wait_refresh(n, 600)
    _open_folder(page, "grid sampler: map")


def test_depth_debugging_panels_are_full_size_and_a_camera_click_probes(page, tab_view):
    from beverse.config import CAMERA_NAMES

    view = tab_view
    _click(page, "depth debugging · worst frames")
    _click(page, "Depth debugging")
    h, w = view.frame.cameras[0].image.shape[:2]
    n_panels = 4 if view.frame.cameras[0].gt_depth is not None else 2

    def panels():
        imgs = page.evaluate("""() => Array.from(document.images).map(i => [i.naturalWidth, i.naturalHeight,
            i.getBoundingClientRect().width, i.getBoundingClientRect().height])""")
        return [i for i in imgs if i[0] == w and i[1] > h] or None  # the image plus its title and colour bar

    shown = _wait(lambda: (lambda p: p if p and len(p) >= n_panels else None)(panels()), 120, "depth panels")
    for nat_w, nat_h, css_w, css_h in shown:
        assert css_w >= nat_w - 1 and css_h >= nat_h - 1, "shown at (at least) the network-input size"
    _docs_screenshot(page, "viser_depth_debugging.png")
    metrics = view.c.depth_metrics.content
    if n_panels == 4:
        assert all(cam in metrics for cam in CAMERA_NAMES) and "AbsRel" in metrics and "δ<1.25" in metrics
    # a real click on CAM_BACK's image on its frustum: look along that camera from just behind it
    cam = next(c for c in view.frame.cameras if c.name == "CAM_BACK")
    fwd = cam.cam_to_ego[:3, 2]
    pos = cam.cam_to_ego[:3, 3] - 0.6 * fwd
    n = view.refreshes
    with view.client.atomic():
        view.client.camera.position = tuple(float(v) for v in pos)
        view.client.camera.look_at = tuple(float(v) for v in pos + 10 * fwd)
    time.sleep(2.0)
    box = page.locator("canvas").first.bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    _wait(lambda: view.probe is not None and view.probe.camera == "CAM_BACK" and view.refreshes > n, 120,
          "a probe of CAM_BACK")
    assert view.wait_idle(120)
    assert abs(view.probe.u - (w - 1) / 2) < 0.1 * w and abs(view.probe.v - (h - 1) / 2) < 0.15 * h
    assert view.c.depth_camera.value == "CAM_BACK"
    assert view.c.depth_metrics.content.startswith("**CAM_BACK**")
    assert "CAM_BACK" in view.c.depth_all_text.content
    view.apply_preset(__import__("viewers.viser_scene", fromlist=["INITIAL_PRESET"]).INITIAL_PRESET)


def test_worst_frames_list_jumps_to_the_frame(page, tab_view):
    view = tab_view
    _click(page, "depth debugging · worst frames")
    _click(page, "Worst frames")
    _click(page, "compute metrics of every keyframe of the scene")
    page.get_by_text("computing keyframe", exact=False).first.wait_for(state="visible", timeout=120_000)
    rows = _wait(lambda: view.worst_rows, 1200, "the scene's rows")
    assert len(rows) == len(view._scene().sample_tokens)
    buttons = page.get_by_text(re.compile(r"^keyframe \d+ · "))
    buttons.first.wait_for(state="visible", timeout=60_000)
    _docs_screenshot(page, "viser_worst_frames.png")
    label = buttons.first.inner_text()
    target = int(re.match(r"keyframe (\d+)", label).group(1))
    column = str(view.c.worst_sort.value)
    from viewers.worst_frames import worst_first

    assert worst_first(rows, column)[0].index_in_scene == target, "the first button is the worst frame"
    if int(view.c.sample.value) == target:  # make the jump visible
        _set(view, view.c.sample, (target + 1) % len(rows))
    n = view.refreshes
    buttons.first.click(timeout=180_000)
    _wait(lambda: int(view.c.sample.value) == target, 60, "the sample slider at the worst frame")
    assert view.wait_refresh(n, 600)
    assert view.frame.index_in_scene == target
    # cached: a second request is instant and computes nothing
    scans, t0 = view.scans, time.perf_counter()
    view.scan_scene()
    assert view.scans == scans and time.perf_counter() - t0 < 1.0
    # sortable by another column (worst first)
    view.c.worst_sort.value = "depth/abs_rel" if "depth/abs_rel" in view.c.worst_sort.options else "det/fn"
    col = str(view.c.worst_sort.value)
    best = worst_first(rows, col)[0]
    _wait(lambda: view.c.worst_jumps and view.c.worst_jumps[0].label.startswith(f"keyframe {best.index_in_scene} "),
          30, "the list re-sorted")
