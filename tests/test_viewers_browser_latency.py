"""Slider release -> redraw in a real headless Chromium (software WebGL) on the studio's viser page: a keyboard step
of the map grid sampler's cell-size slider, timed in the page from the key release to the first animation frame
after the last message batch the page received for it (viser's websocket worker posts each batch to the page). The figure is printed and recorded as a test property
(``slider_release_to_redraw_ms``); nothing is asserted on time (shared machine). Asserted: the grid reached the
server, only the map layer's node was re-sent, and the redraw happened."""
from __future__ import annotations

import time

import pytest

from test_viewers_browser import CHROMIUM, FLAGS, servers, page, tab_view  # noqa: F401  (shared fixtures)

TIMING_SCRIPT = """
(() => {
  window.__ws = []; window.__raf = []; window.__key = null;
  // viser reads its websocket in a Web Worker that posts every message batch to the page: time those
  const NativeWorker = window.Worker;
  window.Worker = function (...args) {
    const w = new NativeWorker(...args);
    w.addEventListener('message', () => window.__ws.push(performance.now()));
    return w;
  };
  window.Worker.prototype = NativeWorker.prototype;
  const NativeWs = window.WebSocket;  // (and a websocket on the page itself, should viser use one)
  window.WebSocket = function (...args) {
    const ws = new NativeWs(...args);
    ws.addEventListener('message', () => window.__ws.push(performance.now()));
    return ws;
  };
  window.WebSocket.prototype = NativeWs.prototype;
  Object.assign(window.WebSocket, {CONNECTING: 0, OPEN: 1, CLOSING: 2, CLOSED: 3});
  const tick = (t) => { window.__raf.push(t); if (window.__raf.length > 20000) window.__raf.splice(0, 10000);
                        requestAnimationFrame(tick); };
  requestAnimationFrame(tick);
  window.addEventListener('keyup', () => { window.__key = performance.now(); }, true);
})();
"""


def _new_view(vis, known, timeout=120.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        for cid, view in list(vis.clients.items()):
            if cid not in known:
                return view
        time.sleep(0.1)
    raise AssertionError("the second tab never connected")


def test_slider_release_to_redraw(page, servers, tab_view, record_property):
    vis = servers.viser
    known = set(vis.clients)
    context = page.context.browser.new_context(viewport={"width": 1400, "height": 860})
    studio = servers.studio
    # this test counts the decoder runs of one slider step: no prefetch meanwhile (tests/test_prefetch.py covers it)
    was, studio.prefetch_enabled = studio.prefetch_enabled, False
    try:
        assert studio.worker.wait_background(600)
        pg = context.new_page()
        pg.add_init_script(TIMING_SCRIPT)
        pg.goto(servers.studio.links.viser, wait_until="load")
        view = _new_view(vis, known)
        assert view.wait_idle(600)
        time.sleep(2.0)
        step0 = float(view.c.grids["map"].step.value)
        pg.wait_for_function("""() => Array.from(document.querySelectorAll('*')).some(e =>
            e.textContent.trim().toLowerCase() === 'grid sampler: map')""", timeout=180_000)
        opened = pg.evaluate("""() => { const els = Array.from(document.querySelectorAll('*')).filter(e =>
            e.textContent.trim().toLowerCase() === 'grid sampler: map');
            if (!els.length) return false; els[els.length - 1].click(); return true; }""")
        assert opened, "the 'grid sampler: map' folder header was not found"
        time.sleep(1.0)
        # the map cell-size thumb (sliders in GUI order: sample, then the three cell sizes map, 3dod, motion)
        found = pg.evaluate("""(v) => { const s = Array.from(document.querySelectorAll('[role=slider]'))
            .find(e => Math.abs(parseFloat(e.getAttribute('aria-valuenow')) - v) < 1e-6 &&
                       e.getAttribute('aria-valuemax') === '3.2');
            if (!s) return false; s.focus(); return document.activeElement === s; }""", step0)
        assert found, "the map cell-size slider thumb was not found / focusable"
        n, runs = view.refreshes, dict(servers.studio.session.counters.decoder_runs)
        pg.keyboard.press("ArrowRight")
        assert view.wait_refresh(n, 600)
        t_server = view.sent_at
        time.sleep(2.0)  # let the browser receive, decode and draw everything
        res = pg.evaluate("""async () => { const k = window.__key;
            const deadline = performance.now() + 120000;
            // the redraw: the first animation frame after the last message batch of this change (wait for it)
            while (performance.now() < deadline) {
              const ws = window.__ws.filter(t => t >= k);
              const last = ws.length ? ws[ws.length - 1] : null;
              const frame = last === null ? undefined : window.__raf.find(t => t > last);
              if (frame !== undefined) return {key: k, messages: ws.length, last: last, frame: frame};
              await new Promise(r => setTimeout(r, 50));
            }
            return {key: k, messages: window.__ws.filter(t => t >= k).length, last: null, frame: null}; }""")
        assert res["key"] is not None and res["messages"] > 0 and res["frame"] is not None, res
        latency_ms = res["frame"] - res["key"]
        record_property("slider_release_to_redraw_ms", round(latency_ms, 1))
        server_ms = (view.sent_at - view.changed_at) * 1e3
        record_property("server_change_to_sent_ms", round(server_ms, 1))
        print(f"\nslider release -> redraw in Chromium: {latency_ms:.0f} ms (last message batch "
              f"{res['last'] - res['key']:.0f} ms after the release; server: GUI update in -> every viser message "
              f"flushed {server_ms:.0f} ms)")
        assert abs(float(view.c.grids["map"].step.value) - (step0 + 0.05)) < 1e-6
        assert view.frame.grids["map"].xbound[2] == pytest.approx(step0 + 0.05)
        after = servers.studio.session.counters.decoder_runs
        assert after["map"] == runs["map"] + 1 and after["3dod"] == runs["3dod"] and after["motion"] == runs["motion"]
        assert set(view.last_sent) <= {"/bev/map_pred", "/bev/map_gt", "/bev/map_diff"} and view.last_sent
        assert t_server > 0
    finally:
        studio.prefetch_enabled = was
        context.close()
