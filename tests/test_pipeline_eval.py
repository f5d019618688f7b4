"""The one streamed forward in ``beverse eval`` and ``beverse record``: walking a scene's keyframes in order they
encode each input frame's 6 images once (counted at the image backbone itself), and streamed eval gives exactly the
metrics of recomputing all S x 6 images of every keyframe, and the same submission (same boxes, classes and
attributes; values equal to float32 rounding: the fused image encoder convolves 6 images at a time instead of 18,
which changes the last bits) on sample_data with the demo checkpoint."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from torch.utils.data import Subset

from beverse.cache import ByteLRU
from beverse.data.dataset import BEVerseDataset
from beverse.evaluate import DEMO_CHECKPOINT, RESULTS_FILE, evaluate, streamable
from beverse.loading import load_model
from beverse.streaming import StreamingForward
from test_app_fixtures import BackboneImages

REPO = Path(__file__).resolve().parents[1]
DATAROOT = REPO / "sample_data"
N = 5
"""Keyframes evaluated: the first 5 of the first scene (its first keyframe has no past frame in the scene)."""


@pytest.fixture(scope="module")
def loaded():
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # the same thread count in both runs
    yield load_model("nano", DEMO_CHECKPOINT, "cpu", "fp32")
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def dataset(loaded):
    return BEVerseDataset(DATAROOT, "v1.0-mini", loaded.model.cfg, split=None, train=False)


def test_streamed_eval_equals_recomputing_every_image(loaded, dataset, tmp_path):
    model = loaded.model
    calls = BackboneImages(model)
    try:
        full = evaluate(model.cfg, model, dataset, tmp_path / "full", limit=N, verbose=False, streamed=False)
        recomputed = calls.images
        stream = StreamingForward(model, ByteLRU(64 << 20))
        streamed = evaluate(model.cfg, model, dataset, tmp_path / "streamed", limit=N, verbose=False, stream=stream)
        encoded = calls.images - recomputed
    finally:
        calls.remove()
    assert recomputed == N * 3 * 6
    assert encoded == N * 6 and stream.counters.images_encoded == N * 6
    assert stream.counters.bev_frames_computed == N
    assert streamed == full
    assert full["map"]["mIoU"] is not None and full["motion"]["iou_long"] is not None  # something was compared
    a = json.loads((tmp_path / "full" / RESULTS_FILE).read_text())["results"]
    b = json.loads((tmp_path / "streamed" / RESULTS_FILE).read_text())["results"]
    assert len(a) == N and a.keys() == b.keys()
    assert sum(len(v) for v in a.values()) > 0
    for token in a:
        assert len(a[token]) == len(b[token]), token
        for x, y in zip(a[token], b[token]):
            assert {k: v for k, v in x.items() if not isinstance(v, (list, float))} == \
                   {k: v for k, v in y.items() if not isinstance(v, (list, float))}
            for k in ("translation", "size", "rotation", "velocity", "detection_score"):
                assert x[k] == pytest.approx(y[k], rel=1e-5, abs=1e-5), (token, k)


def test_batches_of_two_stream_too(loaded, dataset, tmp_path):
    model = loaded.model
    stream = StreamingForward(model, ByteLRU(64 << 20))
    two = evaluate(model.cfg, model, dataset, tmp_path / "b2", limit=4, verbose=False, batch_size=2, stream=stream)
    one = evaluate(model.cfg, model, dataset, tmp_path / "b1", limit=4, verbose=False, streamed=False)
    assert stream.counters.images_encoded == 4 * 6
    assert two == one


def test_augmented_datasets_are_never_streamed(loaded, dataset):
    train = BEVerseDataset(DATAROOT, "v1.0-mini", loaded.model.cfg, split=None, train=True, seed=0)
    assert streamable(dataset) and streamable(Subset(dataset, [0, 1]))
    assert not streamable(train) and not streamable(Subset(train, [0]))


def test_record_encodes_six_images_per_keyframe(loaded, dataset, tmp_path):
    """``beverse record`` of 4 keyframes of a scene through the studio's frame pipeline: 4 x 6 images through
    the backbone, not 4 x 18, and the recording is written."""
    from viewers.dataset_view import DatasetView
    from viewers.pipeline import FramePipeline
    from viewers.record_cli import plan_scenes, record_scenes

    model = loaded.model
    pipeline = FramePipeline(model, DatasetView(dataset))
    jobs = plan_scenes([dataset.scenes[0]], "0:4", tmp_path)
    calls = BackboneImages(model)
    try:
        record_scenes(pipeline, jobs, 0.3, progress=False)
    finally:
        calls.remove()
    assert calls.images == 4 * 6
    assert pipeline.stream.counters.images_encoded == 4 * 6
    assert jobs[0].path.is_file() and jobs[0].path.stat().st_size > 0
