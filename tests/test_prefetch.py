"""Background work on the model worker (the studio's prefetch of the next keyframe) and the display-only
duplicate removal of the studio's boxes."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch

from app.server import ServerOptions, build_studio
from app.worker import ModelWorker, raise_if_cancelled
from beverse.postprocess.detection import Detections
from beverse.postprocess.display import DisplayDedupConfig, dedupe_for_display
from test_app_fixtures import FakeDataset, ViserWsClient, free_port, primed_model
from viewers.backend import FrameRequest
from viewers.dataset_view import DatasetView
from viewers.frame_builder import FrameOptions
from viewers.pipeline import FramePipeline


def test_a_foreground_call_stops_background_work_at_its_next_stage_boundary():
    worker = ModelWorker()
    stages, started = [], threading.Event()

    def background_work() -> None:  # 200 stages of 10 ms, a boundary before each
        started.set()
        for i in range(200):
            raise_if_cancelled()
            stages.append(i)
            time.sleep(0.01)

    try:
        worker.background(background_work)
        assert started.wait(10)
        time.sleep(0.05)
        t0 = time.monotonic()
        assert worker.call(lambda: "answer") == "answer"
        waited = time.monotonic() - t0
        assert worker.wait_background(10)
        assert worker.background_stopped == 1 and worker.background_done == 0
        assert 0 < len(stages) < 200, "it ran, then stopped"
        assert waited < 1.0, f"the call waited {waited:.2f} s for background work (one stage is 10 ms)"
        assert worker.stats()["calls"] == 1, "background work is not counted as a call"
    finally:
        worker.shutdown()


def test_queued_background_work_is_skipped_and_finished_work_counted():
    worker = ModelWorker()
    ran = []
    try:
        worker.background(lambda: ran.append("first"))
        assert worker.wait_background(10) and ran == ["first"] and worker.background_done == 1
        gate = threading.Event()
        blocker = threading.Thread(target=lambda: worker.call(gate.wait, 10))
        blocker.start()
        time.sleep(0.05)  # the worker is busy with the blocking call
        token = worker.background(lambda: ran.append("second"))
        token.cancel()  # e.g. preempted by the next user call while still queued
        gate.set()
        blocker.join(10)
        assert worker.wait_background(10)
        assert ran == ["first"] and worker.background_stopped == 1
    finally:
        worker.shutdown()


@pytest.fixture(scope="module")
def prefetching(tmp_path_factory):
    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("prefetch")
    opts = ServerOptions(port=0, viser_port=free_port(), rerun_port=None, recordings=root / "rec")
    assert opts.prefetch, "beverse serve prefetches by default"
    studio, vis = build_studio(primed_model(), FakeDataset(root=root / "data"), opts, random_weights=True,
                               dataset_label="fake")
    yield studio, vis, root
    vis.stop()
    studio.close()


def test_an_idle_tab_has_its_next_keyframe_computed_before_it_asks(prefetching):
    studio, vis, root = prefetching
    client = ViserWsClient(vis.port)
    try:
        client.wait_for(lambda m: m.get("name") == "/lss/points", timeout=300)
        t0 = time.monotonic()
        while not vis.clients and time.monotonic() - t0 < 30:
            time.sleep(0.05)
        view = next(iter(vis.clients.values()))
        assert view.wait_idle(300) and view.wait_prefetch_hint(60) and studio.worker.wait_background(300)
        scene = view._scene()
        assert int(view.c.sample.value) == 0
        nxt = scene.sample_tokens[1]
        totals = studio.session.counters.snapshot()
        assert totals["prefetches"] == 1 and totals["camera_parts_built"] == 2, totals
        # "sample +1": no image encoded, no decoder run, no camera part built: it was all prefetched, and the
        # six camera panels were drawn ahead by the tab
        assert view.wait_idle(300)
        n, hits = view.refreshes, view.pictures.hits
        client.set_value("sample", 1)
        assert view.wait_refresh(n, 300)
        assert "panel/CAM_BACK" in view.last_sent and view.pictures.hits - hits >= 6
        assert view.frame.sample_token == nxt
        work = view.frame.counters["work"]
        assert work["images_encoded"] == 0 and work["camera_parts_built"] == 0, work
        assert all(v == 0 for v in work["decoder_runs"].values()), work
        # the prefetched frame is the frame: the same as a fresh pipeline computes it
        fresh = FramePipeline(primed_model(), DatasetView(FakeDataset(root=root / "data")))
        ref = fresh.frame(nxt, FrameRequest.with_grids(studio.grids()))
        np.testing.assert_allclose(view.frame.pred_boxes.centers, ref.pred_boxes.centers, atol=1e-5)
        np.testing.assert_allclose(view.frame.part.depth, ref.part.depth, atol=1e-5)
        fresh.close()
        assert view.wait_prefetch_hint(60) and studio.worker.wait_background(300)
        assert studio.session.counters.snapshot()["prefetches"] == 2, "then keyframe 2 in turn"
    finally:
        client.close()


def test_display_dedup_removes_only_what_dedupe_for_display_removes():
    model = primed_model()
    ds = FakeDataset()
    raw = FramePipeline(model, DatasetView(ds), options=FrameOptions(display_dedup=DisplayDedupConfig()))
    shown = FramePipeline(model, DatasetView(ds))  # the studio default: on
    assert FrameOptions().display_dedup.enabled
    try:
        a, b = raw.frame("sample-0-2"), shown.frame("sample-0-2")
        la, lb = a.layers["3dod"], b.layers["3dod"]
        assert la.duplicates_removed == 0 and lb.duplicates_removed > 0, "random weights: many duplicate peaks"
        assert len(lb.boxes) + lb.duplicates_removed == len(la.boxes)
        # the same boxes as dedupe_for_display of the raw ones (ego frame, bottom-centre boxes)
        bx = la.boxes
        boxes9 = np.concatenate([bx.centers[:, :2], (bx.centers[:, 2] - bx.sizes[:, 2] / 2)[:, None], bx.sizes,
                                 bx.yaw[:, None], bx.velocity], 1)
        det = Detections(torch.as_tensor(boxes9), torch.as_tensor(bx.scores), torch.as_tensor(bx.labels))
        want = dedupe_for_display(det, DisplayDedupConfig(enabled=True))
        assert sorted(np.round(lb.boxes.scores, 6).tolist()) == sorted(np.round(want.scores.numpy(), 6).tolist())
        np.testing.assert_allclose(np.sort(lb.boxes.centers[:, 0]), np.sort(want.boxes[:, 0].numpy()), atol=1e-4)
    finally:
        raw.close()
        shown.close()


def test_serve_flags_for_prefetch_and_raw_boxes():
    import argparse

    from app import cli

    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    a = p.parse_args([])
    assert not a.no_prefetch and not a.raw_boxes
    b = p.parse_args(["--no-prefetch", "--raw-boxes"])
    assert b.no_prefetch and b.raw_boxes
