"""Worst-frames rows over hand-made frames: greedy per-class centre-distance matching, map IoU and per-camera depth
columns, sorting by any column with the right "worse" direction, exact scene totals."""
from __future__ import annotations

import math

import numpy as np
import pytest

from beverse.data.depth import feature_cell_pixels
from beverse.metrics.depth import SceneDepthAccumulator
from viewers.frame import Boxes, CameraView, LiftedPoints, StudioFrame
from viewers.worst_frames import (ClassMatches, MatchConfig, RowConfig, camera_depth_error, depth_metrics_markdown,
                                  frame_row, worst_frames_markdown,
                                  higher_is_worse, match_detections, scene_rows, sort_rows, summarize, worst_first)

H, W, DS = 32, 64, 16  # network input 32 x 64, feature grid 2 x 4


def boxes(xy, labels, scores=None) -> Boxes:
    xy = np.asarray(xy, np.float32).reshape(-1, 2)
    n = len(xy)
    centers = np.concatenate([xy, np.full((n, 1), 0.8, np.float32)], 1)
    return Boxes(centers, np.tile(np.array([[4.0, 2.0, 1.6]], np.float32), (n, 1)), np.zeros(n, np.float32),
                 np.zeros((n, 2), np.float32), np.asarray(labels, np.int64),
                 np.ones(n, np.float32) if scores is None else np.asarray(scores, np.float32))


def camera(name: str, expected: float, gt: float | None) -> CameraView:
    exp = np.full((H // DS, W // DS), expected, np.float32)
    gt_img = None
    if gt is not None:
        gt_img = np.zeros((H, W), np.float32)
        rows, cols = feature_cell_pixels((H, W), DS)
        gt_img[np.ix_(rows, cols)] = gt
    return CameraView(name, np.zeros((H, W, 3), np.uint8), np.eye(3, dtype=np.float32), np.eye(4, dtype=np.float32),
                      exp, np.zeros_like(exp), gt_img)


def frame(index: int, pred: Boxes, gt: Boxes | None, iou: dict | None, cams: list[CameraView]) -> StudioFrame:
    pts = LiftedPoints(np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64))
    return StudioFrame(sample_token=f"tok-{index}", scene_token="scene", scene_name="scene-x", index_in_scene=index,
                       timestamp=100.0 + 0.5 * index, cameras=cams, pred_boxes=pred, gt_boxes=gt, points=pts, bev={},
                       trajectories=[], map_iou=iou, n_future=0, grids={})


def test_greedy_matching_per_class_hand_computed():
    gt = boxes([[10, 0], [11.5, 0], [30, 5], [0, 20]], [0, 0, 0, 8])
    # car preds: score 0.9 at 11 (nearest GT: 11.5, d 0.5), score 0.8 at 10.4 (GT 10 left, d 0.4),
    # 0.7 at 30 + 2.5 (too far), 0.1 (below threshold); pedestrian pred on the car GT (wrong class)
    pred = boxes([[11, 0], [10.4, 0], [30, 7.5], [0, 20], [10, 0]], [0, 0, 0, 8, 8], [0.9, 0.8, 0.7, 0.1, 0.95])
    m = match_detections(pred, gt, MatchConfig(distance_m=2.0, score_threshold=0.3))
    assert m["car"] == ClassMatches(tp=2, fp=1, fn=1, distance_sum=pytest.approx(0.9))
    assert m["pedestrian"] == ClassMatches(tp=0, fp=1, fn=1, distance_sum=0.0)
    none = match_detections(pred, None)
    assert none["car"].fn == 0 and none["car"].fp == 3


def test_rows_columns_and_sorting():
    f0 = frame(0, boxes([[10, 0]], [0]), boxes([[10, 0]], [0]), {"divider": 40.0, "mean": 30.0},
               [camera("CAM_FRONT", 10.0, 10.0), camera("CAM_BACK", 12.0, 8.0)])
    f1 = frame(1, boxes([[10, 0], [40, 0]], [0, 0]), boxes([[20, 0]], [0]), {"divider": 10.0, "mean": 5.0},
               [camera("CAM_FRONT", 11.0, 10.0), camera("CAM_BACK", 8.0, 8.0)])
    f2 = frame(2, Boxes.empty(), None, None, [camera("CAM_FRONT", 5.0, None), camera("CAM_BACK", 5.0, None)])
    rows = scene_rows([f0, f1, f2])
    c0, c1, c2 = (r.columns() for r in rows)
    assert c0["det/tp"] == 1 and c0["det/fp"] == 0 and c0["det/fn"] == 0 and c0["det/recall"] == 1.0
    assert c1["det/tp"] == 0 and c1["det/fp"] == 2 and c1["det/fn"] == 1 and c1["det/fn/car"] == 1
    assert "det/tp" not in c2 and "depth/abs_rel" not in c2 and "map_iou/mean" not in c2
    # depth: 8 cells per camera; f0 front exact, back 12 vs 8 (abs rel 0.5): all-camera abs rel 0.25
    assert c0["depth/abs_rel/CAM_FRONT"] == 0.0 and c0["depth/abs_rel/CAM_BACK"] == pytest.approx(0.5)
    assert c0["depth/abs_rel"] == pytest.approx(0.25) and c0["depth/rmse"] == pytest.approx(math.sqrt(8.0))
    assert c1["depth/abs_rel"] == pytest.approx(0.05) and c1["depth/delta1"] == 1.0
    assert c0["time_s"] == 100.0 and c1["sample"] == 1.0

    assert [r.index_in_scene for r in worst_first(rows, "map_iou/mean")] == [1, 0, 2]  # low IoU worst, NaN last
    assert [r.index_in_scene for r in worst_first(rows, "depth/abs_rel")] == [0, 1, 2]
    assert [r.index_in_scene for r in worst_first(rows, "det/fn")] == [1, 0, 2]
    assert [r.index_in_scene for r in sort_rows(rows, "depth/abs_rel/CAM_BACK")] == [1, 0, 2]
    assert higher_is_worse("det/fp") and not higher_is_worse("depth/delta1") and not higher_is_worse("map_iou/x")
    with pytest.raises(KeyError, match="columns: sample"):
        sort_rows(rows, "nope")

    totals = summarize(rows)
    assert totals.frames == 3 and totals.det["car"] == ClassMatches(1, 2, 1, 0.0)
    assert totals.map_iou == {"divider": 25.0, "mean": 17.5}
    # CAM_BACK over both frames: 8 cells with abs rel 0.5 and 8 exact -> 0.25; CAM_FRONT: 8 exact + 8 at 0.1
    assert totals.depth["CAM_BACK"].abs_rel == pytest.approx(0.25) and totals.depth["CAM_BACK"].count == 16
    assert totals.depth["CAM_FRONT"].abs_rel == pytest.approx(0.05)
    assert totals.depth["all"].count == 32 and totals.worst_depth_camera == "CAM_BACK"


def test_depth_error_image_and_max_depth():
    cam = camera("CAM_FRONT", 10.0, 70.0)
    gt, err = camera_depth_error(cam)
    assert gt.shape == err.shape == (2, 4) and np.allclose(err, 60.0)
    _, err_cut = camera_depth_error(cam, max_depth=60.0)
    assert np.isnan(err_cut).all()
    assert camera_depth_error(camera("CAM_FRONT", 1.0, None)) is None
    row = frame_row(frame(0, Boxes.empty(), None, None, [cam]), config=RowConfig(max_depth=60.0))
    assert row.depth["CAM_FRONT"].count == 0 and math.isnan(row.columns()["depth/abs_rel"])


def test_markdown_tables():
    f0 = frame(0, boxes([[10, 0]], [0]), boxes([[10, 0]], [0]), {"mean": 30.0},
               [camera("CAM_FRONT", 10.0, 10.0), camera("CAM_BACK", 12.0, 8.0)])
    f1 = frame(1, Boxes.empty(), boxes([[20, 0]], [0]), {"mean": 5.0}, [camera("CAM_FRONT", 11.0, 10.0)])
    rows = scene_rows([f0, f1])
    md = worst_frames_markdown(rows, "map_iou/mean", n=5)
    lines = md.splitlines()
    assert lines[0] == "| keyframe | map_iou/mean | det/fn | det/fp | depth/abs_rel | depth/rmse |"
    assert lines[2].startswith("| 1 | 5 | 1 | 0 |") and lines[3].startswith("| 0 | 30 | 0 | 0 | 0.25 |")
    scene = SceneDepthAccumulator().extend(r.depth for r in rows).sums
    body = depth_metrics_markdown(rows[0].depth, scene).splitlines()[2:]
    # worst camera first; frame columns, then the scene's: CAM_FRONT over both frames = (8 x 0 + 8 x 0.1) / 16
    assert body[0] == "| CAM_BACK | 0.5 | 4 | 0 | 8 | 0.5 | 4 |"
    assert body[1] == "| CAM_FRONT | 0 | 0 | 1 | 8 | 0.05 | 0.707 |"
