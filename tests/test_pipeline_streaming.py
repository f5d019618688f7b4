"""The one streamed forward (beverse.streaming): equal to BEVerse.forward bit for bit, and it encodes each input
frame's 6 images once (counted at the image encoder itself, not by the streaming code's own counters)."""
from __future__ import annotations

import pytest
import torch

from beverse.data.dataset import collate
from beverse.streaming import StreamingForward, frame_keys_of, item_frames
from test_app_fixtures import BackboneImages, FakeDataset, primed_model


@pytest.fixture(scope="module")
def model():
    torch.set_num_threads(2)
    return primed_model()


def _same(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize("align, temporal", [(True, True), (False, True), (True, False)])
def test_streamed_forward_equals_the_full_forward(model, align, temporal):
    ds = FakeDataset(n_samples=4)
    stream = StreamingForward(model)
    for token in ("sample-0-0", "sample-0-1", "sample-0-2", "sample-0-3"):
        item = ds.load_sample(token)
        out = stream.forward_item(item, align=align, temporal=temporal)
        with torch.inference_mode():
            full = model(collate([item]), align=align, temporal=temporal)
        assert torch.equal(out.bev_frames, full.bev_frames), token
        assert torch.equal(out.present_bev, full.present_bev), token
        assert torch.equal(out.depth[0, 0], full.depth[0, -1])
        assert _same(out.outputs, full.outputs), token


def test_a_scene_encodes_six_images_per_keyframe(model):
    """5 keyframes of one scene: 5 x 6 images through the encoder (a forward per keyframe would be 5 x 18)."""
    ds = FakeDataset(n_scenes=1, n_samples=5)
    stream = StreamingForward(model)
    calls = BackboneImages(model)
    try:
        for i in range(5):
            stream.forward_item(ds.load_sample(f"sample-0-{i}"))
        assert calls.images == 5 * 6
        assert stream.counters.images_encoded == 5 * 6 and stream.counters.bev_frames_computed == 5
        assert stream.counters.temporal_runs == 5
        stream.forward_item(ds.load_sample("sample-0-4"))  # cached: nothing runs again
        assert calls.images == 30 and stream.counters.temporal_runs == 5
    finally:
        calls.remove()


def test_grid_change_reruns_only_that_task(model):
    from beverse.config import BEVGrid

    ds = FakeDataset()
    stream = StreamingForward(model)
    item = ds.load_sample("sample-0-2")
    stream.forward_item(item)
    runs = dict(stream.counters.decoder_runs)
    grid = BEVGrid((-20.0, 20.0, 0.4), (-12.0, 12.0, 0.4))
    out = stream.forward_item(item, grids={"map": grid})
    assert stream.counters.decoder_runs == {**runs, "map": runs["map"] + 1}
    with torch.inference_mode():
        full = model(collate([item]), grids={"map": grid})
    assert torch.equal(out.outputs["map"], full.outputs["map"]) and out.outputs["map"].shape[-2:] == (60, 100)


def test_forward_batch_equals_a_batched_forward(model):
    ds = FakeDataset()
    items = [ds.load_sample(t) for t in ("sample-0-1", "sample-0-2")]
    batch = collate(items)
    stream = StreamingForward(model)
    out = stream.forward_batch(batch)
    with torch.inference_mode():
        full = model(batch)
    assert torch.allclose(out.present_bev, full.present_bev, atol=1e-5)
    assert out.outputs["map"].shape == full.outputs["map"].shape
    assert torch.allclose(out.outputs["map"], full.outputs["map"], atol=1e-4)
    assert stream.counters.images_encoded == 6 * 3  # frames 0, 1 (sample 1: 1, 0, 1) then frame 2


def test_bad_inputs_are_refused(model):
    ds = FakeDataset()
    item = ds.load_sample("sample-0-1")
    with pytest.raises(ValueError, match="one key per frame"):
        item_frames(item, ["a", "b"])
    with pytest.raises(ValueError, match="input frames"):
        frame_keys_of({"sample_token": "x", "frame_tokens": ["a"]}, 3)
    assert frame_keys_of(item["meta"], 3) == ["sample-0-1", "sample-0-0", "sample-0-1"]
