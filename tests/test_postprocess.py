"""Post-processing: CenterPoint decoding, rotated IoU / NMS, circle NMS, frames, nuScenes records, motion ids."""
import math

import numpy as np
import pytest
import torch

from beverse.config import BEVGrid, DetHeadConfig
from beverse.postprocess.detection import (
    DetTestConfig, circle_nms, decode_detections, ego_to_lidar, nms_group, pose_matrix, rotate_nms,
    rotated_iou, rotation_matrix_to_quaternion, to_nuscenes_results,
)
from beverse.postprocess.motion import (
    find_instance_centres, group_pixels, instance_segmentation, instance_trajectories, make_consecutive,
    make_temporally_consistent, motion_postprocess,
)
from beverse.postprocess.semantic_map import semantic_indices

DET = DetHeadConfig()


def _empty_preds(cfg: DetHeadConfig):
    h, w = cfg.grid.shape
    preds = []
    for group in cfg.tasks:
        d = {k: torch.zeros(1, c, h, w) for k, c in [("reg", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2)]}
        d["rot"][:, 1] = 1.0  # yaw 0
        d["heatmap"] = torch.full((1, len(group), h, w), -20.0)
        preds.append(d)
    return preds


def _peak(pred, cls, row, col, logit=3.0, reg=(0.5, 0.5), height=0.0, log_dim=(0.0, 0.0, 0.0), yaw=0.0,
          vel=(0.0, 0.0)):
    pred["heatmap"][0, cls, row, col] = logit
    pred["reg"][0, :, row, col] = torch.tensor(reg)
    pred["height"][0, 0, row, col] = height
    pred["dim"][0, :, row, col] = torch.tensor(log_dim)
    pred["rot"][0, :, row, col] = torch.tensor([math.sin(yaw), math.cos(yaw)])
    pred["vel"][0, :, row, col] = torch.tensor(vel)


def test_decode_single_peak_spec_example():
    preds = _empty_preds(DET)
    _peak(preds[0], 0, 10, 20, height=1.0, log_dim=(math.log(4.0), math.log(2.0), math.log(1.5)), yaw=0.3,
          vel=(1.0, -0.5))
    (det,) = decode_detections(preds, DET)
    assert det.boxes.shape == (1, 9)
    x, y, z, sx, sy, sz, yaw, vx, vy = det.boxes[0].tolist()
    assert (x, y) == (pytest.approx(-34.8, abs=1e-4), pytest.approx(-42.8, abs=1e-4))
    assert z == pytest.approx(1.0 - 0.75, abs=1e-5)  # gravity -> bottom
    assert (sx, sy, sz) == (pytest.approx(4.0), pytest.approx(2.0), pytest.approx(1.5))
    assert yaw == pytest.approx(0.3, abs=1e-5) and (vx, vy) == (pytest.approx(1.0), pytest.approx(-0.5))
    assert float(det.scores[0]) == pytest.approx(1 / (1 + math.exp(-3.0)), rel=1e-5)
    assert det.labels.tolist() == [0]


def test_decode_labels_threshold_range_and_grid_generalisation():
    preds = _empty_preds(DET)
    _peak(preds[2], 1, 64, 64)  # trailer -> global id 4
    _peak(preds[5], 0, 30, 30)  # pedestrian -> global id 8
    _peak(preds[0], 0, 40, 40, logit=math.log(0.09 / 0.91))  # score 0.09 < 0.1: dropped
    _peak(preds[0], 0, 90, 90, height=10.5)  # gravity z > 10: outside post_center_range
    (det,) = decode_detections(preds, DET)
    assert sorted(det.labels.tolist()) == [4, 8]
    # non-square grid: x = (col + dx) * 0.5 - 10, y = (row + dy) * 0.25 - 5
    cfg = DetHeadConfig(grid=BEVGrid((-10.0, 10.0, 0.5), (-5.0, 5.0, 0.25)))  # H = 40, W = 40
    preds = _empty_preds(cfg)
    _peak(preds[3], 0, 7, 3, reg=(0.2, 0.6))
    (det,) = decode_detections(preds, cfg)
    assert det.labels.tolist() == [5]
    assert det.boxes[0, :2].tolist() == pytest.approx([3.2 * 0.5 - 10, 7.6 * 0.25 - 5], abs=1e-5)


def test_rotated_iou_known_values():
    unit = torch.tensor([[0.0, 0.0, 1.0, 1.0, 0.0]])
    rot45 = torch.tensor([[0.0, 0.0, 1.0, 1.0, math.pi / 4]])
    # octagon of area 2 (sqrt 2 - 1) -> IoU = 1 / sqrt 2
    assert float(rotated_iou(unit, rot45)) == pytest.approx(1 / math.sqrt(2), abs=1e-6)
    shifted = torch.tensor([[0.0, 0.0, 2.0, 2.0, 0.0], [1.0, 0.0, 2.0, 2.0, 0.0], [5.0, 5.0, 1.0, 1.0, 0.3]])
    iou = rotated_iou(shifted[:1], shifted)
    assert iou[0].tolist() == pytest.approx([1.0, 1 / 3, 0.0], abs=1e-6)
    # a 2 x 1 box equals a 1 x 2 box turned by 90 degrees
    a = torch.tensor([[3.0, -1.0, 2.0, 1.0, 0.4]])
    b = torch.tensor([[3.0, -1.0, 1.0, 2.0, 0.4 + math.pi / 2]])
    assert float(rotated_iou(a, b)) == pytest.approx(1.0, abs=1e-6)
    # corner-touching boxes: zero
    c = torch.tensor([[1.0, 1.0, 1.0, 1.0, 0.0]])
    assert float(rotated_iou(unit, c)) == pytest.approx(0.0, abs=1e-6)


def test_rotated_iou_clockwise_convention():
    # a 4 x 1 box with yaw 30 deg has its long edge along (cos, -sin); a probe box on that line overlaps,
    # one on the counter-clockwise line does not.
    yaw = math.radians(30)
    box = torch.tensor([[0.0, 0.0, 4.0, 1.0, yaw]])
    cw = torch.tensor([[1.5 * math.cos(yaw), -1.5 * math.sin(yaw), 0.5, 0.5, yaw]])
    ccw = torch.tensor([[1.5 * math.cos(yaw), 1.5 * math.sin(yaw), 0.5, 0.5, yaw]])
    assert float(rotated_iou(box, cw)) == pytest.approx(0.25 / 4.0, abs=1e-6)
    assert float(rotated_iou(box, ccw)) == 0.0


def test_rotated_iou_matches_shapely_on_random_boxes():
    shapely = pytest.importorskip("shapely.geometry")
    gen = torch.Generator().manual_seed(0)
    a = torch.cat([torch.rand(40, 2, generator=gen) * 3, torch.rand(40, 2, generator=gen) * 3 + 0.2,
                   torch.rand(40, 1, generator=gen) * 6.3], 1)
    b = torch.cat([torch.rand(40, 2, generator=gen) * 3, torch.rand(40, 2, generator=gen) * 3 + 0.2,
                   torch.rand(40, 1, generator=gen) * 6.3], 1)

    def poly(box):
        x, y, sx, sy, r = box.tolist()
        ux, uy = np.array([math.cos(r), -math.sin(r)]), np.array([math.sin(r), math.cos(r)])
        pts = [np.array([x, y]) + i * sx / 2 * ux + j * sy / 2 * uy for i, j in [(-1, -1), (1, -1), (1, 1), (-1, 1)]]
        return shapely.Polygon(pts)

    ours = rotated_iou(a, b)
    for i in range(40):
        for j in range(40):
            pa, pb = poly(a[i]), poly(b[j])
            inter = pa.intersection(pb).area
            ref = inter / (pa.area + pb.area - inter)
            assert float(ours[i, j]) == pytest.approx(ref, abs=1e-5)


def test_rotate_nms_greedy_threshold():
    bev = torch.tensor([[0.0, 0.0, 2.0, 2.0, 0.0], [1.0, 0.0, 2.0, 2.0, 0.0], [10.0, 0.0, 2.0, 2.0, 0.0],
                        [0.0, 0.0, 1.0, 1.0, math.pi / 4]])
    scores = torch.tensor([0.9, 0.8, 0.7, 0.95])
    # box 3 (top score, a diamond inside box 0): IoU(3, 0) = 1/4 > 0.2 suppresses box 0;
    # box 1 holds half of the diamond: IoU(3, 1) = 0.5 / 4.5 = 0.11 -> kept; IoU(0, 1) = 1/3
    assert rotate_nms(bev, scores, 0.2).tolist() == [3, 1, 2]
    assert rotate_nms(bev, scores, 0.5).tolist() == [3, 0, 1, 2]
    assert rotate_nms(bev, scores, 0.5, post_max_size=2).tolist() == [3, 0]
    assert rotate_nms(bev, scores, 0.5, pre_max_size=1).tolist() == [3]


def _greedy_rotate_nms_reference(bev, scores, thr):
    """The textbook loop: walk by score, keep a box unless a kept box overlaps it by IoU > thr."""
    order = torch.argsort(scores, descending=True, stable=True).tolist()
    keep: list[int] = []
    for i in order:
        if all(float(rotated_iou(bev[i:i + 1], bev[k:k + 1])[0, 0]) <= thr for k in keep):
            keep.append(i)
    return keep


def _greedy_circle_nms_reference(centres, scores, sq):
    order = torch.argsort(scores, descending=True, stable=True).tolist()
    keep: list[int] = []
    for i in order:
        if all(float(((centres[i] - centres[k]) ** 2).sum()) > sq for k in keep):
            keep.append(i)
    return keep


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nms_equals_the_textbook_greedy_loop_on_crowded_random_boxes(seed):
    g = torch.Generator().manual_seed(seed)
    n = 60  # crowded: centres in 14 x 14 m, sizes 0.5-6 m, so many pairs overlap and chains of suppression form
    bev = torch.cat([torch.rand(n, 2, generator=g) * 14, 0.5 + torch.rand(n, 2, generator=g) * 5.5,
                     (torch.rand(n, 1, generator=g) - 0.5) * 2 * math.pi], 1)
    scores = torch.rand(n, generator=g)
    for thr in (0.0, 0.2, 0.5):
        ours = rotate_nms(bev, scores, thr).tolist()
        assert ours == _greedy_rotate_nms_reference(bev, scores, thr)
        assert 0 < len(ours) < n
    for sq in (1.0, 4.0):
        assert circle_nms(bev[:, :2], scores, sq).tolist() == _greedy_circle_nms_reference(bev[:, :2], scores, sq)


def test_circle_nms_squared_distance_inclusive():
    centres = torch.tensor([[0.0, 0.0], [0.9, 0.0], [1.0, 0.0], [1.5, 0.0], [0.0, -1.2]])
    scores = torch.tensor([0.9, 0.8, 0.85, 0.7, 0.6])
    # 0.81 <= 1 and 1.0 <= 1 are suppressed; 2.25 and 1.44 are not
    assert circle_nms(centres, scores, 1.0).tolist() == [0, 3, 4]
    assert circle_nms(centres, scores, 1.0, post_max_size=2).tolist() == [0, 3]


def test_scale_nms_factors_per_class():
    test = DetTestConfig()
    # two 0.6 m pedestrians 0.5 m apart: raw IoU 0.09, with factor 4.5 -> 2.7 m boxes, IoU 5.94 / 8.64 = 0.6875 > 0.5
    boxes = torch.tensor([[0.0, 0.0, 0.0, 0.6, 0.6, 1.7, 0.0, 0.0, 0.0], [0.5, 0.0, 0.0, 0.6, 0.6, 1.7, 0.0, 0.0, 0.0]])
    scores = torch.tensor([0.9, 0.8])
    keep = nms_group(boxes, scores, torch.tensor([0, 0]), 5, DET.grid, test)
    assert keep.tolist() == [0]
    # group 3 (barrier) uses circle NMS with radius 1: 0.25 m^2 <= 1 -> suppressed
    assert nms_group(boxes, scores, torch.tensor([0, 0]), 3, DET.grid, test).tolist() == [0]
    # car group (factor 1): IoU 0.09 <= 0.2 -> both kept, sizes untouched
    assert nms_group(boxes, scores, torch.tensor([0, 0]), 0, DET.grid, test).tolist() == [0, 1]
    # bus / trailer factors 0.4 / 0.55: 10 m long buses 4 m apart overlap 0.6 raw, 0 after scaling x0.4
    buses = torch.tensor([[0.0, 0.0, 0.0, 10.0, 3.0, 3.0, 0.0, 0.0, 0.0], [4.0, 0.0, 0.0, 10.0, 3.0, 3.0, 0.0, 0.0, 0.0]])
    assert nms_group(buses, scores, torch.tensor([0, 0]), 2, DET.grid, test).tolist() == [0, 1]
    assert nms_group(buses, scores, torch.tensor([0, 0]), 0, DET.grid, test).tolist() == [0]


def test_decode_detections_applies_group_nms():
    preds = _empty_preds(DET)
    log_d = (math.log(4.0), math.log(2.0), math.log(1.5))
    _peak(preds[0], 0, 64, 64, logit=3.0, log_dim=log_d)  # car at (0.4, 0.4)
    _peak(preds[0], 0, 64, 65, logit=2.0, log_dim=log_d)  # 0.8 m further: IoU 3.2*2/(16-6.4)=0.67 -> suppressed
    _peak(preds[0], 0, 64, 80, logit=1.0, log_dim=log_d)
    (det,) = decode_detections(preds, DET)
    assert det.boxes[:, 0].tolist() == pytest.approx([0.4, 13.2], abs=1e-4)


def test_ego_to_lidar_rotation_translation_velocity():
    r = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # p_ego = R p_lidar + t
    t = torch.tensor([1.0, 2.0, 0.5])
    boxes = torch.tensor([[1.0, 3.0, 0.5, 4.0, 2.0, 1.5, 0.0, 1.0, 0.0]])
    out = ego_to_lidar(boxes, r, t)
    assert out[0, :3].tolist() == pytest.approx([1.0, 0.0, 0.0], abs=1e-6)
    assert float(out[0, 6]) == pytest.approx(math.pi / 2)
    assert out[0, 7:9].tolist() == pytest.approx([0.0, -1.0], abs=1e-6)
    assert out[0, 3:6].tolist() == [4.0, 2.0, 1.5]


def test_quaternions():
    m = pose_matrix((math.cos(0.35), 0.0, 0.0, math.sin(0.35)), (1, 2, 3))  # 0.7 rad about z
    assert m[:2, :2].ravel().tolist() == pytest.approx([math.cos(0.7), -math.sin(0.7), math.sin(0.7), math.cos(0.7)])
    assert m[:3, 3].tolist() == [1.0, 2.0, 3.0]
    q = rotation_matrix_to_quaternion(m[None, :3, :3])[0]
    assert q.tolist() == pytest.approx([math.cos(0.35), 0.0, 0.0, math.sin(0.35)])
    q180 = rotation_matrix_to_quaternion(np.diag([1.0, -1.0, -1.0])[None])[0]  # 180 deg about x
    assert np.abs(q180).tolist() == pytest.approx([0.0, 1.0, 0.0, 0.0])


def test_to_nuscenes_results_frames_range_and_attributes():
    lidar2ego = pose_matrix((1, 0, 0, 0), (0.0, 0.0, 1.8))
    ego2global = pose_matrix((math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)), (100.0, 200.0, 0.0))  # +90 deg z
    boxes = torch.tensor([
        [10.0, 0.0, -1.0, 2.0, 4.0, 1.5, -math.pi / 2, 1.0, 0.0],  # car, moving; yaw_nus = 0
        [0.0, 35.0, -1.0, 0.3, 0.3, 1.0, 0.0, 0.0, 0.0],  # traffic cone at 35 m > 30 m: dropped
        [0.0, -39.0, -1.0, 0.6, 0.6, 1.7, 0.0, 0.1, 0.0],  # pedestrian, 0.1 m/s: standing
        [5.0, 5.0, -1.0, 3.0, 10.0, 3.0, 0.0, 0.0, 0.0],  # bus stopped
        [5.0, -5.0, -1.0, 0.6, 1.7, 1.2, 0.0, 0.0, 0.5],  # bicycle moving -> with_rider
        [-5.0, -5.0, -1.0, 0.5, 2.0, 1.0, 0.0, 0.0, 0.0],  # barrier -> ''
    ])
    labels = torch.tensor([0, 9, 8, 3, 7, 5])
    scores = torch.linspace(0.9, 0.4, 6)
    recs = to_nuscenes_results(boxes, scores, labels, "tok", lidar2ego, ego2global)
    assert [r["detection_name"] for r in recs] == ["car", "pedestrian", "bus", "bicycle", "barrier"]
    car = recs[0]
    # gravity centre in LiDAR (10, 0, -0.25) -> ego (10, 0, 1.55) -> global: rotate +90 deg, translate
    assert car["translation"] == pytest.approx([100.0, 210.0, 1.55])
    assert car["size"] == pytest.approx([2.0, 4.0, 1.5])
    assert car["rotation"] == pytest.approx([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)], abs=1e-6)
    assert car["velocity"] == pytest.approx([0.0, 1.0], abs=1e-6)
    assert car["sample_token"] == "tok" and car["detection_score"] == pytest.approx(0.9)
    assert [r["attribute_name"] for r in recs] == ["vehicle.moving", "pedestrian.standing", "vehicle.stopped",
                                                   "cycle.with_rider", ""]


def test_semantic_argmax():
    logits = torch.zeros(1, 4, 1, 3)
    logits[0, 2, 0, 0] = 1.0
    logits[0, 3, 0, 2] = 0.5
    assert semantic_indices(logits).tolist() == [[[2, 0, 3]]]


# ----------------------------------------------------------------------------------------------------------------
# Motion
# ----------------------------------------------------------------------------------------------------------------
def test_find_instance_centres_threshold_nms_and_raster_cap():
    c = torch.zeros(8, 8)
    c[1, 1], c[1, 2] = 0.9, 0.5  # 0.5 is not a local max
    c[5, 6] = 0.1  # not above threshold
    c[6, 2] = 0.3
    assert find_instance_centres(c).tolist() == [[1, 1], [6, 2]]
    # 150 isolated peaks with increasing score: the first 100 in raster order are kept, not the best 100
    big = torch.zeros(30, 30)
    peaks = [(r, col) for r in range(0, 30, 2) for col in range(0, 30, 3)][:150]
    for k, (r, col) in enumerate(peaks):
        big[r, col] = 0.2 + 0.005 * k
    got = find_instance_centres(big)
    assert got.shape == (100, 2) and got.tolist() == [list(p) for p in peaks[:100]]


def test_group_pixels_and_instance_segmentation():
    h, w = 6, 8
    fg = torch.zeros(1, h, w, dtype=torch.bool)
    fg[0, 1:3, 1:3] = True
    fg[0, 3:5, 5:8] = True
    centre = torch.zeros(1, h, w)
    centre[0, 1, 1], centre[0, 4, 6] = 0.9, 0.8
    grid_r = torch.arange(h).view(h, 1).expand(h, w).float()
    grid_c = torch.arange(w).view(1, w).expand(h, w).float()
    offset = torch.zeros(1, 2, h, w)
    left = grid_c < 4
    offset[0, 0] = torch.where(left, 1 - grid_r, 4 - grid_r)
    offset[0, 1] = torch.where(left, 1 - grid_c, 6 - grid_c)
    ids = group_pixels(torch.tensor([[1, 1], [4, 6]]), offset[0])
    assert (ids[left] == 1).all() and (ids[~left] == 2).all()
    inst = instance_segmentation(fg, centre, offset)
    expected = torch.zeros(h, w, dtype=torch.long)
    expected[1:3, 1:3] = 1
    expected[3:5, 5:8] = 2
    assert torch.equal(inst[0], expected)
    # no centre -> all background
    assert instance_segmentation(fg, torch.zeros(1, h, w), offset).sum() == 0
    assert make_consecutive(torch.tensor([[0, 5, 5], [9, 0, 2]])).tolist() == [[0, 2, 2], [3, 0, 1]]


def _square(t_len, h, w, per_frame):
    """Instance maps [T, H, W] from {t: [(id, row0, col0, size), ...]}."""
    x = torch.zeros(t_len, h, w, dtype=torch.long)
    for t, items in per_frame.items():
        for i, r, c, s in items:
            x[t, r:r + s, c:c + s] = i
    return x


def test_hungarian_consistency_moving_square():
    t_len, h, w = 5, 12, 20
    # A moves 2 px right per frame, B is static; raw ids swap between frames (raw ids are per-frame).
    raw = _square(t_len, h, w, {
        0: [(1, 2, 2, 3), (2, 8, 10, 3)],
        1: [(2, 2, 4, 3), (1, 8, 10, 3)],
        2: [(1, 2, 6, 3), (2, 8, 10, 3), (3, 0, 0, 2)],  # a new object appears
        3: [(1, 2, 8, 3), (2, 8, 10, 3), (3, 0, 0, 2)],
        4: [(1, 2, 14, 3), (2, 8, 10, 3)],  # A jumps 6 px: beyond the 3 px gate -> fresh id
    })
    flow = torch.zeros(t_len, 2, h, w)
    flow[:, 1, 2:5, :] = 2.0  # A's rows move +2 cols per frame (B and the new object are static)
    out = make_temporally_consistent(raw, flow)
    a_id = [int(out[t, 3, c]) for t, c in zip(range(4), (3, 5, 7, 9))]
    assert a_id == [1, 1, 1, 1]
    assert all(int(out[t, 9, 11]) == 2 for t in range(5))
    assert int(out[2, 0, 0]) == 3 and int(out[3, 0, 0]) == 3
    assert int(out[4, 3, 15]) == 4  # running max was 3
    tracks = instance_trajectories(out)
    assert tracks[1].tolist() == [[3.0, 3.0], [5.0, 3.0], [7.0, 3.0], [9.0, 3.0]]  # (col, row)
    assert tracks[2].shape == (5, 2)


def test_hungarian_empty_frame_quirk():
    raw = _square(3, 6, 6, {0: [(1, 0, 0, 2), (2, 3, 3, 2)], 2: [(1, 3, 3, 2)]})
    out = make_temporally_consistent(raw, torch.zeros(3, 2, 6, 6))
    # frame 1 is empty: frame 2 keeps raw id 1 although it is the object that had id 2 [docs/QUIRKS.md #11]
    assert int(out[2, 3, 3]) == 1 and int(out[1].max()) == 0


def test_motion_postprocess_end_to_end():
    b, t_len, h, w = 1, 2, 8, 8
    seg = torch.zeros(b, t_len, 2, h, w)
    seg[:, :, 1] = -5.0
    seg[0, 0, 1, 2:4, 2:4] = 5.0
    seg[0, 1, 1, 2:4, 3:5] = 5.0
    centre = torch.full((b, t_len, 1, h, w), -5.0)
    centre[0, 0, 0, 2, 2] = 3.0
    centre[0, 1, 0, 2, 3] = 3.0
    offset = torch.zeros(b, t_len, 2, h, w)
    flow = torch.zeros(b, t_len, 2, h, w)
    flow[0, 0, 1] = 1.0
    out_seg, inst = motion_postprocess({"segmentation": seg, "instance_center": centre, "instance_offset": offset,
                                        "instance_flow": flow})
    assert out_seg.shape == (1, 2, 1, 8, 8) and inst.shape == (1, 2, 8, 8)
    assert inst[0, 0, 2:4, 2:4].eq(1).all() and inst[0, 1, 2:4, 3:5].eq(1).all()
    assert inst.sum() == 8


def test_iou_upper_bound_is_an_upper_bound_and_tight_for_aligned_boxes():
    """The NMS pair filter: bound >= exact rotated IoU for every pair (random boxes, all yaws), == IoU for
    axis-aligned boxes (their bounding boxes are themselves), 0 for disjoint boxes."""
    from beverse.postprocess.detection import iou_upper_bound, rotated_iou

    g = torch.Generator().manual_seed(7)
    n = 120
    bev = torch.cat([torch.rand(n, 2, generator=g) * 12, 0.3 + torch.rand(n, 2, generator=g) * 5,
                     (torch.rand(n, 1, generator=g) - 0.5) * 2 * math.pi], 1)
    exact = rotated_iou(bev, bev).double()
    bound = iou_upper_bound(bev)
    assert (exact > 0.05).sum() > 200  # enough overlapping pairs for the check to mean something
    assert bool((bound >= exact - 1e-6).all())
    aligned = bev.clone()
    aligned[:, 4] = 0.0
    assert torch.allclose(iou_upper_bound(aligned), rotated_iou(aligned, aligned).double(), atol=1e-6)
    far = torch.tensor([[0.0, 0.0, 2.0, 1.0, 0.3], [10.0, 0.0, 2.0, 1.0, 0.0]])
    assert float(iou_upper_bound(far)[0, 1]) == 0.0
