"""Screenshot of a ``.rrd`` recording in rerun's web viewer, taken in headless Chromium (software WebGL).

``python -m viewers.rerun_screenshot --scene scene-0655 --samples 4:5 OUT.png [--depth-tab]`` (how
``docs/studio_rerun.png`` was taken) runs the nano checkpoint on ``sample_data`` through the frame pipeline and
streams the keyframes live into the web viewer (:class:`viewers.rerun_live.RerunLive`, which sends the studio
blueprint as the default of the stream), as ``beverse serve`` does: :func:`live_screenshot`.

``python -m viewers.rerun_screenshot --rrd FILE.rrd OUT.png [--tab depth] [--wait 90]`` starts rerun's web viewer (the
CLI of the rerun-sdk wheel, :class:`viewers.rerun_live.RerunLive`, loopback), serves the file over HTTP on loopback
(with the CORS header the viewer's fetch needs), opens ``viewer?url=http://.../FILE.rrd`` in Chromium at ``--width`` x ``--height``, waits ``--wait`` seconds (software WebGL on a loaded CPU is slow:
the viewer has to download the wasm, decode the recording and draw every view), optionally clicks a tab of the
studio blueprint by its name, and writes the PNG. Used for ``docs/studio_rerun.png`` and ``docs/rerun_*.png``.
"""
from __future__ import annotations

import argparse
import functools
import socket
import threading
import time
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import quote

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = ["--no-sandbox", "--disable-gpu",
         "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update",
         "--disable-sync"]
"""Chromium with WebGL on SwiftShader (no GPU on the machine)."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _CorsHandler(SimpleHTTPRequestHandler):
    def end_headers(self) -> None:
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()

    def log_message(self, *args) -> None:  # quiet
        pass


def _keep_painting(page, seconds: float, width: int, height: int) -> None:
    """Wait ``seconds`` while moving the mouse in the empty top bar: the viewer (egui) repaints, and ingests the
    recording, only when something asks for a frame; an idle headless page can stall after the first chunk."""
    t_end = time.monotonic() + seconds
    i = 0
    while time.monotonic() < t_end:
        page.mouse.move(width * (0.55 + 0.05 * (i % 2)), 12)
        i += 1
        time.sleep(0.5)


def screenshot(rrd: Path, out: Path, tab: str | None = None, wait_s: float = 90.0, width: int = 1920,
               height: int = 1080, stream: bool = True) -> Path:
    """Open ``rrd`` in the web viewer, wait, click ``tab`` (a tab title of the blueprint) and save ``out``.
    ``stream``: the viewer is opened on the live proxy first and the file streamed into it (as the studio streams);
    else the viewer fetches the file over HTTP (``?url=http://...``), which stalls in headless Chromium at times."""
    from playwright.sync_api import sync_playwright

    from viewers.rerun_live import RerunLive

    rrd = Path(rrd).resolve()
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_CorsHandler, directory=str(rrd.parent)))
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    file_url = f"http://127.0.0.1:{httpd.server_address[1]}/{quote(rrd.name)}"
    live = RerunLive("127.0.0.1", _free_port(), _free_port()).start()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=FLAGS)
            page = browser.new_page(viewport={"width": width, "height": height})
            page.on("console", lambda m: m.type == "error" and print(f"viewer {m.type}: {m.text[:3000]}"))
            if stream:
                import rerun as rr

                from viewers.record import APPLICATION_ID

                page.goto(live.viewer_url, timeout=120_000)
                _keep_painting(page, 20.0, width, height)  # the viewer is up and connected to the proxy
                rec = rr.RecordingStream(APPLICATION_ID)
                rec.connect_grpc(live.grpc_url)
                rec.log_file_from_path(rrd)
                rec.flush()
            else:
                page.goto(f"http://127.0.0.1:{live.web_port}/?url={quote(file_url, safe='')}", timeout=120_000)
            _keep_painting(page, wait_s, width, height)
            if tab is not None:
                page.get_by_text(tab, exact=True).first.click()
                _keep_painting(page, wait_s / 2, width, height)
            out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(out), timeout=240_000)
            browser.close()
    finally:
        live.stop()
        httpd.shutdown()
    return out


DEPTH_TAB_XY = (110, 50)
"""Where the blueprint's "depth" tab title sits in the viewer page (pixels; rerun 0.46.1's layout)."""


def live_screenshot(frames, out: Path, wait_s: float = 170.0, depth_tab: bool = False, width: int = 1600,
                    height: int = 1000) -> list[Path]:
    """Stream ``frames`` (:class:`viewers.frame.StudioFrame`) live into the web viewer, wait ``wait_s`` (software
    WebGL ingests and draws slowly), save ``out`` and, with ``depth_tab``, ``<out>_depth.png`` of the depth tab."""
    from playwright.sync_api import sync_playwright

    from viewers.rerun_live import RerunLive

    live = RerunLive("127.0.0.1", _free_port(), _free_port()).start()
    shots = [Path(out)]
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=FLAGS)
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(live.viewer_url, timeout=120_000)
            _keep_painting(page, 15.0, width, height)
            for f in frames:
                live.log(f)
            _keep_painting(page, wait_s, width, height)
            Path(out).parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(out), timeout=280_000)
            if depth_tab:
                page.mouse.click(*DEPTH_TAB_XY)
                _keep_painting(page, wait_s / 2, width, height)
                shots.append(Path(out).with_name(Path(out).stem + "_depth.png"))
                page.screenshot(path=str(shots[-1]), timeout=280_000)
            browser.close()
    finally:
        live.stop()
    return shots


def scene_frames(scene: str, samples: str, dataroot: Path = Path("sample_data"), version: str = "v1.0-mini",
                 config: str = "nano", checkpoint: Path | None = Path("sample_data/checkpoints/nano.pth")) -> list:
    """The frames of ``samples`` (``A:B``) of ``scene`` through the studio's frame pipeline (CPU, fp32)."""
    import torch

    from beverse.config import get_config
    from beverse.data.dataset import BEVerseDataset
    from beverse.loading import load_model
    from viewers.dataset_view import DatasetView
    from viewers.pipeline import FramePipeline
    from viewers.record_cli import find_scene, parse_range

    torch.set_num_threads(min(torch.get_num_threads(), 2))
    cfg = get_config(config)
    dataset = BEVerseDataset(dataroot, version, cfg, split=None, train=False)
    _, _, tokens = find_scene(scene, dataset.scenes)
    loaded = load_model(cfg, checkpoint if checkpoint is not None and Path(checkpoint).exists() else None, "cpu",
                        "fp32")
    pipeline = FramePipeline(loaded.model, DatasetView(dataset), random_weights=loaded.random_weights,
                             autocast=loaded.autocast)
    return [pipeline.frame(tokens[i]) for i in parse_range(samples, len(tokens))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--rrd", type=Path, default=None, help="open this recording (else --scene is streamed live)")
    ap.add_argument("--scene", default="scene-0655")
    ap.add_argument("--samples", default="4:5")
    ap.add_argument("--depth-tab", action="store_true", help="also <out>_depth.png of the depth tab (live)")
    ap.add_argument("--tab", default=None, help="click this blueprint tab first (e.g. depth, scene)")
    ap.add_argument("--wait", type=float, default=170.0, help="seconds to let the viewer load and draw")
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=1000)
    ap.add_argument("--http", action="store_true", help="let the viewer fetch the file instead of streaming it")
    a = ap.parse_args(argv)
    if a.rrd is None:
        print(live_screenshot(scene_frames(a.scene, a.samples), a.out, a.wait, a.depth_tab, a.width, a.height))
    else:
        print(screenshot(a.rrd, a.out, a.tab, a.wait, a.width, a.height, stream=not a.http))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
