"""Per-client state end to end and "only what changed": API clients with their own grids and their own rerun
recording per scene (read back with rerun's reader), ``PUT /api/grids`` as the studio default, the publisher
logging only changed pieces, the pipeline recomputing one task's layer on a grid change, the scene drawer sending
only the node groups whose pieces changed."""
from __future__ import annotations

import dataclasses

import httpx
import numpy as np
import pytest
import torch
from rerun.chunk import RrdReader

from app.server import ServerOptions, StudioServers, build_studio
from beverse.config import BEVGrid
from test_app_fixtures import FakeDataset, primed_model
from viewers.backend import FrameRequest
from viewers.dataset_view import DatasetView
from viewers.pipeline import Cancelled, FramePipeline
from viewers.rerun_stream import RerunPublisher, memory_recordings
from viewers.viser_scene import SceneDrawer, ViewState

MAP_40 = {"x": {"min": -20.0, "max": 20.0, "step": 0.4}, "y": {"min": -10.0, "max": 10.0, "step": 0.4}}
MAP_24 = {"x": {"min": -12.0, "max": 12.0, "step": 0.4}, "y": {"min": -10.0, "max": 10.0, "step": 0.4}}


@pytest.fixture(scope="module")
def model():
    torch.set_num_threads(2)
    return primed_model()


@pytest.fixture(scope="module")
def served(tmp_path_factory, model):
    root = tmp_path_factory.mktemp("clients")
    opts = ServerOptions(port=0, viser_port=None, rerun_port=None, recordings=root / "recordings")
    studio, _ = build_studio(model, FakeDataset(root=root / "data"), opts, random_weights=True, dataset_label="fake")
    store: dict = {}
    studio.publisher = RerunPublisher(memory_recordings(store))
    srv = StudioServers(studio, None, port=0).start()
    with httpx.Client(base_url=srv.url, timeout=300) as client:
        yield srv, client, store, root
    srv.stop()


def _map_x(j: dict) -> dict:
    return j["grids"]["map"]["x"]


def test_api_clients_have_their_own_grids(served):
    srv, client, _, _ = served
    trained_x = {"min": -30.0, "max": 30.0, "step": 0.3}
    r = client.put("/api/grids", params={"client": "alice"}, json={"grids": {"map": MAP_40}})
    assert r.status_code == 200 and r.json()["tasks"]["map"]["grid"]["x"] == MAP_40["x"]
    alice = client.post("/api/samples/sample-0-1/predict", params={"client": "alice"}, json={}).json()
    bob = client.post("/api/samples/sample-0-1/predict", params={"client": "bob"}, json={}).json()
    default = client.post("/api/samples/sample-0-1/predict", json={}).json()
    assert _map_x(alice) == MAP_40["x"] and _map_x(bob) == trained_x and _map_x(default) == trained_x
    assert client.get("/api/grids", params={"client": "alice"}).json()["tasks"]["map"]["grid"]["x"] == MAP_40["x"]
    assert client.get("/api/grids").json()["tasks"]["map"]["grid"]["x"] == trained_x
    # the studio default: clients without grids of their own follow it, alice keeps hers
    assert client.put("/api/grids", json={"grids": {"map": MAP_24}}).status_code == 200
    bob = client.post("/api/samples/sample-0-1/predict", params={"client": "bob"}, json={}).json()
    alice = client.post("/api/samples/sample-0-1/predict", params={"client": "alice"}, json={}).json()
    assert _map_x(bob) == MAP_24["x"] and _map_x(alice) == MAP_40["x"]
    assert srv.studio.default_grids()["map"].xbound == (-12.0, 12.0, 0.4), "what a new viser tab starts from"
    # a body override applies to that request only
    once = client.post("/api/samples/sample-0-1/predict", params={"client": "alice"},
                       json={"grids": {"map": MAP_24}}).json()
    assert _map_x(once) == MAP_24["x"]
    assert client.get("/api/grids", params={"client": "alice"}).json()["tasks"]["map"]["grid"]["x"] == MAP_40["x"]
    # reset: alice back to the default, the default back to the trained grid
    r = client.put("/api/grids", params={"client": "alice"}, json={"reset": True}).json()
    assert r["tasks"]["map"]["grid"]["x"] == MAP_24["x"]
    r = client.put("/api/grids", json={"reset": True}).json()
    assert r["tasks"]["map"]["grid"]["x"] == trained_x


def test_bad_client_names_and_grids_are_refused(served):
    _, client, _, _ = served
    for name in ("", "a/b", "x" * 65, "évé"):
        r = client.post("/api/samples/sample-0-1/predict", params={"client": name}, json={})
        assert r.status_code == 422, name
    bad = {"x": {"min": -80, "max": 20, "step": 0.4}, "y": MAP_40["y"]}
    r = client.put("/api/grids", params={"client": "carol"}, json={"grids": {"map": bad}})
    assert r.status_code == 422 and "leaves the trained BEV" in r.json()["detail"]
    assert client.get("/api/grids", params={"client": "carol"}).json()["tasks"]["map"]["grid"]["x"]["min"] == -30.0


def test_each_client_has_its_own_recording_per_scene(served, tmp_path):
    srv, client, store, _ = served
    for who, grid in (("dora", MAP_40), ("erin", None)):
        body = {"grids": {"map": grid}} if grid else {}
        assert client.post("/api/samples/sample-1-2/predict", params={"client": who}, json=body).status_code == 200
    assert client.post("/api/samples/sample-0-2/predict", params={"client": "dora"}, json={}).status_code == 200
    assert srv.studio.publisher.wait_idle(60)
    recs = srv.studio.publisher.recordings()
    assert {("dora", "scene-0001"), ("erin", "scene-0001"), ("dora", "scene-0000")} <= set(recs)
    shapes = {}
    for who in ("dora", "erin"):
        path = tmp_path / f"{who}.rrd"
        path.write_bytes(store[(who, "scene-0001")].drain_as_bytes())
        reader = RrdReader(str(path))
        assert [r.recording_id for r in reader.recordings()] == [f"{who}/scene-0001"]
        rows = {}
        for ch in reader.store().stream():
            rows.setdefault(ch.entity_path, []).append(ch.to_record_batch())
        img = [rb for rb in rows["/bev/map/map_pred"] if "Image:format" in rb.schema.names]
        fmt = [v for rb in img for v in rb.column("Image:format").to_pylist() if v is not None][-1][0]
        shapes[who] = (fmt["height"], fmt["width"])  # forward up: rows along x
        samples = [v for rb in rows["/bev/map/map_pred"] for v in rb.column("sample").to_pylist()]
        assert set(samples) == {2}, "the sample timeline holds the keyframe index"
        names = [v for rb in rows["/__properties"] if "RecordingInfo:name" in rb.schema.names
                 for v in rb.column("RecordingInfo:name").to_pylist() if v is not None]
        assert names == [[f"{who} · scene-0001"]]
    assert shapes == {"dora": (100, 50), "erin": (200, 100)}, "each recording shows its own client's grid"


def test_publisher_logs_only_what_changed(model):
    session_pipe = FramePipeline(model, DatasetView(FakeDataset()))
    pub = RerunPublisher(memory_recordings())
    try:
        frame = session_pipe.frame("sample-0-1")
        pub.publish("t", frame, 0.3)
        assert pub.wait_idle(60)
        s = dataclasses.replace(pub.stats)
        assert (s.parts, s.layers, s.boxes) == (1, 3, 1)
        grid = BEVGrid((-20.0, 20.0, 0.4), (-10.0, 10.0, 0.4))
        moved = session_pipe.frame("sample-0-1", FrameRequest.with_grids({"map": grid}))
        assert moved.part is frame.part and moved.layers["3dod"] is frame.layers["3dod"]
        pub.publish("t", moved, 0.3)
        pub.publish("t", moved, 0.5)  # coalesced with the previous one or logged after it: boxes once more
        assert pub.wait_idle(60)
        assert pub.stats.parts == 1 and pub.stats.layers == 4, "only the map layer again"
        assert pub.stats.boxes in (2, 3) and pub.stats.boxes - s.boxes <= 2
        pub.publish("t", moved, 0.5)
        assert pub.wait_idle(60)
        before = dataclasses.replace(pub.stats)
        assert (before.parts, before.layers) == (1, 4)
        pub.forget("t")
        assert pub.wait_idle(60) and pub.recordings() == []
        assert pub.errors == []
    finally:
        pub.close()


def _content(memory) -> dict[str, list]:
    """Entity -> its logged columns (timelines and components, not the log time) of a memory recording."""
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "r.rrd"
        path.write_bytes(memory.drain_as_bytes())
        out: dict[str, list] = {}
        for ch in RrdReader(str(path)).store().stream():
            rb = ch.to_record_batch()
            cols = {n: rb.column(n).to_pylist() for n in rb.schema.names if n not in ("log_time", "rerun.controls.RowId")}
            out.setdefault(ch.entity_path, []).append(cols)
    return {k: sorted(v, key=repr) for k, v in out.items() if k != "/__properties"}  # its start time differs


def test_prepared_pieces_log_exactly_what_logging_them_directly_logs(model):
    pipe = FramePipeline(model, DatasetView(FakeDataset()))
    frame = pipe.frame("sample-0-1")
    store_a, store_b = {}, {}
    ahead, direct = RerunPublisher(memory_recordings(store_a)), RerunPublisher(memory_recordings(store_b))
    try:
        ahead.prepare(frame)
        assert ahead.wait_prepared(120)
        assert ahead.stats.prepared == 1 + len(frame.layers) and ahead.recordings() == [], "nothing logged yet"
        for pub in (ahead, direct):
            pub.publish("t", frame, 0.3)
            assert pub.wait_idle(120) and pub.errors == []
        assert ahead.stats.prepared_hits == 1 + len(frame.layers) and direct.stats.prepared_hits == 0
        a, b = _content(store_a[("t", frame.scene_name)]), _content(store_b[("t", frame.scene_name)])
        assert a.keys() == b.keys() and len(a) > 20
        assert a == b
    finally:
        ahead.close()
        direct.close()
        pipe.close()


def test_pipeline_recomputes_only_the_task_that_changed(model):
    ds = FakeDataset()
    pipe = FramePipeline(model, DatasetView(ds))
    a = pipe.frame("sample-0-2")
    built = dict(pipe.counters.layers_built)
    encoded, parts = pipe.stream.counters.images_encoded, pipe.counters.camera_parts_built
    grid = BEVGrid((-20.0, 20.0, 0.4), (-10.0, 10.0, 0.4))
    b = pipe.frame("sample-0-2", FrameRequest.with_grids({"map": grid}))
    assert pipe.counters.layers_built == {**built, "map": built["map"] + 1}
    assert pipe.stream.counters.images_encoded == encoded and pipe.counters.camera_parts_built == parts
    assert b.part is a.part and b.layers["motion"] is a.layers["motion"] and b.layers["map"] is not a.layers["map"]
    assert b.bev[next(k for k in b.bev if k.value == "map_pred")].images.shape[1:3] == (50, 100)
    # switches: a new present BEV, every task again, the same camera part
    c = pipe.frame("sample-0-2", FrameRequest(temporal=False))
    assert c.part is a.part and pipe.stream.counters.temporal_runs == 2
    assert all(c.layers[t] is not a.layers[t] for t in c.layers)
    # the probe reads the camera part: no model work
    before = pipe.stream.counters.snapshot()
    p = pipe.probe("sample-0-2", "CAM_BACK", 10.0, 100.0)
    assert pipe.stream.counters.snapshot() == before
    assert p.camera == "CAM_BACK" and p.probabilities.shape == (59,) and abs(float(p.probabilities.sum()) - 1) < 1e-4
    assert np.allclose(p.probabilities, a.part.depth[4][:, p.cell[0], p.cell[1]])


def test_pipeline_stops_at_a_stage_boundary(model):
    pipe = FramePipeline(model, DatasetView(FakeDataset()))
    calls = []

    def cancelled() -> bool:
        calls.append(1)
        return len(calls) > 2  # let the sample and the image encoder start, stop at the next boundary

    pipe.cancelled = cancelled
    with pytest.raises(Cancelled, match="cancelled before"):
        pipe.frame("sample-0-3")
    pipe.cancelled = lambda: False
    assert pipe.frame("sample-0-3").part is not None  # what was computed stays cached; the rest runs now


class FakeHandle:
    def __init__(self, log: list, name: str, **props) -> None:
        object.__setattr__(self, "_log", log)
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "props", dict(props))

    def __setattr__(self, key, value) -> None:
        old = self.props.get(key)
        same = old is value or (isinstance(value, np.ndarray) and isinstance(old, np.ndarray)
                                and old.shape == value.shape and np.array_equal(old, value)) or \
            (not isinstance(value, np.ndarray) and old == value)
        if not same:
            self._log.append((self.name, key))
        self.props[key] = value

    def __getattr__(self, key):
        return self.props[key]


class FakeScene:
    """Records node creations and property assignments like a viser scene API would send them."""

    def __init__(self) -> None:
        self.log: list = []

    def set_up_direction(self, _):
        pass

    def __getattr__(self, method):
        if not method.startswith("add_"):
            raise AttributeError(method)

        def add(name, *args, **kwargs):
            self.log.append((name, "create"))
            return FakeHandle(self.log, name, **kwargs)
        return add


def test_drawer_sends_only_the_changed_groups(model):
    pipe = FramePipeline(model, DatasetView(FakeDataset()))
    scene = FakeScene()
    drawer = SceneDrawer(scene)
    view = ViewState()
    frame = pipe.frame("sample-0-1")
    drawer.draw(frame, view)
    assert ("/cameras/CAM_FRONT", "create") in scene.log and ("/bev/map_pred", "create") in scene.log
    assert ("/bev/det_heatmap", "create") not in scene.log, "hidden layers are created when first shown"
    scene.log.clear()
    assert drawer.draw(frame, view) == [] and scene.log == [], "the same frame again: nothing is sent"
    moved = pipe.frame("sample-0-1", FrameRequest.with_grids({"map": BEVGrid((-20.0, 20.0, 0.4),
                                                                            (-10.0, 10.0, 0.4))}))
    assert drawer.draw(moved, view) == ["/bev/map_pred"]
    assert {n for n, _ in scene.log} == {"/bev/map_pred"}
    assert ("/bev/map_pred", "render_width") in scene.log
    scene.log.clear()
    toggled = dataclasses.replace(view, show_points=False)
    assert drawer.draw(moved, toggled) == [] and scene.log == [("/lss/points", "visible")]
    scene.log.clear()
    higher = dataclasses.replace(view, score_threshold=0.9)
    assert drawer.draw(moved, higher) == ["pred"]  # the points shown again (up to date: not re-sent), the boxes
    assert {n for n, _ in scene.log} <= {"/lss/points", "/boxes/pred", "/boxes/pred_velocity"} | \
        {f"/boxes/pred/labels/{i}" for i in range(60)}
