"""``beverse export-video``: 3 keyframes composed (cameras with projected boxes, top-down, BEV layers, legend) and
encoded; the MP4 is decoded back with OpenCV: frame count, size, pixels within codec tolerance of the composed
pictures, the legend region present; the command line writes a playable H.264 file of sample_data.

Headless Chromium plays the file (a <video> element decodes it). ``BEVERSE_UPDATE_DOCS=1`` also rewrites docs/export_video_frame.png (a demo-checkpoint keyframe of sample_data)."""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from test_app_fixtures import FakeDataset, primed_model
from viewers import legend as lg
from viewers.dataset_view import DatasetView
from viewers.frame import BevLayer
from viewers.pipeline import FramePipeline
from viewers.video import Mp4Writer, VideoOptions, compose, export_video, h264_available, write_docs_still

REPO = Path(__file__).resolve().parents[1]
STILL = REPO / "docs" / "export_video_frame.png"
SMALL = VideoOptions(camera_width=240, bev_height=200)


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("video")
    pipeline = FramePipeline(primed_model(), DatasetView(FakeDataset(root=root / "data")), random_weights=True)
    return [pipeline.frame(f"sample-0-{i}") for i in range(3)]


def _decode(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        out.append(bgr[..., ::-1])
    cap.release()
    return out


def test_composed_picture_has_every_part(frames):
    pic = compose(frames[0], SMALL, n_total=4, t0=frames[0].timestamp)
    h, w = pic.image.shape[:2]
    assert h % 2 == 0 and w % 2 == 0 and pic.image.dtype == np.uint8
    for name in ("title", "cameras", "topdown", "legend", "bev/det_heatmap", "bev/map_pred", "bev/map_diff",
                 "bev/motion_instances"):
        x, y, rw, rh = pic.regions[name]
        assert rw > 0 and rh > 0 and x + rw <= w and y + rh <= h, name
        region = pic.image[y:y + rh, x:x + rw]
        assert region.reshape(-1, 3).std(0).max() > 10, f"{name} is blank"
    # the legend region shows the box legends' colours (burned in from viewers.legend)
    x, y, rw, rh = pic.regions["legend"]
    legend_px = pic.image[y:y + rh, x:x + rw].reshape(-1, 3)
    for sw in lg.legend_for("map_diff").swatches:
        assert (legend_px == sw.color).all(1).any(), sw.label
    # the primed model predicts confident cars: their class colour is drawn in the camera grid and the top-down
    car = lg.legend_for("pred_boxes").swatches[0].color
    for name in ("cameras", "topdown"):
        x, y, rw, rh = pic.regions[name]
        region = pic.image[y:y + rh, x:x + rw].reshape(-1, 3).astype(int)
        assert (np.abs(region - car).max(1) <= 10).sum() > 20, name
    # ...and the GT boxes in their lighter GT colour
    gt_car = lg.gt_class_color(0)
    x, y, rw, rh = pic.regions["topdown"]
    region = pic.image[y:y + rh, x:x + rw].reshape(-1, 3).astype(int)
    assert (np.abs(region - gt_car).max(1) <= 10).sum() > 5


def test_export_decodes_back_to_the_composed_pictures(frames, tmp_path):
    out = tmp_path / "clip" / "three.mp4"
    composed = []
    result = export_video(frames, out, fps=2.0, options=SMALL, n_total=4,
                          on_frame=lambda f, pic: composed.append(pic))
    assert result.frames == 3 and out.is_file()
    assert not list(out.parent.glob("*.tmp*")), "temp file left behind"
    assert result.codec == ("h264" if h264_available() else "mp4v")
    decoded = _decode(out)
    assert len(decoded) == 3
    h, w = composed[0].image.shape[:2]
    assert result.size == (w, h)
    for pic, got in zip(composed, decoded):
        assert got.shape == pic.image.shape
        diff = np.abs(got.astype(np.int16) - pic.image.astype(np.int16))
        assert diff.mean() < 6.0, diff.mean()
        x, y, rw, rh = pic.regions["legend"]
        assert diff[y:y + rh, x:x + rw].mean() < 6.0
        legend_region = got[y:y + rh, x:x + rw]
        assert legend_region.std() > 20  # text, swatches and bars, not a flat area
    # consecutive keyframes differ (a video, not one picture repeated)
    assert np.abs(decoded[0].astype(int) - decoded[2].astype(int)).mean() > 1.0
    if h264_available():
        head = out.read_bytes()[:4096]
        assert b"ftyp" in head and b"avc1" in out.read_bytes()  # H.264 in MP4, what browsers play
        assert head.find(b"moov") != -1 or head.find(b"mdat") == -1  # faststart: moov before mdat


CHROMIUM = Path("/usr/bin/chromium")
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync"]


@pytest.mark.skipif(not CHROMIUM.exists() or not h264_available(), reason="needs Debian chromium and imageio-ffmpeg")
def test_exported_mp4_plays_in_chromium(frames, tmp_path):
    """Headless Chromium loads the file in a <video> element: decodes its size and duration, no media error."""
    import functools
    import http.server
    import threading

    from playwright.sync_api import sync_playwright

    export_video(frames[:2], tmp_path / "play.mp4", fps=2.0, options=SMALL)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tmp_path))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/play.mp4"
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=FLAGS)
            try:
                page = browser.new_page()
                page.set_content(f'<video id="v" muted preload="auto" src="{url}"></video>')
                page.wait_for_function("(() => { const v = document.getElementById('v'); "
                                       "return v.readyState >= 2 || v.error !== null; })()", timeout=30_000)
                state = page.evaluate("(() => { const v = document.getElementById('v'); return "
                                      "{error: v.error && v.error.code, w: v.videoWidth, h: v.videoHeight, "
                                      "duration: v.duration}; })()")
            finally:
                browser.close()
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)
    h, w = compose(frames[0], SMALL).image.shape[:2]
    assert state["error"] is None and (state["w"], state["h"]) == (w, h)
    assert state["duration"] == pytest.approx(1.0, abs=0.05)  # 2 frames at 2 fps


def test_writer_rejects_bad_frames(tmp_path):
    with pytest.raises(ValueError, match="fps"):
        Mp4Writer(tmp_path / "x.mp4", 0)
    with Mp4Writer(tmp_path / "y.mp4", 2) as w:
        with pytest.raises(ValueError, match="even"):
            w.write(np.zeros((11, 10, 3), np.uint8))
        w.write(np.zeros((10, 10, 3), np.uint8))
        with pytest.raises(ValueError, match="10x10"):
            w.write(np.zeros((12, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="no frames"):
        export_video([], tmp_path / "z.mp4")
    assert not (tmp_path / "z.mp4").exists()


def test_cli_is_wired_and_rejects_bad_arguments(tmp_path, capsys):
    from beverse.cli import main

    assert main(["export-video", "--out", str(tmp_path / "x.avi")]) == 2
    assert "must end in .mp4" in capsys.readouterr().err
    assert main(["export-video", "--fps", "0", "--out", str(tmp_path / "x.mp4")]) == 2
    assert not (tmp_path / "x.mp4").exists()


@pytest.mark.slow
@pytest.mark.skipif(not (REPO / "sample_data" / "v1.0-mini").is_dir(), reason="sample_data missing")
def test_cli_exports_a_sample_data_scene(tmp_path):
    out = tmp_path / "scene.mp4"
    env = {**os.environ, "OMP_NUM_THREADS": "2"}
    proc = subprocess.run([str(REPO / ".venv" / "bin" / "python"), "-m", "beverse", "export-video",
                           "--samples", "0:1", "--camera-width", "200", "--device", "cpu", "--out", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "wrote" in proc.stdout and "1 keyframes" in proc.stdout and "h264" in proc.stdout
    assert len(_decode(out)) == 1


@pytest.mark.skipif(os.environ.get("BEVERSE_UPDATE_DOCS") != "1", reason="docs still refreshed on request only")
def test_update_docs_still():
    _write_docs_still()


def _write_docs_still() -> None:
    """The committed still: keyframe 5 of the first sample_data scene with the demo checkpoint."""
    from beverse.data.dataset import BEVerseDataset
    from beverse.loading import load_model

    loaded = load_model("nano", REPO / "sample_data/checkpoints/nano.pth", "cpu", "fp32")
    ds = BEVerseDataset(REPO / "sample_data", "v1.0-mini", loaded.model.cfg, split=None, train=False)
    view = DatasetView(ds)
    scene = view.scenes()[0]
    pipeline = FramePipeline(loaded.model, view)
    frame = pipeline.frame(scene.sample_tokens[5])
    ts0 = float(pipeline.item(scene.sample_tokens[0])["meta"]["timestamp"])
    t0 = ts0 / 1e6 if ts0 > 1e11 else ts0  # microseconds in the tables (as viewers.frame_builder converts)
    pic = write_docs_still(frame, STILL, n_total=len(scene.sample_tokens), t0=t0)
    assert BevLayer.MAP_DIFF in frame.bev and pic.shape[0] > 500
