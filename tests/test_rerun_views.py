"""The rerun views read back from an ``.rrd`` (rerun's own reader): the file is self-describing (annotation contexts
with the class names and the colours the legend states, GT lighter than predictions for every class), class maps are
SegmentationImages whose ids draw exactly the RGB picture, boxes carry class ids and "car 0.62" labels (only a few
shown), the studio blueprint is active with readable unique view names and the first 3D view behind the ego, each
camera has full-size depth panels (DepthImage in metres), its own probe distribution and per-frame depth metrics
equal to a hand computation, the scene's worst-frames table, the BEV overlay (ego footprint, metric grid) sits
where the grid puts it, the map lies on the ground, and the horizon is in seconds. The live publisher's per-client
recordings carry the same."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch
from rerun.chunk import RrdReader

from beverse.config import CAMERA_NAMES, CLASS_NAMES, MAP_CLASSES
from test_app_fixtures import two_predicted_frames
from test_rrd_blueprint import activation_commands
from viewers import legend
from viewers.colors import class_colors
from viewers.ego_car import REAR_OVERHANG, WIDTH
from viewers.frame import BevLayer
from viewers.record import write_recording
from viewers.rerun_log import (EYE_POSITION, MAX_LABELS, LAYER_TITLES, camera_title, class_ids_from_rgb,
                               forward_up)
from viewers.rerun_stream import RerunPublisher, memory_recordings

THRESHOLD = 0.05


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    torch.set_num_threads(2)
    return two_predicted_frames(tmp_path_factory.mktemp("views"))


@pytest.fixture(scope="module")
def rrd(frames, tmp_path_factory):
    path = tmp_path_factory.mktemp("views_rrd") / "scene.rrd"
    assert write_recording(frames, path, score_threshold=THRESHOLD) == 2
    return path


def _rows(path_or_bytes) -> dict[str, list]:
    out: dict[str, list] = {}
    for ch in RrdReader(str(path_or_bytes)).store().stream():
        out.setdefault(ch.entity_path, []).append(ch.to_record_batch())
    return out


def _values(batches, column: str) -> list:
    return [v for rb in batches if column in rb.schema.names for v in rb.column(column).to_pylist() if v is not None]


def _context(rows, entity: str) -> dict[int, tuple[str, tuple[int, int, int]]]:
    """class id -> (label, RGB) of the annotation context logged at ``entity``."""
    [[ctx]] = _values(rows[entity], "AnnotationContext:context")
    out = {}
    for cls in ctx:
        info = cls["class_description"]["info"]
        rgba = int(info["color"])
        out[int(info["id"])] = (info["label"], ((rgba >> 24) & 255, (rgba >> 16) & 255, (rgba >> 8) & 255))
    return out


def _image(batches, archetype: str) -> list[np.ndarray]:
    """Every image of ``archetype`` (``Image``, ``SegmentationImage``, ``DepthImage``) as ``[H, W, C]`` or ``[H, W]``."""
    bufs, fmts = _values(batches, f"{archetype}:buffer"), _values(batches, f"{archetype}:format")
    out = []
    for buf, fmt in zip(bufs, fmts):
        fmt = fmt[0]
        a = np.asarray(buf[0], np.uint8)
        a = a.view({34: np.float32}.get(fmt.get("channel_datatype"), np.uint8))  # 34: F32, 6: U8
        out.append(a.reshape(fmt["height"], fmt["width"], -1).squeeze(-1) if a.size == fmt["height"] * fmt["width"]
                   else a.reshape(fmt["height"], fmt["width"], -1))
    return out


def test_class_ids_from_rgb_hand_made():
    sw = legend.map_swatches()
    lut = legend.swatch_lut(sw)
    ids = np.array([[0, 1, 2], [3, legend.MAP_NO_LABEL, 1]], np.uint8)
    assert np.array_equal(class_ids_from_rgb(lut[ids], sw), ids)
    odd = np.zeros((1, 1, 3), np.uint8) + 7  # a colour of no swatch
    assert class_ids_from_rgb(odd, sw)[0, 0] == 0


def test_annotation_contexts_name_and_colour_every_class(rrd):
    rows = _rows(rrd)
    pred, gt = _context(rows, "/world/ego/pred_boxes"), _context(rows, "/world/ego/gt_boxes")
    assert [pred[i][0] for i in range(len(CLASS_NAMES))] == list(CLASS_NAMES)
    assert [gt[i][0] for i in range(len(CLASS_NAMES))] == [f"GT {n}" for n in CLASS_NAMES]
    for i in range(len(CLASS_NAMES)):
        assert pred[i][1] == tuple(int(v) for v in class_colors(np.array([i]))[0])
        assert gt[i][1] == legend.gt_class_color(i)
        assert gt[i][1] != pred[i][1] and sum(gt[i][1]) > sum(pred[i][1]), "GT is the lighter colour"
    maps = _context(rows, "/bev/map")  # the parent of map_pred and map_gt
    assert [maps[i][0] for i in range(len(MAP_CLASSES))] == [n.replace("_", " ") for n in MAP_CLASSES]
    assert maps[legend.MAP_NO_LABEL][0] == "no label"
    diff = _context(rows, "/bev/map/map_diff")
    assert diff[1][0] == "correct class (TP)" and diff[3][0] == "missed GT (FN)"
    assert _context(rows, "/bev/motion/motion_instances")[0][0] == "background"


def test_class_maps_are_segmentation_images_that_draw_the_picture(rrd, frames):
    rows = _rows(rrd)
    for layer, swatches in ((BevLayer.MAP_PRED, legend.map_swatches()), (BevLayer.MAP_GT, legend.map_swatches()),
                            (BevLayer.MAP_DIFF, legend.map_diff_swatches())):
        ent = f"/bev/map/{layer.value}"
        rgb, seg = _image(rows[ent], "Image"), _image(rows[ent], "SegmentationImage")
        assert len(rgb) == len(seg) == 2
        for f, pic, ids in zip(frames, rgb, seg):
            expected = forward_up(f.bev[layer].at(0))
            assert np.array_equal(pic, expected)
            assert np.array_equal(legend.swatch_lut(swatches)[ids], expected), layer  # rerun's colours == ours
    inst = _image(rows["/bev/motion/motion_instances"], "SegmentationImage")
    assert len(inst) == 2 * 5


def test_boxes_carry_class_ids_and_few_readable_labels(rrd, frames):
    rows = _rows(rrd)
    ids = _values(rows["/world/ego/pred_boxes"], "Boxes3D:class_ids")
    labels = _values(rows["/world/ego/pred_boxes"], "Boxes3D:labels")
    assert _values(rows["/world/ego/pred_boxes"], "Boxes3D:show_labels") == [[False]] * 2
    # one front mark per box, coloured by the same class ids (the pred annotation context)
    assert _values(rows["/world/ego/pred_fronts"], "LineStrips3D:class_ids") == ids
    assert [len(v) for v in _values(rows["/world/ego/pred_fronts"], "LineStrips3D:strips")] == [len(v) for v in ids]
    assert _context(rows, "/world/ego/pred_fronts") == _context(rows, "/world/ego/pred_boxes")
    for f, got_ids, got_labels in zip(frames, ids, labels):
        pred = f.pred_boxes.above(THRESHOLD)
        assert got_ids == [int(v) for v in pred.labels]
        assert got_labels == [f"{CLASS_NAMES[int(l)].replace('_', ' ')} {s:.2f}" for l, s in zip(pred.labels,
                                                                                               pred.scores)]
    shown = _values(rows["/world/ego/pred_labels"], "Points3D:labels")
    assert len(shown) == 2 and all(len(v) <= MAX_LABELS for v in shown)
    for v, all_labels in zip(shown, labels):
        assert set(v) <= set(all_labels)
    assert not _values(rows["/world/ego/trajectories"], "LineStrips3D:labels"), "no 'id 7' labels"
    gt_ids = _values(rows["/world/ego/gt_boxes"], "LineStrips3D:class_ids")
    for f, got in zip(frames, gt_ids):
        assert set(got) == {int(v) for v in f.gt_boxes.labels}


def test_crowded_frame_shows_few_separated_labels(tmp_path):
    """60 boxes around the ego: at most MAX_LABELS labels, the highest scores, 4 m apart, reading "car 0.62"."""
    import rerun as rr

    from viewers.frame import Boxes
    from viewers.rerun_log import log_pred_boxes

    rng = np.random.default_rng(0)
    n = 60
    centers = np.c_[rng.uniform(-20, 20, n), rng.uniform(-20, 20, n), np.full(n, 0.8)].astype(np.float32)
    boxes = Boxes(centers, np.tile([4.0, 1.8, 1.6], (n, 1)).astype(np.float32), np.zeros(n, np.float32),
                  np.zeros((n, 2), np.float32), rng.integers(0, len(CLASS_NAMES), n),
                  rng.uniform(0.3, 0.95, n).astype(np.float32))
    rec = rr.RecordingStream("crowded")
    mem = rec.memory_recording()
    rec.set_time("sample", sequence=0)
    log_pred_boxes(rec, boxes)
    rec.flush()
    path = tmp_path / "crowded.rrd"
    path.write_bytes(mem.drain_as_bytes())
    rows = _rows(path)
    [shown] = _values(rows["/world/ego/pred_labels"], "Points3D:labels")
    [pos] = _values(rows["/world/ego/pred_labels"], "Points3D:positions")
    assert len(shown) == MAX_LABELS
    best = int(np.argmax(boxes.scores))
    assert shown[0] == f"{CLASS_NAMES[int(boxes.labels[best])].replace('_', ' ')} {boxes.scores[best]:.2f}"
    assert all(re.fullmatch(r"[a-z ]+ 0\.\d\d", s) for s in shown)
    p = np.asarray(pos)[:, :2]
    d = np.hypot(*(p[:, None] - p[None]).transpose(2, 0, 1))
    assert d[np.triu_indices(len(p), 1)].min() >= 4.0, "labels never pile up"
    assert np.allclose(np.asarray(pos)[:, 2], 0.8 + 0.8), "on the box tops"


def _blueprint_values(path: Path, column: str) -> list:
    reader = RrdReader(str(path))
    [bp] = reader.blueprints()
    out = []
    for ch in reader.stream(store=bp):
        rb = ch.to_record_batch()
        if column in rb.schema.names:
            out += [v for v in rb.column(column).to_pylist() if v is not None]
    return out


def test_blueprint_is_active_with_named_views_and_an_ego_first_view(rrd):
    commands = activation_commands(rrd)
    assert commands and all(active for _, _, active, _ in commands)
    names = [n for v in _blueprint_values(rrd, "ViewBlueprint:display_name") for n in (v if isinstance(v, list)
                                                                                         else [v])]
    assert len(names) == len(set(names)), "view names are unique"
    assert not [n for n in names if n.startswith("CAM_")]
    expected = {"front left", "front", "front right", "back left", "back", "back right", "3D (ego frame)",
                *LAYER_TITLES.values(), "timings per stage (ms)", "worst keyframes", "legend"}
    for cam in CAMERA_NAMES:
        t = camera_title(cam)
        expected |= {f"{t}: expected depth (m)", f"{t}: depth entropy (nats)", f"{t}: GT depth (m)",
                     f"{t}: |expected - GT| (m)", f"{t}: depth distribution at the probe (centre pixel)"}
    assert expected <= set(names), expected - set(names)
    containers = [n for v in _blueprint_values(rrd, "ContainerBlueprint:display_name")
                  for n in (v if isinstance(v, list) else [v])]
    assert {"studio", "depth", "scene"} <= set(containers)
    eye = _blueprint_values(rrd, "EyeControls3D:position")
    assert [list(np.round(np.asarray(e).reshape(3), 3)) for e in eye] == [list(EYE_POSITION)]
    assert EYE_POSITION[0] < 0 and EYE_POSITION[2] > 0, "behind and above the ego"
    legend_visible = _blueprint_values(rrd, "PlotLegend:visible")
    assert [False] in legend_visible or False in legend_visible, "the timings legend is hidden"


def _abs_rel_by_hand(cam, max_depth: float) -> float:
    fh, fw = cam.expected_depth.shape
    h, w = cam.gt_depth.shape
    # the pixel each frustum ray passes through: u_j = j (W - 1) / (fW - 1) (docs/QUIRKS.md #6), rounded
    rows = np.rint(np.arange(fh) * (h - 1) / (fh - 1)).astype(int)
    cols = np.rint(np.arange(fw) * (w - 1) / (fw - 1)).astype(int)
    g = cam.gt_depth[np.ix_(rows, cols)].astype(np.float64)
    ok = (g > 0) & (g <= max_depth)
    return float(np.mean(np.abs(cam.expected_depth[ok] - g[ok]) / g[ok]))


def test_depth_panels_probe_and_metrics_per_camera(rrd, frames):
    rows = _rows(rrd)
    for ci, cam in enumerate(CAMERA_NAMES):
        h, w = frames[0].cameras[ci].image.shape[:2]
        for panel in ("expected", "gt", "abs_error"):
            batches = rows[f"/depth/{cam}/{panel}"]
            assert _values(batches, "DepthImage:meter") == [[1.0]] * 2 or _values(batches, "DepthImage:meter")
            imgs = _image(batches, "DepthImage")
            assert [i.shape for i in imgs] == [(h, w)] * 2, (cam, panel)  # full network-input size
        exp = _image(rows[f"/depth/{cam}/expected"], "DepthImage")[0]
        c0 = frames[0].cameras[ci]
        assert np.allclose(exp[:: h // c0.expected_depth.shape[0], :: w // c0.expected_depth.shape[1]],
                           c0.expected_depth), "each feature cell fills its block of pixels, in metres"
        assert np.array_equal(_image(rows[f"/depth/{cam}/gt"], "DepthImage")[0], c0.gt_depth.astype(np.float32))
        probe = _values(rows[f"/depth/{cam}/probe"], "BarChart:values")
        assert len(probe) == 2
        fh, fw = c0.expected_depth.shape
        part = frames[0].part
        want = part.depth[ci][:, round(((h - 1) / 2) * (fh - 1) / (h - 1)), round(((w - 1) / 2) * (fw - 1) / (w - 1))]
        got = np.asarray(probe[0][0]["buffer"], np.float32)
        assert got.size == want.size and np.allclose(got, want, atol=1e-6), cam
        bins = part.bins
        max_depth = float(bins[-1] + (bins[-1] - bins[-2]) / 2)
        for f, v in zip(frames, _values(rows[f"/metrics/depth/abs_rel/{cam}"], "Scalars:scalars")):
            assert v[0] == pytest.approx(_abs_rel_by_hand(f.cameras[ci], max_depth), rel=1e-5), cam
        assert _values(rows[f"/metrics/depth/abs_rel/{cam}"], "SeriesLines:names") == [[camera_title(cam)]]
    table = _values(rows["/depth/metrics"], "TextDocument:text")
    assert len(table) == 2 and "scene so far (2 keyframes)" in table[-1][0]
    assert all(camera in table[-1][0] for camera in CAMERA_NAMES)
    worst = _values(rows["/scene/worst_frames"], "TextDocument:text")[-1]  # static: the last one counts
    assert "lowest mean map IoU" in worst[0] and "highest depth AbsRel" in worst[0]
    assert re.search(r"^\| 1 \|", worst[0], re.M) and re.search(r"^\| 2 \|", worst[0], re.M)


def test_bev_overlay_ground_and_horizon_in_seconds(rrd, frames):
    rows = _rows(rrd)
    grid = frames[0].grids["map"]
    (x0, x1, dx), (y0, y1, dy) = grid.xbound[:3], grid.ybound[:3]
    strips = _values(rows["/bev/map/overlay/ego"], "LineStrips2D:strips")[0]
    body = np.asarray(strips[0])
    # rear-left corner of the ego footprint: x = -rear overhang, y = +width/2 -> column (y1 - y)/dy, row (x1 - x)/dx
    assert np.allclose(body[0], [(y1 - WIDTH / 2) / dy, (x1 + REAR_OVERHANG) / dx], atol=1e-4)
    ticks = _values(rows["/bev/map/overlay/ticks"], "Points2D:labels")[0]
    assert "x +20 m" in ticks and "y -10 m" in ticks
    lines = _values(rows["/bev/map/overlay/grid"], "LineStrips2D:strips")[0]
    n_x = len(np.arange(np.ceil(x0 / 10), np.floor(x1 / 10) + 1))
    n_y = len(np.arange(np.ceil(y0 / 10), np.floor(y1 / 10) + 1))
    assert len(lines) == n_x + n_y
    ground = rows["/world/ego/ground/map_pred"]
    verts = np.asarray(_values(ground, "Mesh3D:vertex_positions")[0])
    assert np.allclose(verts, [[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]])
    fmt = _values(ground, "Mesh3D:albedo_texture_format")[0][0]
    tex = np.asarray(_values(ground, "Mesh3D:albedo_texture_buffer")[0][0], np.uint8).reshape(fmt["height"],
                                                                                              fmt["width"], 3)
    assert np.array_equal(tex, frames[0].bev[BevLayer.MAP_PRED].at(0)), "tensor layout: u along x, v along y"
    horizon = sorted({v for rb in rows["/bev/motion/motion_instances"] if "horizon" in rb.schema.names
                      for v in rb.column("horizon").to_pylist()})
    seconds = [v.total_seconds() if hasattr(v, "total_seconds") else v / 1e9 for v in horizon]
    assert seconds == [0.0, 0.5, 1.0, 1.5, 2.0]


def test_live_per_client_recordings_carry_the_views(frames, tmp_path):
    store: dict = {}
    pub = RerunPublisher(memory_recordings(store))
    try:
        for f in frames:
            pub.publish("tab1", f, THRESHOLD)
            assert pub.wait_idle(120)
        assert not pub.errors
        path = tmp_path / "live.rrd"
        path.write_bytes(store[("tab1", frames[0].scene_name)].drain_as_bytes())
    finally:
        pub.close()
    rows = _rows(path)
    assert _context(rows, "/world/ego/pred_boxes")[0][0] == CLASS_NAMES[0]
    assert _image(rows["/bev/map/map_diff"], "SegmentationImage")
    for cam in CAMERA_NAMES:
        assert len(_values(rows[f"/metrics/depth/rmse/{cam}"], "Scalars:scalars")) == 2
    worst = _values(rows["/scene/worst_frames"], "TextDocument:text")[-1]
    assert "(2 keyframes)" in worst[0]


def test_camera_calibration_is_static_once_and_images_per_keyframe(rrd, frames):
    from viewers.rerun_log import camera_entity

    rows = _rows(rrd)
    ent = "/" + camera_entity("CAM_FRONT").lstrip("/")
    pin = [rb for rb in rows[ent] if "Pinhole:image_from_camera" in rb.schema.names]
    assert len(_values(pin, "Pinhole:image_from_camera")) == 1, "logged once for the scene"
    assert all("sample" not in rb.schema.names for rb in pin), "static: holds at every keyframe"
    np.testing.assert_allclose(np.asarray(_values(pin, "Pinhole:image_from_camera")[0][0], np.float64),
                               next(c for c in frames[0].cameras if c.name == "CAM_FRONT").intrinsic.T.ravel(),
                               rtol=1e-6)  # column-major 3x3
    assert len(_values(rows[ent], "EncodedImage:blob")) == 2, "one JPEG per keyframe"
    probe = rows[f"{ent}/probe"]
    assert len(_values(probe, "Points2D:positions")) == 1 and all("sample" not in rb.schema.names for rb in probe)


def test_a_recording_holds_one_scene(frames, tmp_path):
    import dataclasses

    other = dataclasses.replace(frames[1], scene_name="another scene")
    with pytest.raises(ValueError, match="one scene"):
        write_recording([frames[0], other], tmp_path / "two.rrd")
    assert not list(tmp_path.iterdir()), "nothing left behind"
