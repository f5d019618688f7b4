"""Display-only duplicate removal (beverse.postprocess.display): hand-made boxes; the official eval path is
unchanged (the same boxes survive beverse.postprocess.detection.decode_detections)."""
import math

import pytest
import torch

from beverse.config import CLASS_NAMES, BEVGrid, DetHeadConfig
from beverse.postprocess.detection import Detections, decode_detections
from beverse.postprocess.display import DISPLAY_DEDUP_OFF, DisplayDedupConfig, dedupe_for_display

CAR, TRUCK, BARRIER = CLASS_NAMES.index("car"), CLASS_NAMES.index("truck"), CLASS_NAMES.index("barrier")
ON = DisplayDedupConfig(enabled=True)
ALONG_X = -math.pi / 2  # clockwise yaw: y_size (length) along +x


def _box(x, y, w, l, yaw=ALONG_X):
    return [x, y, 0.0, w, l, 1.5, yaw, 0.0, 0.0]


def _dets(rows, scores, labels):
    return Detections(torch.tensor(rows, dtype=torch.float32), torch.tensor(scores), torch.tensor(labels))


def test_off_returns_the_input_unchanged():
    d = _dets([_box(0, 0, 2, 4.6), _box(0, 1.6, 2, 4.6)], [0.5, 0.4], [CAR, CAR])
    assert dedupe_for_display(d, DISPLAY_DEDUP_OFF) is d


def test_neighbouring_cell_peaks_of_one_car_become_one_box():
    # 1.6 m apart sideways: BEV IoU = 0.4 * 4.6 / (2 * 2 * 4.6 - 0.4 * 4.6) = 0.111 (> 0.1) and same class < 1.7 m
    d = _dets([_box(10, 1.6, 2, 4.6), _box(10, 0, 2, 4.6)], [0.4, 0.5], [CAR, CAR])
    out = dedupe_for_display(d, ON)
    assert out.scores.tolist() == pytest.approx([0.5])
    assert out.boxes[0, 1].item() == 0.0


def test_same_class_close_centres_without_overlap():
    # two barrier peaks 1.6 m apart along a 0.5 m wide barrier line: no overlap, same class, closer than 1.7 m
    d = _dets([_box(5, 0, 2.5, 0.5, 0.0), _box(5, 1.6, 2.5, 0.5, 0.0)], [0.6, 0.3], [BARRIER, BARRIER])
    assert dedupe_for_display(d, ON).scores.tolist() == pytest.approx([0.6])
    # 1.8 m apart: two barriers
    d = _dets([_box(5, 0, 2.5, 0.5, 0.0), _box(5, 1.8, 2.5, 0.5, 0.0)], [0.6, 0.3], [BARRIER, BARRIER])
    assert len(dedupe_for_display(d, ON).scores) == 2


def test_cross_group_pair_on_one_object_keeps_the_higher_score():
    d = _dets([_box(20, 5, 2, 4.6), _box(20.3, 5, 2.4, 6.0)], [0.35, 0.45], [CAR, TRUCK])
    out = dedupe_for_display(d, ON)
    assert out.labels.tolist() == [TRUCK] and out.scores.tolist() == pytest.approx([0.45])


def test_distinct_neighbours_are_kept():
    # two cars parked nose to tail 5.5 m apart (IoU 0) and one in the next lane 3.5 m over (IoU 0)
    d = _dets([_box(0, 5, 2, 4.6), _box(5.5, 5, 2, 4.6), _box(0, 8.5, 2, 4.6)], [0.5, 0.4, 0.3], [CAR] * 3)
    out = dedupe_for_display(d, ON)
    assert out.scores.tolist() == pytest.approx([0.5, 0.4, 0.3])


def test_official_decoding_keeps_the_neighbouring_cell_duplicate():
    """The official post-processing (eval) is untouched: two car peaks in neighbouring 1.6 m cells both survive
    per-group rotate NMS (IoU 0.11 < 0.2); the display clean-up merges them."""
    grid = BEVGrid((-51.2, 51.2, 1.6), (-51.2, 51.2, 1.6), (-10.0, 10.0, 20.0))
    cfg = DetHeadConfig(grid=grid)
    h, w = grid.shape
    preds = []
    for group in cfg.tasks:
        p = {k: torch.zeros(1, c, h, w) for k, c in [("reg", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2)]}
        p["heatmap"] = torch.full((1, len(group), h, w), -20.0)
        preds.append(p)
    car = preds[0]
    for row, logit in ((40, 1.0), (41, 0.5)):  # same column, neighbouring rows: centres 1.6 m apart in y
        car["heatmap"][0, 0, row, 40] = logit
        car["reg"][0, :, row, 40] = 0.5
        car["dim"][0, :, row, 40] = torch.tensor([math.log(2.0), math.log(4.6), math.log(1.5)])
        car["rot"][0, :, row, 40] = torch.tensor([math.sin(ALONG_X), math.cos(ALONG_X)])
    det = decode_detections(preds, cfg)[0]
    assert len(det.scores) == 2
    out = dedupe_for_display(det, ON)
    assert len(out.scores) == 1 and abs(out.scores.item() - torch.sigmoid(torch.tensor(1.0)).item()) < 1e-6
