"""Depth metrics against GT depth, hand-computed: AbsRel, RMSE, MAE, delta < 1.25 over valid GT pixels, exact
aggregation by sums over cameras and frames, and the GT sampled at the feature cells' frustum pixels."""
from __future__ import annotations

import math

import numpy as np
import pytest

from beverse.data.depth import feature_cell_pixels
from beverse.metrics.depth import (DepthErrorSums, SceneDepthAccumulator, cell_gt_depth, depth_error_sums,
                                   per_camera_depth_metrics, per_camera_depth_sums)


def test_one_map_hand_computed():
    pred = np.array([[10.0, 12.0], [5.0, 99.0]])
    gt = np.array([[10.0, 8.0], [4.0, 0.0]])  # the last pixel has no GT
    m = depth_error_sums(pred, gt).metrics()
    # errors 0, 4, 1 over g = 10, 8, 4: abs rel (0 + 0.5 + 0.25) / 3; ratios 1, 1.5, 1.25 -> only the first < 1.25
    assert m.count == 3
    assert m.abs_rel == pytest.approx(0.75 / 3)
    assert m.rmse == pytest.approx(math.sqrt((0 + 16 + 1) / 3))
    assert m.mae == pytest.approx(5 / 3)
    assert m.delta1 == pytest.approx(1 / 3)


def test_max_depth_and_empty():
    pred = np.array([[10.0, 70.0]])
    gt = np.array([[10.0, 80.0]])
    assert depth_error_sums(pred, gt, max_depth=60.0).count == 1
    empty = depth_error_sums(pred, np.zeros_like(gt)).metrics()
    assert empty.count == 0 and math.isnan(empty.abs_rel) and math.isnan(empty.delta1)


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="same shape"):
        depth_error_sums(np.ones((2, 2)), np.ones((2, 3)))
    with pytest.raises(ValueError, match=">= 0"):
        depth_error_sums(np.ones((1, 1)), -np.ones((1, 1)))
    with pytest.raises(ValueError, match="predicted depth"):
        depth_error_sums(np.array([[np.nan]]), np.ones((1, 1)))
    with pytest.raises(ValueError, match=r"\[N_cam, H, W\]"):
        per_camera_depth_sums(np.ones((2, 2)), np.ones((2, 2)))
    with pytest.raises(ValueError, match="camera names"):
        per_camera_depth_metrics(np.ones((2, 1, 1)), np.ones((2, 1, 1)), cameras=["A"])


def test_per_camera_and_exact_scene_aggregation():
    # camera A: one pixel, error 2 on g = 4 (abs rel 0.5); camera B: three pixels, exact
    pred = np.array([[[6.0, 1.0], [1.0, 1.0]], [[3.0, 3.0], [3.0, 1.0]]])
    gt = np.array([[[4.0, 0.0], [0.0, 0.0]], [[3.0, 3.0], [3.0, 0.0]]])
    per = per_camera_depth_metrics(pred, gt, ["A", "B"])
    assert per["A"].abs_rel == pytest.approx(0.5) and per["A"].count == 1
    assert per["B"].abs_rel == 0.0 and per["B"].delta1 == 1.0 and per["B"].count == 3

    frame1 = dict(zip("AB", per_camera_depth_sums(pred, gt)))
    frame2 = {"A": depth_error_sums(np.full((1, 3), 4.0), np.full((1, 3), 4.0)), "B": DepthErrorSums()}
    acc = SceneDepthAccumulator().extend([frame1, frame2])
    m = acc.metrics()
    # camera A over both frames: pixel errors (2 | 0, 0, 0) on g = 4: abs rel 0.5 / 4 (a mean of the per-frame
    # means would be (0.5 + 0) / 2 = 0.25)
    assert m["A"].count == 4 and m["A"].abs_rel == pytest.approx(0.125)
    assert m["A"].rmse == pytest.approx(math.sqrt(4 / 4))
    assert m["all"].count == 7 and m["all"].abs_rel == pytest.approx(0.5 / 7)
    assert m["all"].delta1 == pytest.approx(6 / 7)
    assert acc.frames == 2 and acc.worst_camera("abs_rel") == "A" and acc.worst_camera("delta1") == "A"
    with pytest.raises(ValueError, match="reserved"):
        acc.add({"all": DepthErrorSums()})


def test_cell_gt_depth_samples_the_frustum_pixels():
    h, w, ds = 128, 352, 16
    rows, cols = feature_cell_pixels((h, w), ds)
    gt = np.zeros((2, h, w), np.float32)
    gt[1, rows[3], cols[5]] = 7.5
    gt[0, rows[0] + 1, cols[0]] = 9.0  # off the frustum pixels: not sampled
    cells = cell_gt_depth(gt, ds)
    assert cells.shape == (2, h // ds, w // ds)
    assert cells[1, 3, 5] == 7.5 and np.count_nonzero(cells) == 1
