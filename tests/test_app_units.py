"""Studio pieces without servers: the byte-bounded cache, grid validation, dataset view, recordings folder, and the
streaming session being exactly the model's full forward."""
from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch

from app.cli import add_arguments, main as serve_main
from app.dataset_view import DatasetView, UnknownToken
from app.grids import MAX_CELLS, GridError, validate_grid
from app.recordings import RecordingNotFound, RecordingStore
from app.server import is_loopback
from app.session import ModelSession
from app.stage_cache import ByteLRU, nbytes
from beverse.config import DET_GRID, BEVGrid
from beverse.data.dataset import collate
from test_app_fixtures import FakeDataset, primed_model
from viewers.backend import FrameRequest

TASKS = ("map", "3dod", "motion")


def test_byte_lru_evicts_least_recent_by_bytes():
    cache = ByteLRU(3000)
    for k in "abc":
        cache.put(k, np.zeros(1000, np.uint8))
    assert cache.get("a") is not None  # a is now the most recent
    cache.put("d", np.zeros(1000, np.uint8))
    assert "b" not in cache and {"a", "c", "d"} <= {k for k in "acd" if k in cache}
    cache.put("huge", np.zeros(4000, np.uint8))
    assert "huge" not in cache and len(cache) == 3
    st = cache.stats()
    assert st.bytes == 3000 and st.evictions == 1 and st.hits == 1
    assert cache.get("zzz") is None and cache.stats().misses == 1
    assert nbytes({"t": torch.zeros(10, dtype=torch.float32), "l": [np.zeros(5)]}) == 40 + 40


def test_validate_grid():
    ok = BEVGrid((-20.0, 20.0, 0.5), (-10.0, 10.0, 0.5))
    assert validate_grid("map", ok, DET_GRID, TASKS) is ok
    assert validate_grid("3dod", DET_GRID, DET_GRID, TASKS) is DET_GRID
    cases = [
        ("lidar", ok, "unknown task"),
        ("map", BEVGrid((20.0, -20.0, 0.5), ok.ybound), "inverted"),
        ("map", BEVGrid((1.0, 1.0, 0.5), ok.ybound), "inverted"),
        ("map", BEVGrid(ok.xbound, (-10.0, 10.0, -0.5)), "positive"),
        ("map", BEVGrid((-60.0, 20.0, 0.5), ok.ybound), "trained BEV"),
        ("map", BEVGrid((-1.0, 1.0, 0.5), ok.ybound), "at least"),
        ("map", BEVGrid((-50.0, 50.0, 0.2), (-50.0, 50.0, 0.2)), str(MAX_CELLS)),
    ]
    for task, grid, msg in cases:
        with pytest.raises(GridError, match=msg):
            validate_grid(task, grid, DET_GRID, TASKS)


def test_dataset_view_frames_and_lookups():
    view = DatasetView(FakeDataset())
    assert [s.name for s in view.scenes()] == ["scene-0000", "scene-0001"]
    assert view.frame_tokens("sample-0-0", 3) == ["sample-0-0"] * 3
    assert view.frame_tokens("sample-1-3", 3) == ["sample-1-1", "sample-1-2", "sample-1-3"]
    assert view.locate("sample-1-2")[1] == 2 and view.scene("scene-tok-1").name == "scene-0001"
    with pytest.raises(UnknownToken, match="unknown sample"):
        view.locate("nope")
    with pytest.raises(UnknownToken, match="unknown scene"):
        view.scene("nope")


def test_past_frame_outside_the_scene_is_the_present():
    view = DatasetView(FakeDataset())
    # index 1: frame t-2 does not exist -> the present sample stands in (the dataset repeats its cameras)
    assert view.frame_tokens("sample-0-1", 3) == ["sample-0-1", "sample-0-0", "sample-0-1"]


def test_recording_store(tmp_path):
    store = RecordingStore(tmp_path / "rec")
    p = store.new_path("scene 0001/../x", 0, 4)
    assert p.parent == store.folder and "/" not in p.name and p.suffix == ".rrd"
    assert p.name.startswith("scene-0001-..-x_0-4_")
    p.write_bytes(b"x")
    assert store.resolve(p.name) == p
    for bad in ("../rec/" + p.name, p.name + ".tmp", "", ".x.rrd", "a/b.rrd", "missing.rrd"):
        with pytest.raises(RecordingNotFound):
            store.resolve(bad)
    assert store.list() == [p]


@pytest.fixture(scope="module")
def model():
    torch.set_num_threads(2)
    return primed_model()


@pytest.mark.parametrize("align, temporal", [(True, True), (False, False)])
def test_streaming_session_equals_the_full_forward(model, align, temporal):
    """Per-frame BEV stacked from cached frames == the model's own 18-image forward (bit for bit)."""
    ds = FakeDataset()
    session = ModelSession(model, DatasetView(ds))
    with torch.inference_mode():
        session.stage_outputs("sample-0-1", FrameRequest(align=align, temporal=temporal), {})  # warm the cache
        out = session.stage_outputs("sample-0-2", FrameRequest(align=align, temporal=temporal), {})
        full = model(collate([ds.load_sample("sample-0-2")]), align=align, temporal=temporal)
    assert session.counters.images_encoded == 6 * 3  # frames 0, 1 for sample 1 (0 twice = once), then frame 2
    assert torch.equal(out.bev_frames, full.bev_frames)
    assert torch.equal(out.present_bev, full.present_bev)
    assert torch.equal(out.outputs["map"], full.outputs["map"])
    for a, b in zip(out.outputs["3dod"], full.outputs["3dod"]):
        assert all(torch.equal(a[k], b[k]) for k in a)
    assert torch.equal(out.outputs["motion"]["instance_flow"], full.outputs["motion"]["instance_flow"])
    assert torch.equal(out.depth[0, 0], full.depth[0, -1])


def test_grid_redecode_equals_a_forward_on_that_grid(model):
    ds = FakeDataset()
    session = ModelSession(model, DatasetView(ds))
    grid = BEVGrid((-20.0, 20.0, 0.4), (-12.0, 12.0, 0.4))
    with torch.inference_mode():
        session.stage_outputs("sample-0-2", FrameRequest(), {})
        runs = dict(session.counters.decoder_runs)
        out = session.stage_outputs("sample-0-2", FrameRequest.with_grids({"map": grid}), {})
        full = model(collate([ds.load_sample("sample-0-2")]), grids={"map": grid})
    assert session.counters.decoder_runs == {**runs, "map": runs["map"] + 1}
    assert out.outputs["map"].shape[-2:] == (60, 100)
    assert torch.equal(out.outputs["map"], full.outputs["map"])


def test_a_small_cache_recomputes_but_gives_the_same_frame(model):
    ds = FakeDataset()
    big = ModelSession(model, DatasetView(ds))
    small = ModelSession(model, DatasetView(ds), cache_bytes=4 << 20)  # a few stage entries only
    a = big.predict("sample-0-1").frame
    for t in ("sample-0-0", "sample-0-1"):
        b = small.predict(t).frame
    assert small.cache.stats().evictions > 0 and small.cache.stats().bytes <= 4 << 20
    assert np.array_equal(a.pred_boxes.centers, b.pred_boxes.centers)
    assert a.map_iou == b.map_iou


def test_is_loopback():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.4") and not is_loopback("example.org")


def _serve_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_serve_refuses_a_remote_host_without_allow_remote(capsys):
    assert serve_main(_serve_args("--host", "0.0.0.0")) == 2
    assert "--allow-remote" in capsys.readouterr().err


def test_serve_allow_remote_warns_and_a_missing_dataroot_is_an_error(tmp_path, capsys):
    rc = serve_main(_serve_args("--host", "0.0.0.0", "--allow-remote", "--dataroot", str(tmp_path / "none")))
    err = capsys.readouterr().err
    assert rc == 2 and "WARNING" in err and "cannot open the dataset" in err


def test_serve_defaults():
    args = _serve_args()
    # no explicit port: the default one, or a free one printed when it is busy (app.cli.DEFAULT_PORTS)
    from app.cli import DEFAULT_PORTS

    assert args.host == "127.0.0.1" and (args.port, args.viser_port, args.rerun_port) == (None, None, None)
    assert (DEFAULT_PORTS["--port"], DEFAULT_PORTS["--viser-port"], DEFAULT_PORTS["--rerun-port"]) == (8000, 8080, 9090)
    assert str(args.dataroot) == "sample_data" and args.config == "nano" and not args.allow_remote
