"""CenterPoint decoding and post-processing of the detection head (docs/PAPER_TO_CODE.md §8.1), ego -> LiDAR conversion and the
nuScenes submission format.

Frames: decoded boxes are 9-vectors (x, y, z_bottom, x_size, y_size, z_size, yaw, vx, vy) in the ego frame
(clockwise-yaw mmdet3d 0.17 convention, docs/PAPER_TO_CODE.md §2); :func:`ego_to_lidar` moves them to the LiDAR frame and
:func:`to_nuscenes_results` to nuScenes global records.

Rotated BEV IoU: exact convex-polygon intersection, vectorised over box pairs. The intersection of two convex
quadrilaterals is the convex polygon whose vertices are the corners of each box inside the other plus the edge-edge
crossings; those (at most 24) candidates are ordered by angle around their mean and the shoelace formula gives the
area. BEV box = (x, y, x_size, y_size, yaw): +-x_size/2 along (cos yaw, -sin yaw), +-y_size/2 along (sin yaw, cos yaw).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import torch

from beverse.config import CLASS_NAMES, BEVGrid, DetHeadConfig

__all__ = [
    "DetTestConfig",
    "Detections",
    "bev_box_corners",
    "rotated_intersection_pairs",
    "rotated_iou_pairs",
    "rotated_iou",
    "rotate_nms",
    "circle_nms",
    "post_center_range",
    "topk_heatmap",
    "decode_group",
    "nms_group",
    "decode_detections",
    "ego_to_lidar",
    "pose_matrix",
    "rotation_matrix_to_quaternion",
    "nuscenes_attribute",
    "to_nuscenes_results",
    "CLASS_RANGE",
]

# ---------------------------------------------------------------------------------------------------------------
# Rotated BEV IoU
# ---------------------------------------------------------------------------------------------------------------
_INSIDE_TOL = 1e-6
_PARALLEL_TOL = 1e-12


def bev_box_corners(boxes: torch.Tensor) -> torch.Tensor:
    """Corners ``[..., 4, 2]`` (cyclic order) of BEV boxes ``[..., 5]`` = (x, y, x_size, y_size, yaw)."""
    c, s = torch.cos(boxes[..., 4]), torch.sin(boxes[..., 4])
    ux = torch.stack([c, -s], -1)  # x_size direction
    uy = torch.stack([s, c], -1)  # y_size direction
    hx = (boxes[..., 2] / 2)[..., None, None]
    hy = (boxes[..., 3] / 2)[..., None, None]
    signs = boxes.new_tensor([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])  # [4, 2]
    offsets = signs[..., 0:1] * hx * ux[..., None, :] + signs[..., 1:2] * hy * uy[..., None, :]
    return boxes[..., None, :2] + offsets


def _inside(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """``points [P, K, 2]`` inside ``boxes [P, 5]`` (boundary included) -> ``[P, K]`` bool."""
    c, s = torch.cos(boxes[:, 4]), torch.sin(boxes[:, 4])
    d = points - boxes[:, None, :2]
    lx = d[..., 0] * c[:, None] - d[..., 1] * s[:, None]
    ly = d[..., 0] * s[:, None] + d[..., 1] * c[:, None]
    return (lx.abs() <= boxes[:, None, 2] / 2 + _INSIDE_TOL) & (ly.abs() <= boxes[:, None, 3] / 2 + _INSIDE_TOL)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _edge_crossings(ca: torch.Tensor, cb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Crossings of the 4 edges of ``ca [P, 4, 2]`` with those of ``cb`` -> points ``[P, 16, 2]``, valid ``[P, 16]``."""
    a1, a2 = ca, ca.roll(-1, dims=1)
    b1, b2 = cb, cb.roll(-1, dims=1)
    r = (a2 - a1)[:, :, None, :]  # [P, 4, 1, 2]
    s = (b2 - b1)[:, None, :, :]  # [P, 1, 4, 2]
    q = b1[:, None, :, :] - a1[:, :, None, :]  # [P, 4, 4, 2]
    denom = _cross(r, s)  # [P, 4, 4]
    ok = denom.abs() > _PARALLEL_TOL
    safe = torch.where(ok, denom, torch.ones_like(denom))
    t = _cross(q, s) / safe
    u = _cross(q, r) / safe
    ok = ok & (t >= -_INSIDE_TOL) & (t <= 1 + _INSIDE_TOL) & (u >= -_INSIDE_TOL) & (u <= 1 + _INSIDE_TOL)
    pts = a1[:, :, None, :] + t[..., None] * r
    return pts.reshape(ca.shape[0], 16, 2), ok.reshape(ca.shape[0], 16)


def _convex_area(points: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Area of the convex hull-ordered polygon of the valid ``points [P, K, 2]`` (assumed convex position)."""
    n_valid = valid.sum(1)
    w = valid.to(points.dtype)
    centre = (points * w[..., None]).sum(1) / n_valid.clamp(min=1)[:, None].to(points.dtype)
    d = points - centre[:, None, :]
    angle = torch.atan2(d[..., 1], d[..., 0])
    angle = torch.where(valid, angle, torch.full_like(angle, 10.0))  # invalid points sort last
    order = angle.argsort(dim=1)
    sorted_pts = points.gather(1, order[..., None].expand(-1, -1, 2))
    # Pad the tail with the last valid point: repeated points add zero area to the shoelace sum.
    k = points.shape[1]
    idx = torch.minimum(torch.arange(k, device=points.device)[None, :], (n_valid - 1).clamp(min=0)[:, None])
    sorted_pts = sorted_pts.gather(1, idx[..., None].expand(-1, -1, 2))
    area = 0.5 * _cross(sorted_pts, sorted_pts.roll(-1, dims=1)).sum(1).abs()
    return torch.where(n_valid >= 3, area, torch.zeros_like(area))


def rotated_intersection_pairs(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Intersection areas of paired BEV boxes ``a [P, 5]``, ``b [P, 5]`` -> ``[P]`` float64 (square metres)."""
    a64, b64 = a.to(torch.float64), b.to(torch.float64)
    ca, cb = bev_box_corners(a64), bev_box_corners(b64)
    cross_pts, cross_ok = _edge_crossings(ca, cb)
    pts = torch.cat([ca, cb, cross_pts], 1)
    ok = torch.cat([_inside(ca, b64), _inside(cb, a64), cross_ok], 1)
    return _convex_area(pts, ok)


def rotated_iou_pairs(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of paired BEV boxes ``a [P, 5]``, ``b [P, 5]`` -> ``[P]`` (computed in float64)."""
    a64, b64 = a.to(torch.float64), b.to(torch.float64)
    inter = rotated_intersection_pairs(a64, b64)
    area_a = a64[:, 2] * a64[:, 3]
    area_b = b64[:, 2] * b64[:, 3]
    union = (area_a + area_b - inter).clamp(min=1e-8)
    return (inter / union).to(a.dtype)


def rotated_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """All-pairs IoU of BEV boxes ``a [N, 5]`` and ``b [M, 5]`` -> ``[N, M]``."""
    n, m = a.shape[0], b.shape[0]
    if n == 0 or m == 0:
        return a.new_zeros(n, m)
    pa = a[:, None, :].expand(n, m, 5).reshape(-1, 5)
    pb = b[None, :, :].expand(n, m, 5).reshape(-1, 5)
    return rotated_iou_pairs(pa, pb).reshape(n, m)


# ---------------------------------------------------------------------------------------------------------------
# NMS
# ---------------------------------------------------------------------------------------------------------------
def pairwise_sq_dist(pts: torch.Tensor) -> torch.Tensor:
    """``pts [N, 2] -> [N, N]`` squared distances ``dx * dx + dy * dy`` (the same sum, in the same order, as
    ``((p_i - p_j) ** 2).sum(-1)``, without a reduction over a size-2 dimension, which is ~4x slower on CPU)."""
    dx = pts[:, None, 0] - pts[None, :, 0]
    dy = pts[:, None, 1] - pts[None, :, 1]
    return dx * dx + dy * dy


def greedy_keep(suppresses: np.ndarray, max_keep: int | None = None) -> list[int]:
    """The greedy NMS walk over boxes already in score order: box i is kept unless an earlier kept box suppresses it
    (``suppresses [N, N]`` bool, row = the suppressing box, only i < j used); stops after ``max_keep`` kept boxes.
    Returns the kept positions in order."""
    suppressed = np.zeros(suppresses.shape[0], dtype=bool)
    keep: list[int] = []
    for i in range(suppresses.shape[0]):
        if suppressed[i]:
            continue
        keep.append(i)
        if max_keep is not None and len(keep) >= max_keep:
            break
        suppressed |= suppresses[i]
    return keep


def iou_upper_bound(bev: torch.Tensor) -> torch.Tensor:
    """``bev [N, 5]`` (x, y, x_size, y_size, yaw) -> ``[N, N]`` float64 upper bound of the pairwise rotated IoU:
    ``U / (A + B - U)`` with ``U = min(A, B, overlap area of the axis-aligned bounding boxes)`` (0 for disjoint
    boxes). A cheap filter: pairs with a bound at or below the NMS threshold need no exact IoU."""
    b = bev.to(torch.float64)
    c, s = torch.cos(b[:, 4]).abs(), torch.sin(b[:, 4]).abs()
    hx, hy = b[:, 2] / 2, b[:, 3] / 2
    ex, ey = c * hx + s * hy, s * hx + c * hy  # half extents of the axis-aligned bounding box
    x, y = b[:, 0], b[:, 1]
    wx = (torch.minimum((x + ex)[:, None], (x + ex)[None, :])
          - torch.maximum((x - ex)[:, None], (x - ex)[None, :])).clamp(min=0)
    wy = (torch.minimum((y + ey)[:, None], (y + ey)[None, :])
          - torch.maximum((y - ey)[:, None], (y - ey)[None, :])).clamp(min=0)
    area = b[:, 2] * b[:, 3]
    bound = torch.minimum(wx * wy, torch.minimum(area[:, None], area[None, :]))
    return bound / (area[:, None] + area[None, :] - bound).clamp(min=1e-8)


def rotated_overlaps(cand: torch.Tensor, iou_threshold: float) -> np.ndarray:
    """``cand [N, 5]`` BEV boxes -> ``[N, N]`` bool, True at (i, j), i < j, where their rotated IoU > ``iou_threshold``.

    Exact IoU only for the pairs that can exceed the threshold: IoU = I / (A + B - I) grows with the intersection I,
    and I is at most min(A, B, area of the overlap of the two boxes' axis-aligned bounding boxes); a pair whose bound
    is <= the threshold cannot exceed it (disjoint boxes have bound 0)."""
    n = cand.shape[0]
    near = torch.triu(iou_upper_bound(cand) > iou_threshold * (1 - 1e-6) - 1e-12, diagonal=1)
    ii, jj = torch.nonzero(near, as_tuple=True)
    over = np.zeros((n, n), dtype=bool)
    if ii.numel():
        hit = (rotated_iou_pairs(cand[ii], cand[jj]) > iou_threshold).cpu().numpy()
        over[ii.cpu().numpy()[hit], jj.cpu().numpy()[hit]] = True
    return over


def rotate_nms(bev: torch.Tensor, scores: torch.Tensor, iou_threshold: float, pre_max_size: int | None = None,
               post_max_size: int | None = None) -> torch.Tensor:
    """Greedy NMS on rotated BEV boxes ``bev [N, 5]`` (x, y, x_size, y_size, yaw).

    Boxes are sorted by score (descending, stable), the first ``pre_max_size`` kept as candidates; a box is
    suppressed when its IoU with an already kept box is > ``iou_threshold`` (:func:`rotated_overlaps`: a boolean
    matrix walked by :func:`greedy_keep`). Returns indices into the input, in keep order, at most ``post_max_size``.
    """
    order = torch.argsort(scores, descending=True, stable=True)
    if pre_max_size is not None:
        order = order[:pre_max_size]
    over = rotated_overlaps(bev[order], iou_threshold)
    keep = greedy_keep(over, post_max_size)
    return order[torch.tensor(keep, dtype=torch.long, device=bev.device)]


def circle_nms(centres: torch.Tensor, scores: torch.Tensor, sq_dist_threshold: float,
               post_max_size: int | None = None) -> torch.Tensor:
    """Greedy centre-distance NMS: suppress later boxes whose squared BEV centre distance to a kept box is
    <= ``sq_dist_threshold`` (m^2). ``centres [N, 2]``; returns kept indices in score order."""
    order = torch.argsort(scores, descending=True, stable=True)
    pts = centres[order].to(torch.float64)
    close = torch.triu(pairwise_sq_dist(pts) <= sq_dist_threshold, diagonal=1)
    keep = greedy_keep(close.cpu().numpy(), post_max_size)
    return order[torch.tensor(keep, dtype=torch.long, device=centres.device)]


# ---------------------------------------------------------------------------------------------------------------
# Decoding
# ---------------------------------------------------------------------------------------------------------------
NMS_ROTATE, NMS_CIRCLE = "rotate", "circle"


@dataclass(frozen=True)
class DetTestConfig:
    """CenterPoint test-time settings (docs/PAPER_TO_CODE.md §1.4 test_cfg / bbox coder); one entry per task group where a tuple.

    ``nms_rescale_factor[g]`` holds one factor per class of group g (scale-NMS). ``min_radius[g]`` is the
    circle-NMS squared-distance threshold. The post-centre range is the detection grid grown by
    ``post_center_margin`` metres in x and y, and ``post_center_z`` in z (official [-61.2, 61.2]^2 x [-10, 10]).
    """

    max_num: int = 500
    score_threshold: float = 0.1
    post_center_margin: float = 10.0
    post_center_z: tuple[float, float] = (-10.0, 10.0)
    pre_max_size: int = 1000
    post_max_size: int = 83
    nms_type: tuple[str, ...] = (NMS_ROTATE, NMS_ROTATE, NMS_ROTATE, NMS_CIRCLE, NMS_ROTATE, NMS_ROTATE)
    nms_thr: tuple[float, ...] = (0.2, 0.2, 0.2, 0.2, 0.2, 0.5)
    nms_rescale_factor: tuple[tuple[float, ...], ...] = ((1.0,), (0.7, 0.7), (0.4, 0.55), (1.1,), (1.0, 1.0),
                                                         (4.5, 9.0))
    min_radius: tuple[float, ...] = (4.0, 12.0, 10.0, 1.0, 0.85, 0.175)


DEFAULT_TEST_CFG = DetTestConfig()


@dataclass
class Detections:
    """Detections of one sample: ``boxes [N, 9]`` (x, y, z_bottom, x_size, y_size, z_size, yaw, vx, vy) in the ego
    frame (or LiDAR after :func:`ego_to_lidar`), ``scores [N]``, ``labels [N]`` global class ids."""

    boxes: torch.Tensor
    scores: torch.Tensor
    labels: torch.Tensor


def post_center_range(grid: BEVGrid, test: DetTestConfig = DEFAULT_TEST_CFG) -> tuple[float, ...]:
    """(x_min, y_min, z_min, x_max, y_max, z_max) of the kept box centres (gravity z)."""
    m = test.post_center_margin
    return (grid.xbound[0] - m, grid.ybound[0] - m, test.post_center_z[0],
            grid.xbound[1] + m, grid.ybound[1] + m, test.post_center_z[1])


def topk_heatmap(heat: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor,
                                                      torch.Tensor]:
    """Two-stage top-K of ``heat [B, C, H, W]`` (probabilities): per class, then over classes x K.

    Returns (scores, flat cell index, class, row, col), each ``[B, K']`` with K' = min(k, H*W).
    """
    b, c, h, w = heat.shape
    k = min(k, h * w)
    per_cls_scores, per_cls_inds = torch.topk(heat.reshape(b, c, h * w), k)  # [B, C, K]
    scores, pos = torch.topk(per_cls_scores.reshape(b, c * k), k)  # [B, K]
    classes = torch.div(pos, k, rounding_mode="floor")
    inds = per_cls_inds.reshape(b, c * k).gather(1, pos)
    rows = torch.div(inds, w, rounding_mode="floor")
    cols = inds % w
    return scores, inds, classes, rows, cols


def decode_group(pred: Mapping[str, torch.Tensor], grid: BEVGrid, test: DetTestConfig = DEFAULT_TEST_CFG
                 ) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """CenterPoint box coder for one task group (docs/PAPER_TO_CODE.md §8.1 steps 1-3).

    Args:
        pred: reg ``[B,2,H,W]``, height ``[B,1,H,W]`` (gravity z), dim ``[B,3,H,W]`` (log sizes), rot ``[B,2,H,W]``
            (sin, cos), vel ``[B,2,H,W]``, heatmap ``[B,n_cls,H,W]`` logits, on ``grid``.

    Returns per sample (boxes ``[K, 9]`` with **gravity-centre** z, scores ``[K]``, group-local labels ``[K]``),
    score-sorted, filtered by score > threshold and the post-centre range.
    """
    heat = torch.sigmoid(pred["heatmap"])
    b, _, h, w = heat.shape
    scores, inds, classes, rows, cols = topk_heatmap(heat, test.max_num)

    def gather(name: str) -> torch.Tensor:
        x = pred[name].reshape(b, pred[name].shape[1], h * w)
        return x.gather(2, inds[:, None, :].expand(-1, x.shape[1], -1)).permute(0, 2, 1)  # [B, K, c]

    reg, height, dim, rot, vel = (gather(n) for n in ("reg", "height", "dim", "rot", "vel"))
    xs = (cols.to(reg.dtype) + reg[..., 0]) * grid.xbound[2] + grid.xbound[0]
    ys = (rows.to(reg.dtype) + reg[..., 1]) * grid.ybound[2] + grid.ybound[0]
    yaw = torch.atan2(rot[..., 0], rot[..., 1])
    boxes = torch.cat([xs[..., None], ys[..., None], height, dim.exp(), yaw[..., None], vel], -1)  # [B, K, 9]
    lo = boxes.new_tensor(post_center_range(grid, test)[:3])
    hi = boxes.new_tensor(post_center_range(grid, test)[3:])
    keep = (scores > test.score_threshold) & (boxes[..., :3] >= lo).all(-1) & (boxes[..., :3] <= hi).all(-1)
    return [(boxes[i][keep[i]], scores[i][keep[i]], classes[i][keep[i]]) for i in range(b)]


def nms_group(boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor, group: int, grid: BEVGrid,
              test: DetTestConfig = DEFAULT_TEST_CFG) -> torch.Tensor:
    """NMS of one group's decoded boxes (docs/PAPER_TO_CODE.md §8.1 step 4). ``boxes [K, 9]`` gravity z; ``labels`` group-local.

    Returns the kept indices (score order), after the final post-centre range check.
    """
    if test.nms_type[group] == NMS_CIRCLE:
        return circle_nms(boxes[:, :2], scores, test.min_radius[group], test.post_max_size)
    # Scale-NMS: per-class size factors only for the IoU computation (sizes are not modified in the output).
    factors = boxes.new_tensor(test.nms_rescale_factor[group])
    scaled = boxes.clone()
    scaled[:, 3:6] = boxes[:, 3:6] * factors[labels.long()][:, None]
    cand = torch.nonzero(scores >= test.score_threshold).flatten()
    if cand.numel() == 0:
        return cand
    bev = scaled[cand][:, [0, 1, 3, 4, 6]]
    keep = cand[rotate_nms(bev, scores[cand], test.nms_thr[group], test.pre_max_size, test.post_max_size)]
    rng = post_center_range(grid, test)
    lo, hi = boxes.new_tensor(rng[:3]), boxes.new_tensor(rng[3:])
    inside = (boxes[keep, :3] >= lo).all(-1) & (boxes[keep, :3] <= hi).all(-1)
    return keep[inside]


def decode_detections(preds: Sequence[Mapping[str, torch.Tensor]], cfg: DetHeadConfig,
                      test: DetTestConfig = DEFAULT_TEST_CFG) -> list[Detections]:
    """Full detection post-processing (docs/PAPER_TO_CODE.md §8.1 steps 1-5): decode, per-group NMS, merge groups (global labels),
    gravity -> bottom z. Returns one :class:`Detections` (ego frame) per sample."""
    if len(test.nms_type) != len(cfg.tasks):
        raise ValueError(f"test config has {len(test.nms_type)} groups, head has {len(cfg.tasks)}")
    per_group = []
    for g, pred in enumerate(preds):
        global_ids = torch.tensor([CLASS_NAMES.index(n) for n in cfg.tasks[g]], device=pred["heatmap"].device)
        decoded = []
        for boxes, scores, labels in decode_group(pred, cfg.grid, test):
            keep = nms_group(boxes, scores, labels, g, cfg.grid, test)
            decoded.append((boxes[keep], scores[keep], global_ids[labels[keep]]))
        per_group.append(decoded)
    out = []
    for i in range(len(per_group[0]) if per_group else 0):
        boxes = torch.cat([grp[i][0] for grp in per_group])
        boxes[:, 2] = boxes[:, 2] - boxes[:, 5] * 0.5
        out.append(Detections(boxes, torch.cat([grp[i][1] for grp in per_group]),
                              torch.cat([grp[i][2] for grp in per_group])))
    return out


# ---------------------------------------------------------------------------------------------------------------
# Frames and nuScenes format
# ---------------------------------------------------------------------------------------------------------------
def ego_to_lidar(boxes: torch.Tensor, lidar2ego_rot: torch.Tensor, lidar2ego_trans: torch.Tensor) -> torch.Tensor:
    """Ego-frame 9-dim boxes ``[N, 9]`` -> LiDAR frame (docs/PAPER_TO_CODE.md §8.1 step 6).

    ``lidar2ego_rot [3, 3]`` maps LiDAR to ego column vectors (p_ego = R p_lidar + t). Centres:
    p_lidar = R^T (p_ego - t) (the mmdet3d row-vector rotate with R); yaw += atan2(R[1,0], R[0,0]);
    velocity (vx, vy) @ R[:2, :2].
    """
    r = lidar2ego_rot.to(boxes)
    t = lidar2ego_trans.to(boxes)
    out = boxes.clone()
    out[:, :3] = (boxes[:, :3] - t) @ r
    out[:, 6] = boxes[:, 6] + torch.atan2(r[1, 0], r[0, 0])
    out[:, 7:9] = boxes[:, 7:9] @ r[:2, :2]
    return out


def pose_matrix(rotation_wxyz: Sequence[float], translation: Sequence[float]) -> np.ndarray:
    """4x4 column-vector transform from a (w, x, y, z) unit quaternion and a translation (nuScenes records)."""
    w, x, y, z = (float(v) for v in rotation_wxyz)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    m = np.eye(4)
    m[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                 [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                 [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    return m


def rotation_matrix_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[N, 3, 3]`` -> unit quaternions ``[N, 4]`` (w, x, y, z) with w >= 0."""
    r = np.asarray(rot, dtype=np.float64).reshape(-1, 3, 3)
    tr = np.trace(r, axis1=1, axis2=2)
    # Candidates 4 w^2, 4 x^2, 4 y^2, 4 z^2; use the largest for stability.
    diag = np.stack([tr, r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2], r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2],
                     r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1]], 1) + 1.0
    best = diag.argmax(1)
    q = np.zeros((r.shape[0], 4))
    for i in range(r.shape[0]):
        m = r[i]
        s = 2.0 * math.sqrt(max(diag[i, best[i]], 1e-300))
        if best[i] == 0:
            q[i] = [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif best[i] == 1:
            q[i] = [(m[2, 1] - m[1, 2]) / s, s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif best[i] == 2:
            q[i] = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s]
        else:
            q[i] = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


CLASS_RANGE: dict[str, float] = {
    "car": 50.0, "truck": 50.0, "bus": 50.0, "trailer": 50.0, "construction_vehicle": 50.0,
    "pedestrian": 40.0, "motorcycle": 40.0, "bicycle": 40.0, "traffic_cone": 30.0, "barrier": 30.0,
}
"""nuScenes 'detection_cvpr_2019' class ranges (m, ego frame)."""

MOVING_SPEED = 0.2
"""Speed (m/s, global frame) above which an object is 'moving'."""
_VEHICLES = ("car", "construction_vehicle", "bus", "truck", "trailer")
_CYCLES = ("bicycle", "motorcycle")
DEFAULT_ATTRIBUTE: dict[str, str] = {
    "car": "vehicle.parked", "pedestrian": "pedestrian.moving", "trailer": "vehicle.parked",
    "truck": "vehicle.parked", "bus": "vehicle.moving", "motorcycle": "cycle.without_rider",
    "construction_vehicle": "vehicle.parked", "bicycle": "cycle.without_rider", "barrier": "", "traffic_cone": "",
}


def nuscenes_attribute(name: str, speed: float) -> str:
    """Attribute of a detection from its class and speed (docs/PAPER_TO_CODE.md §8.1 step 7)."""
    if speed > MOVING_SPEED:
        if name in _VEHICLES:
            return "vehicle.moving"
        if name in _CYCLES:
            return "cycle.with_rider"
        return DEFAULT_ATTRIBUTE[name]
    if name == "pedestrian":
        return "pedestrian.standing"
    if name == "bus":
        return "vehicle.stopped"
    return DEFAULT_ATTRIBUTE[name]


def _rot_z(yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    r = np.zeros((yaw.shape[0], 3, 3))
    r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1], r[:, 2, 2] = c, -s, s, c, 1.0
    return r


def to_nuscenes_results(boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor, sample_token: str,
                        lidar2ego: np.ndarray, ego2global: np.ndarray,
                        class_names: Sequence[str] = CLASS_NAMES) -> list[dict]:
    """nuScenes submission records of one sample (docs/PAPER_TO_CODE.md §8.1 step 7).

    Args:
        boxes: ``[N, 9]`` LiDAR-frame boxes (bottom z, clockwise yaw), e.g. from :func:`ego_to_lidar`.
        scores, labels: ``[N]``; labels index ``class_names``.
        lidar2ego, ego2global: 4x4 column-vector transforms (see :func:`pose_matrix`).

    Boxes outside their class range (ego-frame BEV distance) are dropped. Returns dicts with sample_token,
    translation (global gravity centre), size (w, l, h) = (x_size, y_size, z_size), rotation (w, x, y, z),
    velocity (global vx, vy), detection_name, detection_score, attribute_name.
    """
    b = boxes.detach().to("cpu", torch.float64).numpy()
    if b.shape[0] == 0:
        return []
    sc = scores.detach().cpu().numpy()
    lb = labels.detach().cpu().numpy().astype(int)
    l2e, e2g = np.asarray(lidar2ego, dtype=np.float64), np.asarray(ego2global, dtype=np.float64)
    centre = b[:, :3].copy()
    centre[:, 2] += b[:, 5] * 0.5
    orient = _rot_z(-b[:, 6] - np.pi / 2)  # nuScenes yaw = -yaw - pi/2
    vel = np.concatenate([b[:, 7:9], np.zeros((b.shape[0], 1))], 1)
    # LiDAR -> ego
    centre_e = centre @ l2e[:3, :3].T + l2e[:3, 3]
    orient_e = l2e[:3, :3] @ orient
    vel_e = vel @ l2e[:3, :3].T
    names = [class_names[i] for i in lb]
    in_range = np.array([np.linalg.norm(centre_e[i, :2]) <= CLASS_RANGE[names[i]] for i in range(len(names))])
    # ego -> global
    centre_g = centre_e @ e2g[:3, :3].T + e2g[:3, 3]
    quat = rotation_matrix_to_quaternion(e2g[:3, :3] @ orient_e)
    vel_g = vel_e @ e2g[:3, :3].T
    out = []
    for i in np.nonzero(in_range)[0]:
        speed = float(np.hypot(vel_g[i, 0], vel_g[i, 1]))
        out.append({
            "sample_token": sample_token,
            "translation": centre_g[i].tolist(),
            "size": b[i, 3:6].tolist(),
            "rotation": quat[i].tolist(),
            "velocity": vel_g[i, :2].tolist(),
            "detection_name": names[i],
            "detection_score": float(sc[i]),
            "attribute_name": nuscenes_attribute(names[i], speed),
        })
    return out
