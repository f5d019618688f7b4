"""rerun output read back with rerun's own reader: a recording of predicted keyframes has the cameras, boxes,
points, BEV layers, map and trajectories, the blueprint and the timelines; it is written atomically; the live
viewer binds loopback and streams the same content."""
from __future__ import annotations

import subprocess
import time
import urllib.request
from pathlib import Path

import psutil
import pytest
import torch
from rerun.chunk import RrdReader

from beverse.config import CAMERA_NAMES
from test_app_fixtures import free_port, two_predicted_frames
from viewers.record import write_recording
from viewers.rerun_live import RerunLive, rerun_executable


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    torch.set_num_threads(2)
    return two_predicted_frames(tmp_path_factory.mktemp("rerun"))


def _columns(path: Path) -> dict[str, list]:
    """entity path -> list of record batches (rows of every chunk of that entity)."""
    out: dict[str, list] = {}
    for ch in RrdReader(str(path)).store().stream():
        out.setdefault(ch.entity_path, []).append(ch.to_record_batch())
    return out


def _values(batches, column: str) -> list:
    vals = []
    for rb in batches:
        if column in rb.schema.names:
            vals += [v for v in rb.column(column).to_pylist() if v is not None]
    return vals


def check_content(path: Path, n_frames: int, gt_per_frame: int | None = 2) -> None:
    """The entities of ``n_frames`` keyframes (``gt_per_frame`` GT boxes each) in the ``.rrd`` at ``path``."""
    cols = _columns(path)
    for cam in CAMERA_NAMES:
        ent = f"/world/ego/cameras/{cam}"
        assert len(_values(cols[ent], "EncodedImage:blob")) == n_frames, cam
        assert _values(cols[ent], "Pinhole:image_from_camera")
        for panel in ("expected", "entropy", "probe"):
            assert f"/depth/{cam}/{panel}" in cols, (cam, panel)
    pred = _values(cols["/world/ego/pred_boxes"], "Boxes3D:centers")
    assert len(pred) == n_frames and all(len(v) > 0 for v in pred)
    assert len(_values(cols["/world/ego/pred_boxes"], "Boxes3D:class_ids")) == n_frames
    gt = _values(cols["/world/ego/gt_boxes"], "LineStrips3D:strips")  # dashed: >= 1 dash per edge
    assert len(gt) == n_frames and all(len(v) > 0 for v in gt)
    if gt_per_frame is not None:
        assert all(len(v) >= 12 * gt_per_frame for v in gt)
    pts = _values(cols["/world/ego/lifted_points"], "Points3D:positions")
    assert len(pts) == n_frames and all(len(v) >= 6 * 8 * 22 for v in pts)  # >= the most likely bin per pixel
    for layer in ("det/det_heatmap", "map/map_pred", "map/map_gt", "map/map_diff", "motion/motion_instances",
                  "motion/motion_segmentation", "motion/motion_centerness", "motion/motion_flow",
                  "features/bev_feature_norm"):
        assert _values(cols[f"/bev/{layer}"], "Image:buffer"), layer
    for layer in ("map/map_pred", "map/map_gt", "map/map_diff", "motion/motion_instances"):
        assert _values(cols[f"/bev/{layer}"], "SegmentationImage:buffer"), layer
    # motion layers: one image per horizon step (present + 4 future) per frame
    assert len(_values(cols["/bev/motion/motion_instances"], "Image:buffer")) == 5 * n_frames
    trajs = _values(cols["/world/ego/trajectories"], "LineStrips3D:strips")
    assert len(trajs) == n_frames and all(len(v) > 0 for v in trajs)
    assert _values(cols["/depth/CAM_FRONT/probe"], "BarChart:values")
    assert _values(cols["/metrics/map_iou/mean"], "Scalars:scalars")
    assert "/world/ego/car" in cols
    for ent in ("/world/ego/pred_boxes", "/world/ego/gt_boxes", "/bev/map", "/bev/map/map_diff"):
        assert _values(cols[ent], "AnnotationContext:context"), ent


def test_recording_content_blueprint_and_timelines(frames, tmp_path):
    path = tmp_path / "rec" / "two.rrd"
    assert write_recording(frames, path) == 2
    check_content(path, 2)
    reader = RrdReader(str(path))
    assert reader.blueprints(), "the studio blueprint is stored"
    summary = reader.store().summary()
    for timeline in ("sample", "horizon"):
        assert timeline in summary
    assert "scene_time" not in summary, "one scene per recording on the sample timeline: no wall-clock gaps"
    verify = subprocess.run([rerun_executable(), "rrd", "verify", str(path)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    assert not list(path.parent.glob("*.tmp"))


def test_recording_is_atomic(frames, tmp_path):
    path = tmp_path / "broken.rrd"

    def failing():
        yield frames[0]
        raise RuntimeError("model crashed")

    with pytest.raises(RuntimeError):
        write_recording(failing(), path)
    assert not path.exists() and not list(tmp_path.iterdir())
    path.write_bytes(b"old")
    write_recording(frames[:1], path)
    assert path.read_bytes() != b"old"
    check_content(path, 1)


def _listening(pid: int) -> set[tuple[str, int]]:
    """Listening TCP addresses of a process and its children (the ``rerun`` entry point may exec a binary)."""
    root = psutil.Process(pid)
    out = set()
    for proc in [root, *root.children(recursive=True)]:
        out |= {(c.laddr.ip, c.laddr.port) for c in proc.net_connections(kind="tcp")
                if c.status == psutil.CONN_LISTEN}
    return out


def test_live_viewer_binds_loopback_and_streams(frames, tmp_path):
    web, grpc = free_port(), free_port()
    copy = tmp_path / "live_copy.rrd"
    live = RerunLive("127.0.0.1", web, grpc, save_to=copy).start()
    try:
        assert _listening(live._proc.pid) == {("127.0.0.1", web), ("127.0.0.1", grpc)}
        assert live.viewer_url.startswith(f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}")
        html = urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10).read()
        assert b"<html" in html.lower() or b"<!doctype" in html.lower()
        for f in frames:
            live.log(f)
        assert live.frames_logged == 2
    finally:
        live.stop()
    assert live._proc is None
    check_content(copy, 2)
    time.sleep(0.2)
    with pytest.raises(OSError):
        urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2)
