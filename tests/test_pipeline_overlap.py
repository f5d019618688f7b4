"""The frame pipeline's overlap (viewers.pipeline, "Overlap"): the camera part and each task's post-processing are
built on the helper thread while the model runs the next stages, and every piece equals a sequential run's
(sample_data keyframes with the demo checkpoint: real detections, GT boxes, GT depth PNGs, map GT); work counters
are unchanged, errors of the helper reach the caller, a cancellation keeps the part already being built."""
from __future__ import annotations

import dataclasses
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

import viewers.pipeline as pipeline_module
from beverse.data.dataset import BEVerseDataset
from beverse.evaluate import DEMO_CHECKPOINT
from beverse.loading import load_model
from viewers.backend import FrameRequest
from viewers.dataset_view import DatasetView
from viewers.pipeline import HELPER_THREAD, Cancelled, FramePipeline

REPO = Path(__file__).resolve().parents[1]
UNTIMED = {"build_s"}
"""Fields holding a measured time (differ between any two runs)."""


def same(a, b, path: str = "") -> None:
    """Assert ``a`` and ``b`` are equal: dataclasses field by field, arrays exactly (shape, dtype, values)."""
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        assert type(a) is type(b), path
        for f in dataclasses.fields(a):
            if f.name not in UNTIMED:
                same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape, path
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), path
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            same(a[k], b[k], f"{path}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{path}[{i}]")
    else:
        assert a == b, path


@pytest.fixture(scope="module")
def setup():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    loaded = load_model("nano", DEMO_CHECKPOINT, "cpu", "fp32")
    ds = BEVerseDataset(REPO / "sample_data", "v1.0-mini", loaded.model.cfg, split=None, train=False)
    yield loaded.model, ds
    torch.set_num_threads(before)


def test_overlapped_frames_equal_sequential_ones(setup, monkeypatch):
    model, ds = setup
    tokens = ds.scenes[0][2][2:5]
    threads: dict[str, set[str]] = {"camera_part": set(), "task_layer": set()}
    for name in threads:
        fn = getattr(pipeline_module, name)

        def spy(*args, _fn=fn, _name=name):
            threads[_name].add(threading.current_thread().name)
            return _fn(*args)
        monkeypatch.setattr(pipeline_module, name, spy)
    seq = FramePipeline(model, DatasetView(ds), overlap=False)
    ovl = FramePipeline(model, DatasetView(ds), overlap=True)
    try:
        for token in tokens:
            a, b = seq.frame(token), ovl.frame(token)
            same(a.part, b.part, token)
            same(a.layers, b.layers, token)
            assert len(b.layers["3dod"].boxes) > 0 and b.part.gt_boxes is not None
            assert any(c.gt_depth is not None for c in b.part.cameras)
        assert all(any(t.startswith(HELPER_THREAD) for t in names) for names in threads.values()), threads
        assert all(any(t == threading.current_thread().name for t in names) for names in threads.values())
        assert dataclasses.asdict(seq.counters) == dataclasses.asdict(ovl.counters)
        assert seq.stream.counters.snapshot() == ovl.stream.counters.snapshot()
        timings: dict[str, float] = {}
        ovl.frame(tokens[-1], FrameRequest(temporal=False), timings)  # new layers, cached part
        assert timings["postprocess"] > 0 and "load_sample" not in timings
    finally:
        ovl.close()


def test_helper_errors_reach_the_caller_and_cancellation_keeps_the_part(setup, monkeypatch):
    model, ds = setup
    token = ds.scenes[0][2][1]
    pipe = FramePipeline(model, DatasetView(ds))
    try:
        def broken(*_args):
            raise RuntimeError("post-processing failed")
        original = pipeline_module.task_layer
        monkeypatch.setattr(pipeline_module, "task_layer", broken)
        with pytest.raises(RuntimeError, match="post-processing failed"):
            pipe.frame(token)
        assert pipe.counters.camera_parts_built == 1  # the part was finished and cached all the same
        monkeypatch.setattr(pipeline_module, "task_layer", original)
        stops = iter([False, False, False, True])  # sample, image encoder, camera part; stop at the temporal model
        pipe.cancelled = lambda: next(stops, True)
        with pytest.raises(Cancelled):
            pipe.frame(ds.scenes[0][2][2])
        assert pipe.counters.camera_parts_built == 2
        pipe.cancelled = lambda: False
        frame = pipe.frame(ds.scenes[0][2][2])
        assert pipe.counters.camera_parts_built == 2 and frame.part is not None and len(frame.layers) == 3
    finally:
        pipe.close()


def test_new_images_decode_on_two_threads_into_the_same_item(setup, monkeypatch):
    """Evaluation mode decodes a keyframe's new images on the decode threads; the item equals one decoded in the
    caller (an inline executor), tensor for tensor."""
    import beverse.data.dataset as dataset_module
    from concurrent.futures import Future

    model, _ = setup
    where: list[str] = []
    real = dataset_module.load_image

    def spy(path):
        where.append(threading.current_thread().name)
        return real(path)
    monkeypatch.setattr(dataset_module, "load_image", spy)

    def fresh():
        return BEVerseDataset(REPO / "sample_data", "v1.0-mini", model.cfg, split=None, train=False)
    idx = 7
    threaded = fresh()[idx]
    assert len(where) == 18 and all(n.startswith("beverse-decode") for n in where)

    class Inline:
        def submit(self, fn, *args):
            f: Future = Future()
            f.set_result(fn(*args))
            return f
    monkeypatch.setattr(dataset_module, "_decoder_pool", lambda: Inline())
    where.clear()
    inline = fresh()[idx]
    assert len(where) == 18 and set(where) == {threading.current_thread().name}
    for key in ("imgs", "rots", "trans", "intrins", "post_rots", "post_trans"):
        assert torch.equal(threaded[key], inline[key]), key
    assert threaded["meta"]["image_paths"] == inline["meta"]["image_paths"]
