"""The viser viewer against raw websocket clients (standing in for browser tabs): GUI controls and scene nodes
arrive, moving the timestep / grid / probe sliders changes what the server sends and nothing else (nodes are
created once, then updated through their handles), clients do not share state."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from app.server import ServerOptions, build_studio
from test_app_fixtures import FakeDataset, ViserWsClient, free_port, primed_model


@pytest.fixture(scope="module")
def studio_viser(tmp_path_factory):
    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("viser")
    # prefetch off: these tests count the model work each control causes (tests/test_prefetch.py covers prefetch)
    opts = ServerOptions(port=0, viser_port=free_port(), rerun_port=None, recordings=root / "rec", prefetch=False)
    studio, vis = build_studio(primed_model(), FakeDataset(root=root / "data"), opts, random_weights=True,
                               dataset_label="fake")
    yield studio, vis
    vis.stop()
    studio.close()


@pytest.fixture(scope="module")
def tab(studio_viser):
    _, vis = studio_viser
    client = ViserWsClient(vis.port)
    client.wait_for(lambda m: m.get("name") == "/lss/points", timeout=300)
    view = _view(vis, 0)
    assert view.wait_idle(300)
    client.settle()
    yield client, view
    client.close()


def _view(vis, index):
    import time

    t0 = time.monotonic()
    while len(vis.clients) <= index and time.monotonic() - t0 < 30:
        time.sleep(0.05)
    return sorted(vis.clients.items())[index][1]


def _change(client, view, label, value, timeout=300):
    """Move a GUI control like a browser would and wait until the view has redrawn."""
    n = view.refreshes
    client.set_value(label, value)
    assert view.wait_refresh(n, timeout), f"no refresh after {label} = {value}"
    client.settle()


def _created(m):
    """A node-creation message (not a property update such as SetSceneNodeVisibilityMessage)."""
    t = m.get("type", "")
    return bool(m.get("name")) and "props" in m and not t.startswith(("Set", "Remove"))


def _last(client, name, start=0):
    msgs = [m for m in client.messages[start:] if _created(m) and m.get("name") == name]
    return msgs[-1] if msgs else None


def _props(client, name):
    """The node's current props as the browser has them: its creation message with every later
    ``SceneNodeUpdateMessage`` applied."""
    props = None
    for m in list(client.messages):
        if m.get("name") != name:
            continue
        if _created(m):
            props = dict(m["props"])
        elif m.get("type") == "SceneNodeUpdateMessage" and props is not None:
            props.update(m["updates"])
    return props


def _content_sent(client, start):
    """Names of the nodes whose content (creation or property update, not visibility) was sent since ``start``."""
    return {m["name"] for m in client.messages[start:]
            if m.get("name") and (_created(m) or m.get("type") == "SceneNodeUpdateMessage")}


def _changes(client, name, start):
    """Messages since ``start`` that set ``name``'s content."""
    return [m for m in client.messages[start:] if m.get("name") == name
            and (_created(m) or m.get("type") == "SceneNodeUpdateMessage")]


def test_viser_binds_loopback(studio_viser):
    _, vis = studio_viser
    assert vis.server.get_host() == "127.0.0.1"


def test_gui_controls_arrive(tab):
    client, _ = tab
    for label, kind in [("scene", "GuiDropdownMessage"), ("sample", "GuiSliderMessage"),
                        ("play", "GuiCheckboxMessage"), ("future timestep", "GuiSliderMessage"),
                        ("score threshold", "GuiSliderMessage"), ("temporal fusion", "GuiCheckboxMessage"),
                        ("ego-motion alignment", "GuiCheckboxMessage"), ("map x range (m)", "GuiMultiSliderMessage"),
                        ("motion cell size (m)", "GuiSliderMessage"), ("map shows", "GuiDropdownMessage"),
                        ("probe camera", "GuiDropdownMessage"), ("CAM_FRONT", "GuiImageMessage"),
                        ("det heatmap", "GuiCheckboxMessage"), ("Share: download offline HTML", "GuiButtonMessage")]:
        assert client.gui(label)["type"] == kind, label
    assert client.gui("future timestep")["props"]["max"] == 4
    assert client.gui("map shows")["props"]["options"] == ["pred", "gt", "diff"]
    assert any(m["type"] == "GuiUplotMessage" for m in client.messages)


def test_scene_nodes_arrive(tab):
    client, view = tab
    types = {m["name"]: m["type"] for m in client.messages if _created(m)}
    # a hidden layer is created when first shown: the defaults show the predicted map and the motion instances
    assert types["/bev/map_pred"] == types["/bev/motion_instances"] == "ImageMessage"
    assert "/bev/det_heatmap" not in types and "/bev/map_gt" not in types
    for label in ("det heatmap", "motion segmentation", "motion centerness", "motion flow",
                  "BEV feature norm (present frame)"):
        _change(client, view, label, True)
    for mode in ("gt", "diff", "pred"):
        _change(client, view, "map shows", mode)
    types = {m["name"]: m["type"] for m in client.messages if _created(m)}
    assert types["/ego/car"] == "GlbMessage"
    for cam in ("CAM_FRONT", "CAM_BACK_LEFT"):
        assert types[f"/cameras/{cam}"] == "CameraFrustumMessage"
    assert types["/boxes/pred"] == types["/boxes/gt"] == types["/motion/trajectories"] == "LineSegmentsMessage"
    assert types["/lss/points"] == types["/probe/ray"] == "PointCloudMessage"
    for layer in ("det_heatmap", "map_pred", "map_gt", "map_diff", "motion_segmentation", "motion_instances",
                  "motion_centerness", "motion_flow", "bev_feature_norm"):
        assert types[f"/bev/{layer}"] == "ImageMessage", layer
    from viewers.legend import label_selection
    from viewers.viser_scene import LABEL_MAX_DISTANCE_M, LABEL_MIN_SEPARATION_M, MAX_LABELS

    pred = view.frame.pred_boxes.above(view.view_score())
    expected = label_selection(pred.centers, pred.scores, MAX_LABELS, LABEL_MAX_DISTANCE_M, LABEL_MIN_SEPARATION_M)
    shown = [h for h in view.drawer._labels if h.visible]
    assert len(shown) == len(expected) <= MAX_LABELS, "top-N labels near the ego, at most MAX_LABELS"
    frustum = _last(client, "/cameras/CAM_FRONT")["props"]
    assert frustum["_image_data"] is not None  # the camera image rides on the frustum
    bev = _last(client, "/bev/map_pred")["props"]
    assert (bev["render_width"], bev["render_height"]) == (60.0, 30.0)
    for label in ("det heatmap", "motion segmentation", "motion centerness", "motion flow",
                  "BEV feature norm (present frame)"):
        _change(client, view, label, False)


def test_timestep_slider_changes_motion_layers_without_the_model(tab, studio_viser):
    client, view = tab
    studio, _ = studio_viser
    _change(client, view, "motion centerness", True)  # shown: its node exists and is up to date
    predictions = studio.session.counters.predictions
    before = _props(client, "/bev/motion_centerness")["_data"]
    start = len(client.messages)
    _change(client, view, "future timestep", 3)
    client.wait_for(lambda m: m.get("name") == "/bev/motion_centerness" and
                    m.get("type") == "SceneNodeUpdateMessage", start=start)
    assert not np.array_equal(_props(client, "/bev/motion_centerness")["_data"], before)
    assert view._view_state().timestep == 3
    assert studio.session.counters.predictions == predictions, "a display change does not run the model"
    # only the time-dependent motion nodes were sent (visible ones): no camera, point cloud, box or map node
    assert _content_sent(client, start) <= {"/bev/motion_centerness", "/bev/motion_instances", "/motion/now"}
    assert not any(m.get("type") == "CameraFrustumMessage" for m in client.messages[start:])
    _change(client, view, "future timestep", 0)
    _change(client, view, "motion centerness", False)


def test_layer_toggle_sends_only_visibility(tab, studio_viser):
    client, view = tab
    studio, _ = studio_viser
    _change(client, view, "det heatmap", True)  # first shown: created with its content
    _change(client, view, "det heatmap", False)
    predictions = studio.session.counters.predictions
    start = len(client.messages)
    _change(client, view, "det heatmap", True)
    msgs = [m for m in client.messages[start:] if m.get("name", "").startswith("/")]
    assert msgs and all(m["type"] == "SetSceneNodeVisibilityMessage" for m in msgs), [m["type"] for m in msgs]
    assert [(m["name"], m["visible"]) for m in msgs] == [("/bev/det_heatmap", True)]
    assert studio.session.counters.predictions == predictions
    assert view.last_sent == ["legend"], "no scene content; the legend panel follows the visible layers"
    assert 'data-key="det_heatmap"' in view.c.legend.content
    _change(client, view, "det heatmap", False)
    assert 'data-key="det_heatmap"' not in view.c.legend.content


def test_grid_slider_redecodes_only_that_task(tab, studio_viser):
    client, view = tab
    studio, _ = studio_viser
    runs = dict(studio.session.counters.decoder_runs)
    encoded = studio.session.counters.images_encoded
    parts = studio.session.counters.camera_parts_built
    start = len(client.messages)
    _change(client, view, "map x range (m)", [-20.0, 20.0])
    client.wait_for(lambda m: m.get("name") == "/bev/map_pred" and m.get("type") == "SceneNodeUpdateMessage"
                    and m["updates"].get("render_width") == 40.0, start=start, timeout=300)
    props = _props(client, "/bev/map_pred")
    assert (props["render_width"], props["render_height"]) == (40.0, 30.0)
    assert _content_sent(client, start) == {"/bev/map_pred"}, "only the visible map node is re-sent"
    after = studio.session.counters.decoder_runs
    assert after["map"] == runs["map"] + 1
    assert after["3dod"] == runs["3dod"] and after["motion"] == runs["motion"]
    assert studio.session.counters.images_encoded == encoded
    assert studio.session.counters.camera_parts_built == parts
    assert view.frame.grids["map"].xbound == (-20.0, 20.0, 0.3)


def test_invalid_grid_slider_is_refused_and_reverted(tab, studio_viser):
    client, view = tab
    studio, _ = studio_viser
    runs = dict(studio.session.counters.decoder_runs)
    errors = len(view.errors)
    _change(client, view, "map x range (m)", [-51.2, 51.2])
    _change(client, view, "map y range (m)", [-51.2, 51.2])
    start = len(client.messages)
    client.set_value("map cell size (m)", 0.1)  # 1024 x 1024 cells: too many
    client.wait_for(lambda m: m.get("type") == "NotificationShowMessage", start=start, timeout=60)
    assert view.wait_idle(300)
    assert len(view.errors) == errors + 1 and "cells" in view.errors[-1]
    assert abs(float(view.c.grids["map"].step.value) - 0.3) < 1e-6, "slider reverted to the last good grid"
    assert studio.session.counters.decoder_runs["map"] == runs["map"] + 2  # the two valid range changes only
    n = view.refreshes
    client.send({"type": "GuiUpdateMessage", "uuid": client.gui("reset grids")["uuid"], "updates": {"value": True}})
    assert view.wait_refresh(n, 300)
    assert view.frame.grids["map"] == studio.session.trained_grids()["map"]


def test_depth_probe_slider(tab, studio_viser):
    client, view = tab
    client_studio, _ = studio_viser
    before = _props(client, "/probe/ray")["points"]
    assert any(m.get("type") == "IcosphereMessage" and m.get("name") == "/probe/gt" for m in client.messages)
    gt_before = [m["position"] for m in client.messages if m.get("name") == "/probe/gt"
                 and m.get("type") == "SetPositionMessage"][-1]
    calls = client_studio.worker.calls
    start = len(client.messages)
    _change(client, view, "probe camera", "CAM_BACK")
    client.wait_for(lambda m: m.get("name") == "/probe/ray" and m.get("type") == "SceneNodeUpdateMessage",
                    start=start, timeout=120)
    assert view.probe.camera == "CAM_BACK"
    assert view.probe.ray[-1, 0] < view.probe.ray[0, 0] - 50  # the back camera's ray goes backwards
    after = _props(client, "/probe/ray")["points"].reshape(-1, 3)
    assert after.shape == (59, 3) and after[-1, 0] < after[0, 0] - 50
    assert not np.array_equal(after, before.reshape(-1, 3))
    assert view.probe.gt_depth is not None
    assert client_studio.worker.calls == calls, "the probe reads the cached camera part: no model-worker call"
    assert _content_sent(client, start) <= {"/probe/ray", "/probe/gt"}
    moved = [m for m in client.messages[start:] if m.get("name") == "/probe/gt" and m.get("type") == "SetPositionMessage"]
    assert moved and moved[-1]["position"][0] < gt_before[0] - 1, "the GT sphere moved onto the back camera's ray"


def test_temporal_switch_reruns_the_temporal_model(tab, studio_viser):
    client, view = tab
    studio, _ = studio_viser
    before = studio.session.counters.snapshot()
    _change(client, view, "temporal fusion", False)
    after = studio.session.counters.snapshot()
    assert after["temporal_runs"] == before["temporal_runs"] + 1
    assert after["images_encoded"] == before["images_encoded"]
    _change(client, view, "temporal fusion", True)


def test_two_clients_do_not_share_state(tab, studio_viser):
    client_a, view_a = tab
    _, vis = studio_viser
    client_b = ViserWsClient(vis.port)
    try:
        client_b.wait_for(lambda m: m.get("name") == "/lss/points", timeout=300)
        view_b = _view(vis, 1)
        assert view_b.wait_idle(300)
        frames_b = view_b.frames_received
        _change(client_a, view_a, "sample", 2)
        assert view_a.current_token() == "sample-0-2"
        assert view_b.current_token() == "sample-0-0"
        assert view_b.frames_received == frames_b
        _change(client_b, view_b, "scene", "scene-0001")
        assert view_b.current_token() == "sample-1-0" and view_a.current_token() == "sample-0-2"
        assert view_b.frame.scene_name == "scene-0001" and view_a.frame.scene_name == "scene-0000"
    finally:
        client_b.close()


def test_play_advances_the_sample(tab, studio_viser):
    client, view = tab
    start_token = view.current_token()
    frames = view.frames_received
    client.set_value("play", True)
    import time

    t0 = time.monotonic()
    while view.frames_received < frames + 2 and time.monotonic() - t0 < 300:
        time.sleep(0.1)
    _change(client, view, "play", False)
    assert view.frames_received >= frames + 2
    assert view.current_token() != start_token


def test_share_exports_offline_html(tab):
    client, view = tab
    start = len(client.messages)
    client.send({"type": "GuiUpdateMessage", "uuid": client.gui("Share: download offline HTML")["uuid"],
                 "updates": {"value": True}})
    msg = client.wait_for(lambda m: m.get("type", "").startswith("FileTransfer"), start=start, timeout=120)
    assert msg["filename"].endswith(".html")
    html = view.last_share
    assert html is not None and html.startswith("<!") and len(html) > 500_000
    assert "viser" in html.lower()
