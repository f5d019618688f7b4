"""The studio's JSON API on a real uvicorn server on loopback (fake dataset, primed random-weight nano model).

Asserts on the reported work counters, never on wall-clock time.
"""
from __future__ import annotations

import threading
import time

import cv2
import httpx
import numpy as np
import pytest
import torch

from app.server import ServerOptions, StudioServers, build_studio
from test_app_fixtures import FakeDataset, primed_model

MAP_20 = {"x": {"min": -20.0, "max": 20.0, "step": 0.4}, "y": {"min": -10.0, "max": 10.0, "step": 0.4}}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("studio")
    dataset = FakeDataset(root=root / "data")
    opts = ServerOptions(port=0, viser_port=None, rerun_port=None, recordings=root / "recordings")
    studio, _ = build_studio(primed_model(), dataset, opts, random_weights=True, dataset_label="fake")
    srv = StudioServers(studio, None, port=0).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=300) as c:
        yield c


def test_binds_loopback(server):
    assert server.url.startswith("http://127.0.0.1:")


def test_health_scenes_samples(client):
    h = client.get("/api/health").json()
    assert h["status"] == "ok" and h["model"] == "nano" and h["random_weights"] is True
    assert h["tasks"] == ["map", "3dod", "motion"]
    scenes = client.get("/api/scenes").json()
    assert [s["name"] for s in scenes] == ["scene-0000", "scene-0001"]
    assert all(s["sample_count"] == 4 for s in scenes)
    samples = client.get(f"/api/scenes/{scenes[0]['token']}/samples").json()
    assert [s["index"] for s in samples] == [0, 1, 2, 3]
    assert samples[2]["token"] == "sample-0-2"
    by_name = client.get("/api/scenes/scene-0001/samples").json()
    assert by_name[0]["token"] == "sample-1-0"


def test_unknown_tokens_are_404(client):
    r = client.get("/api/scenes/no-such-scene/samples")
    assert r.status_code == 404 and "no-such-scene" in r.json()["detail"]
    r = client.post("/api/samples/no-such-sample/predict", json={})
    assert r.status_code == 404 and "unknown sample" in r.json()["detail"]
    assert client.get("/api/samples/no-such-sample/depth", params={"u": 1, "v": 1}).status_code == 404
    assert client.get("/api/samples/no-such-sample/bev/map_pred.png").status_code == 404


def test_predict_content_and_streaming_counters(client, server):
    first = client.post("/api/samples/sample-0-2/predict", json={"score_threshold": 0.3})
    assert first.status_code == 200
    j = first.json()
    # sample 2 of the scene: frames 0, 1, 2 are all new -> 3 x 6 images through the image encoder
    assert j["work"]["images_encoded"] == 18 and j["work"]["bev_frames_computed"] == 3
    assert j["work"]["decoder_runs"] == {"map": 1, "3dod": 1, "motion": 1}
    assert j["random_weights"] is True and j["index_in_scene"] == 2 and j["scene_name"] == "scene-0000"
    box = j["boxes"][0]
    assert set(box) >= {"center", "size", "yaw", "velocity", "class", "score", "label"}
    assert len(box["center"]) == 3 and len(box["size"]) == 3 and len(box["velocity"]) == 2
    assert all(b["score"] >= 0.3 for b in j["boxes"]) and box["class"] == "car"
    assert j["gt_box_count"] == 2
    assert set(j["map_iou"]) == {"background", "divider", "ped_crossing", "boundary", "mean"}
    assert j["motion_instances"] and all(len(m["trajectory"]) == len(m["steps"]) for m in j["motion_instances"])
    assert j["motion_instances"][0]["steps"][0] == 0
    assert {"image_encoder", "view_transformer", "temporal", "postprocess", "total"} <= set(j["timings"])
    assert j["grids"]["map"]["x"] == {"min": -30.0, "max": 30.0, "step": 0.3}

    memo_hits = server.studio.memo.hits
    again = client.post("/api/samples/sample-0-2/predict", json={}).json()
    assert again["work"]["images_encoded"] == 0
    assert again["work"]["decoder_runs"] == {"map": 0, "3dod": 0, "motion": 0}
    assert again["work"]["temporal_runs"] == 0
    # answered from the stage cache, or (same request) from the studio's memo of finished answers
    assert again["cache"]["hits"] > j["cache"]["hits"] or server.studio.memo.hits == memo_hits + 1

    nxt = client.post("/api/samples/sample-0-3/predict", json={}).json()
    # the next keyframe re-uses the cached per-frame BEV of samples 1 and 2: only its own 6 images are encoded
    assert nxt["work"]["images_encoded"] == 6 and nxt["work"]["bev_frames_computed"] == 1


def test_grid_change_reruns_only_that_decoder(client):
    client.post("/api/samples/sample-0-3/predict", json={})
    r = client.post("/api/samples/sample-0-3/predict", json={"grids": {"map": MAP_20}})
    j = r.json()
    assert r.status_code == 200
    assert j["work"]["decoder_runs"] == {"map": 1, "3dod": 0, "motion": 0}
    assert j["work"]["images_encoded"] == 0 and j["work"]["temporal_runs"] == 0
    assert j["work"]["shared_encoder_runs"] == 0
    assert j["grids"]["map"]["x"] == MAP_20["x"]
    # the server-wide setting: PUT then predict
    put = client.put("/api/grids", json={"grids": {"motion": {"x": {"min": -30, "max": 30, "step": 0.5},
                                                              "y": {"min": -30, "max": 30, "step": 0.5}}}})
    assert put.status_code == 200 and put.json()["tasks"]["motion"]["shape"] == [120, 120]
    j = client.post("/api/samples/sample-0-3/predict", json={}).json()
    assert j["work"]["decoder_runs"] == {"map": 0, "3dod": 0, "motion": 1}
    reset = client.put("/api/grids", json={"reset": True}).json()
    assert reset["tasks"]["motion"]["grid"] == reset["tasks"]["motion"]["trained"]


@pytest.mark.parametrize("grid, message", [
    ({"x": {"min": 20, "max": -20, "step": 0.4}, "y": MAP_20["y"]}, "empty or inverted"),
    ({"x": {"min": 5, "max": 5, "step": 0.4}, "y": MAP_20["y"]}, "empty or inverted"),
    ({"x": {"min": -20, "max": 20, "step": 0}, "y": MAP_20["y"]}, "must be positive"),
    ({"x": {"min": -80, "max": 20, "step": 0.4}, "y": MAP_20["y"]}, "leaves the trained BEV"),
    ({"x": {"min": -50, "max": 50, "step": 0.05}, "y": {"min": -50, "max": 50, "step": 0.05}}, "MiB"),
    ({"x": {"min": -1, "max": 1, "step": 0.5}, "y": MAP_20["y"]}, "at least"),
])
def test_invalid_grids_are_refused(client, grid, message):
    before = client.get("/api/grids").json()
    r = client.put("/api/grids", json={"grids": {"map": grid}})
    assert r.status_code == 422
    assert message in str(r.json()["detail"])
    r = client.post("/api/samples/sample-0-3/predict", json={"grids": {"map": grid}})
    assert r.status_code == 422 and message in str(r.json()["detail"])
    assert client.get("/api/grids").json() == before


def test_grid_bad_shapes(client):
    assert client.put("/api/grids", json={"grids": {"lidar": MAP_20}}).status_code == 422
    r = client.put("/api/grids", json={"grids": {"map": {"x": MAP_20["x"]}}})
    assert r.status_code == 422
    assert client.put("/api/grids", content=b"{not json", headers={"content-type": "application/json"}
                      ).status_code == 422


def test_depth_probe(client):
    r = client.get("/api/samples/sample-0-2/depth", params={"camera": "CAM_FRONT", "u": 176, "v": 100})
    assert r.status_code == 200
    j = r.json()
    p = np.array(j["probabilities"])
    assert len(j["bins"]) == 59 and p.shape == (59,) and abs(p.sum() - 1) < 1e-4
    assert j["bins"][0] == 1.0 and j["bins"][-1] == 59.0
    assert abs(j["expected_depth"] - float(np.dot(p, j["bins"]))) < 1e-3
    assert 0 < j["entropy"] <= np.log(59) + 1e-6
    assert j["feature_cell"] == [6, 11]  # rows 0..7 over v 0..127, cols 0..21 over u 0..351
    assert j["gt_depth"] is not None and j["gt_depth"] > 0  # the fake dataset ships depth PNGs
    ray = np.array(j["ray"])
    assert ray.shape == (59, 3)
    # CAM_FRONT looks along +x: the ray goes forward, its points 1 m apart in depth
    assert ray[-1, 0] > ray[0, 0] + 50


@pytest.mark.parametrize("params, message", [
    ({"camera": "CAM_FRONT", "u": 352, "v": 10}, "outside"),
    ({"camera": "CAM_FRONT", "u": -1, "v": 10}, "outside"),
    ({"camera": "CAM_FRONT", "u": 10, "v": 500}, "outside"),
    ({"camera": "CAM_TOP", "u": 10, "v": 10}, "unknown camera"),
])
def test_depth_probe_bad_inputs(client, params, message):
    r = client.get("/api/samples/sample-0-2/depth", params=params)
    assert r.status_code == 422 and message in r.json()["detail"]


def test_depth_probe_missing_pixel(client):
    assert client.get("/api/samples/sample-0-2/depth", params={"camera": "CAM_FRONT"}).status_code == 422
    assert client.get("/api/samples/sample-0-2/depth", params={"u": "abc", "v": 3}).status_code == 422


@pytest.mark.parametrize("layer", ["det_heatmap", "map_pred", "map_gt", "map_diff", "motion_segmentation",
                                   "motion_instances", "motion_centerness", "motion_flow", "bev_feature_norm"])
def test_bev_layer_pngs(client, layer):
    r = client.get(f"/api/samples/sample-0-2/bev/{layer}.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    expected = {"det_heatmap": (64, 64), "bev_feature_norm": (64, 64)}.get(  # nano: 1.6 m BEV, 2.0 m motion
        layer, (200, 100) if layer.startswith("map") else (50, 50))
    assert img.shape[:2] == expected  # forward up: rows along x, cols along y
    if layer in ("map_gt", "bev_feature_norm", "motion_instances", "det_heatmap"):
        assert img.std() > 0


def test_bev_layer_bad_inputs(client):
    r = client.get("/api/samples/sample-0-2/bev/lidar.png")
    assert r.status_code == 404 and "unknown layer" in r.json()["detail"]
    assert client.get("/api/samples/sample-0-2/bev/motion_instances.png", params={"t": 4}).status_code == 200
    r = client.get("/api/samples/sample-0-2/bev/motion_instances.png", params={"t": 5})
    assert r.status_code == 422 and "out of range" in r.json()["detail"]
    assert client.get("/api/samples/sample-0-2/bev/map_pred.png", params={"t": -1}).status_code == 422


def test_map_gt_png_shows_the_labels(client):
    """The fake GT has a divider along y = 0 (rows 47..52 of the map grid) and a boundary at x = -24 m."""
    png = client.get("/api/samples/sample-0-2/bev/map_gt.png").content
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]  # RGB, [x desc, y desc]
    col_y0 = 100 - 50  # y = 0 m -> column 50 of 100 (forward-up picture)
    assert tuple(img[10, col_y0 - 1]) == (230, 30, 30)  # divider red near y = 0
    row_x = 199 - 22  # x = -30 + 22.5 * 0.3 -> boundary columns 20..25 of the grid -> rows from the bottom
    assert tuple(img[row_x, 5]) == (30, 60, 230)


def test_recordings(client, server):
    r = client.post("/api/recordings", json={"scene": "scene-0000", "start": 1, "stop": 3})
    assert r.status_code == 201
    j = r.json()
    assert j["frames"] == 2 and j["url"] == f"/api/recordings/{j['name']}"
    got = client.get(j["url"])
    assert got.status_code == 200 and len(got.content) == j["bytes"] > 0
    folder = server.studio.recordings.folder
    assert not list(folder.glob("*.tmp")), "no temp file is left behind"
    assert j["name"] in client.get("/api/recordings").json()


@pytest.mark.parametrize("body, status", [
    ({"scene": "nope"}, 404), ({"scene": "scene-0000", "start": 3, "stop": 2}, 422),
    ({"scene": "scene-0000", "start": 0, "stop": 9}, 422), ({"scene": "scene-0000", "start": -1}, 422),
    ({"scene": "scene-0000", "frames": 3}, 422),
])
def test_recording_bad_requests(client, body, status):
    assert client.post("/api/recordings", json=body).status_code == status


def test_recordings_never_serve_outside_their_folder(client, server, tmp_path):
    secret = server.studio.recordings.folder.parent / "secret.rrd"
    secret.write_bytes(b"TOP-SECRET-CONTENT")
    (server.studio.recordings.folder / "link.rrd").symlink_to(secret)
    for name in ("..%2Fsecret.rrd", "%2E%2E%2Fsecret.rrd", "link.rrd", "nope.rrd", "secret.rrd", ".hidden.rrd"):
        r = client.get(f"/api/recordings/{name}")
        assert r.status_code == 404, name
        assert b"TOP-SECRET" not in r.content
    assert client.get("/api/recordings/../../etc/passwd").status_code == 404


def test_landing_page(client):
    html = client.get("/").text
    assert "BEVerse Studio" in html and "scene-0000" in html and "scene-0001" in html
    assert "RANDOM WEIGHTS" in html
    assert 'href="/docs"' in html
    assert client.get("/docs").status_code == 200
    spec = client.get("/openapi.json").json()
    assert "/api/samples/{token}/predict" in spec["paths"] and "/api/grids" in spec["paths"]


def test_event_loop_stays_free_while_the_model_runs(client, server):
    """A predict of an uncached sample runs on the worker thread; /api/health answers meanwhile."""
    done = threading.Event()

    def slow():
        client.post("/api/samples/sample-1-2/predict", json={})
        done.set()

    calls = server.studio.worker.calls
    t = threading.Thread(target=slow)
    t.start()
    t0 = time.monotonic()
    while server.studio.worker.calls == calls and time.monotonic() - t0 < 30:
        time.sleep(0.01)
    # no extra wait: on a fast CPU (bf16 on AMX) the whole predict can take ~0.1 s
    with httpx.Client(base_url=server.url, timeout=30) as other:
        assert other.get("/api/health").status_code == 200
        answered_while_busy = not done.is_set()
    t.join()
    assert answered_while_busy


def test_server_survives_bad_requests(client):
    for _ in range(3):
        client.post("/api/samples/sample-0-0/predict", content=b"\x00\xff", headers={"content-type":
                                                                                    "application/json"})
        client.get("/api/samples/%00/depth", params={"u": "nan", "v": "inf"})
        client.post("/api/samples/sample-0-0/predict", json={"score_threshold": 7})
    assert client.get("/api/health").json()["status"] == "ok"
    r = client.get("/api/samples/sample-0-2/depth", params={"camera": "CAM_FRONT", "u": "nan", "v": 3})
    assert r.status_code == 422
