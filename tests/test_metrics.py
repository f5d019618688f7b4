"""Metrics: map IoU, motion IoU / VPQ on hand-built sequences, evaluation ranges, devkit wrapper."""
import json
import sys

import pytest
import torch

from beverse.config import MOTION_GRID, get_config
from beverse.metrics.detection import evaluate_nuscenes_detection, write_submission
from beverse.metrics.map_iou import IntersectionOverUnion, MapIoU
from beverse.metrics.motion import MotionMetrics, PanopticMetric, central_slice, evaluation_ranges, segment_iou


def test_map_iou_hand_masks_accumulate():
    pred = torch.tensor([[0, 1, 1, 2], [3, 3, 0, 0]])
    gt = torch.tensor([[0, 1, 2, 2], [3, 0, 0, 1]])
    m = MapIoU()
    m.update(pred[None], gt[None])
    # class 0: tp 2 (pix (0,0),(1,2)), fp 1 (1,3), fn 1 (1,1) -> 0.5; class 1: tp 1, fp 1, fn 1 -> 1/3
    # class 2: tp 1, fn 1 -> 1/2; class 3: tp 1, fp 1 -> 1/2
    out = m.compute()
    assert out["iou"] == pytest.approx([50.0, 100 / 3, 50.0, 50.0])
    assert out["miou"] == pytest.approx((100 / 3 + 50 + 50) / 3)
    # accumulation: a second perfect batch of class 1 only
    m.update(torch.ones(1, 2, 2, dtype=torch.long), torch.ones(1, 2, 2, dtype=torch.long))
    assert m.compute()["iou"][1] == pytest.approx(100 * 5 / 7)
    # a class absent from both -> 0
    iou = IntersectionOverUnion(3)
    iou.update(torch.zeros(4), torch.zeros(4))
    assert iou.compute().tolist() == [1.0, 0.0, 0.0]


def _seq(t_len, h, w, per_frame):
    x = torch.zeros(1, t_len, h, w, dtype=torch.long)
    for t, items in per_frame.items():
        for i, r0, r1, c0, c1 in items:
            x[0, t, r0:r1, c0:c1] = i
    return x


def test_vpq_perfect_match_with_different_ids():
    gt = _seq(3, 8, 8, {t: [(1, 0, 2, 0, 2), (2, 4, 6, 4, 7)] for t in range(3)})
    pred = gt.clone()
    pred[gt == 1], pred[gt == 2] = 7, 5  # any consistent relabelling is a perfect match
    pm = PanopticMetric()
    pm.update(pred, gt)
    assert pm.tp.tolist() == [3.0, 6.0] and pm.fp[1] == 0 and pm.fn[1] == 0
    r = pm.compute()
    assert float(r["pq"][1]) == pytest.approx(1.0) and float(r["pq"][0]) == pytest.approx(1.0)


def test_vpq_id_switch():
    gt = _seq(3, 6, 6, {t: [(1, 1, 3, 1, 3)] for t in range(3)})
    pred = gt.clone()
    pred[0, 1:][pred[0, 1:] == 1] = 2  # the prediction switches id at frame 1 and keeps it at frame 2
    pm = PanopticMetric()
    pm.update(pred, gt)
    # frame 0 TP; frame 1 the switch: one FP + one FN; frame 2 consistent with the updated mapping: TP
    assert (pm.tp[1], pm.fp[1], pm.fn[1]) == (2.0, 1.0, 1.0)
    assert float(pm.compute()["pq"][1]) == pytest.approx(2 / (2 + 0.5 + 0.5))
    # without the temporal rule every frame is a TP
    plain = PanopticMetric(temporally_consistent=False)
    plain.update(pred, gt)
    assert float(plain.compute()["pq"][1]) == pytest.approx(1.0)
    # the mapping does not leak across samples of a batch
    pm2 = PanopticMetric()
    pm2.update(torch.cat([gt, pred[:, 1:2].expand(1, 3, 6, 6)]), torch.cat([gt, gt]))
    assert pm2.fp[1] == 0 and pm2.tp[1] == 6


def test_vpq_false_positive_false_negative_and_partial_iou():
    h = w = 6
    gt = _seq(1, h, w, {0: [(1, 0, 2, 0, 2), (2, 4, 6, 4, 6)]})
    pred = _seq(1, h, w, {0: [(3, 0, 2, 0, 2), (4, 2, 3, 3, 5)]})  # gt 2 missed, pred 4 spurious
    pred[0, 0, 1, 1] = 0  # pred 3 covers 3 of gt 1's 4 pixels: IoU 0.75
    pm = PanopticMetric()
    pm.update(pred, gt)
    assert (pm.tp[1], pm.fp[1], pm.fn[1]) == (1.0, 1.0, 1.0)
    assert float(pm.compute()["pq"][1]) == pytest.approx(0.75 / 2)
    assert float(pm.compute()["sq"][1]) == pytest.approx(0.75) and float(pm.compute()["rq"][1]) == pytest.approx(0.5)
    # IoU 2/5 = 0.4 is not a match: 1 FP + 1 FN, PQ 0
    gt2 = _seq(1, h, w, {0: [(1, 0, 2, 0, 2)]})
    pred2 = _seq(1, h, w, {0: [(1, 0, 1, 0, 3)]})
    pm2 = PanopticMetric()
    pm2.update(pred2, gt2)
    assert (pm2.tp[1], pm2.fp[1], pm2.fn[1]) == (0.0, 1.0, 1.0) and float(pm2.compute()["pq"][1]) == 0.0
    # IoU exactly 1/2 does not match (FIERY's official float32 IoU, test below): 1 FP + 1 FN
    pm3 = PanopticMetric()
    pm3.update(_seq(1, h, w, {0: [(1, 0, 1, 0, 2)]}), gt2)
    assert (pm3.tp[1], pm3.fp[1], pm3.fn[1]) == (0.0, 1.0, 1.0) and float(pm3.compute()["pq"][1]) == 0.0


def test_segment_iou_is_the_official_float32_value():
    # in float32 the 1e-9 vanishes: (1 + 1e-9) / (2 + 1e-9) is exactly 0.5 (in float64 it is 0.50000000025)
    assert (1 + 1e-9) / (2 + 1e-9) > 0.5
    iou = segment_iou(torch.tensor([1, 2, 4, 3, 0, 0]), torch.tensor([2, 4, 8, 5, 3, 0]))
    assert iou.dtype == torch.float32
    assert iou.tolist() == [0.5, 0.5, 0.5, pytest.approx(0.6), pytest.approx(1e-9 / 3), 0.0]  # 0 / 3: eps / 3
    assert not bool((iou[:3] > 0.5).any())


@pytest.mark.parametrize("inter,gt_px,pred_px,matched", [
    (1, 2, 1, False),  # 1 / 2: a 2-cell car, the prediction covers one cell
    (2, 4, 2, False),  # 2 / 4
    (2, 2, 4, False),  # 2 / 4, the prediction twice the car
    (3, 4, 5, False),  # 3 / 6 = 1/2 with a partial overlap
    (3, 5, 3, True),  # 3 / 5 = 0.6
    (2, 3, 2, True),  # 2 / 3
])
def test_vpq_hand_made_ties(inter, gt_px, pred_px, matched):
    """One row of cells: the GT car on cells [0, gt_px), the prediction on [gt_px - inter, gt_px - inter + pred_px)
    (inter cells in common); IoU = inter / (gt_px + pred_px - inter)."""
    w = 12
    gt = torch.zeros(1, 1, 1, w, dtype=torch.long)
    gt[..., :gt_px] = 1
    pred = torch.zeros_like(gt)
    start = gt_px - inter
    pred[..., start:start + pred_px] = 5
    assert int(((gt > 0) & (pred > 0)).sum()) == inter
    pm = PanopticMetric()
    pm.update(pred, gt)
    iou = inter / (gt_px + pred_px - inter)
    if matched:
        assert (pm.tp[1], pm.fp[1], pm.fn[1]) == (1.0, 0.0, 0.0)
        assert float(pm.compute()["pq"][1]) == pytest.approx(iou, rel=1e-6)
    else:
        assert (pm.tp[1], pm.fp[1], pm.fn[1]) == (0.0, 1.0, 1.0) and float(pm.compute()["pq"][1]) == 0.0


def test_vpq_tie_on_the_background_segment():
    """The background ('stuff') segment follows the same rule: background IoU exactly 1/2 is not a match."""
    gt = torch.zeros(1, 1, 1, 4, dtype=torch.long)
    gt[..., 2:] = 1  # background 2 cells, car 2 cells
    pred = torch.full_like(gt, 3)
    pred[..., 0] = 0  # predicted background 1 cell (inside GT background): IoU 1 / 2; car: 2 / 3
    pm = PanopticMetric()
    pm.update(pred, gt)
    assert pm.tp.tolist() == [0.0, 1.0] and pm.fn[0] == 0  # no background TP; stuff is not counted as FN/FP
    assert float(pm.iou[1]) == pytest.approx(2 / 3, rel=1e-6)


def test_evaluation_ranges_from_grid():
    r = evaluation_ranges(MOTION_GRID)  # 200 px at 0.5 m
    assert list(r) == ["30x30", "100x100"]
    assert r["30x30"] == (slice(70, 130), slice(70, 130)) and r["100x100"] == (slice(0, 200), slice(0, 200))
    one_m = evaluation_ranges(MOTION_GRID.with_resolution(1.0))  # 100 px at 1 m
    assert one_m["30x30"] == (slice(35, 65), slice(35, 65))
    nano = evaluation_ranges(get_config("nano").head.motion.grid)  # 50 px at 2 m: 15 central cells from (50-15)//2
    assert nano["30x30"] == (slice(17, 32), slice(17, 32)) and nano["100x100"] == (slice(0, 50), slice(0, 50))
    assert central_slice(10, 1.0, 40.0) == slice(0, 10)


def test_motion_metrics_ranges_and_sample_mask():
    grid = MOTION_GRID.with_resolution(1.0)  # 100 x 100, crop rows/cols 35..64
    t_len = 2
    gt_inst = torch.zeros(2, t_len, 100, 100, dtype=torch.long)
    gt_inst[:, :, 40:44, 40:44] = 1  # inside the crop
    gt_inst[:, :, 5:9, 5:9] = 2  # outside the crop
    pred_inst = torch.zeros_like(gt_inst)
    pred_inst[:, :, 40:44, 40:44] = 1  # the far object is missed
    pred_inst[1] = 0  # sample 1 predicts nothing, but it is masked out below
    m = MotionMetrics(grid)
    m.update((pred_inst > 0).long()[:, :, None], (gt_inst > 0).long()[:, :, None], pred_inst, gt_inst,
             sample_valid=torch.tensor([True, False]))
    out = m.compute()
    assert out["30x30"]["iou"] == pytest.approx(100.0) and out["30x30"]["vpq"] == pytest.approx(100.0)
    # full range: IoU 16 / 32; VPQ 2 TP, 2 FN -> 2 / (2 + 1)
    assert out["100x100"]["iou"] == pytest.approx(50.0)
    assert out["100x100"]["vpq"] == pytest.approx(100 * 2 / 3)


def test_detection_wrapper_needs_devkit(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "nuscenes", None)  # simulate a missing devkit
    with pytest.raises(ImportError, match="nuscenes-devkit"):
        evaluate_nuscenes_detection(tmp_path / "r.json", tmp_path, tmp_path)


def test_write_submission(tmp_path):
    rec = {"sample_token": "a", "translation": [1.0, 2.0, 3.0], "size": [1.0, 1.0, 1.0],
           "rotation": [1.0, 0.0, 0.0, 0.0], "velocity": [0.0, 0.0], "detection_name": "car",
           "detection_score": 0.5, "attribute_name": "vehicle.parked"}
    path = write_submission({"a": [rec], "b": []}, tmp_path / "sub" / "results.json")
    data = json.loads(path.read_text())
    assert data["meta"]["use_camera"] is True and data["meta"]["use_lidar"] is False
    assert data["results"] == {"a": [rec], "b": []}
