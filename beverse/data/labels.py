"""Label generation: semantic map rasterization (docs/PAPER_TO_CODE.md §7.5) and motion labels (docs/PAPER_TO_CODE.md §7.6) on any task grid.

Both work on the BEV layout of docs/PAPER_TO_CODE.md §2: ``[H = y cells, W = x cells]``, row 0 = most negative y, col 0 = most
negative x; inputs are in the (augmented) ego frame of their label frame, metres.

Map. Per class, each vector is clipped to the grid rectangle and drawn as an open polyline with pixel coordinates
``u = (x - x_lower) / dx``, ``v = (y - y_lower) / dy`` truncated to int32 [docs/QUIRKS.md #12]; the instance canvas carries a
running counter (shared by the classes, uint8 saturation), a second "filter" canvas a thicker line; then for
boundary, then ped crossing, the filter canvas zeroes every lower class (boundary > crossing > divider).
Line widths: the official OpenCV ``thickness`` is 5 for the line and 9 for the filter at 0.15 m. OpenCV (4.x and
5.x alike) draws ``thickness`` t >= 2 as 2 * floor((t + 1) / 2) + 1 pixels across, so these lines are really 7 px
(1.05 m) and 11 px (1.65 m) wide. On another grid the *drawn* widths keep those metric widths: the odd pixel
count nearest to 1.05 m / res for the line and to 1.65 m / res (at least line + 2, a 1-px margin each side) for
the filter, ``res`` = the finer grid step; :func:`map_line_thickness` returns the OpenCV thickness that draws
them: (5, 9) at 0.15 m (official), (2, 3) at 0.3 m (3 / 5 px drawn), (1, 2) at 0.6 m (1 / 3 px drawn).

Motion. Vehicles only (car, truck, construction_vehicle, bus, trailer, motorcycle, bicycle) with visibility > 1
[docs/QUIRKS.md #17]; instance ids by first appearance over the frames (present first), from 1; bottom rectangles filled
with pixel coordinates ``round((p - lower) / res)`` (half-to-even; +0.5 px vs. cell centres [docs/QUIRKS.md #12]);
centerness ``exp(-d^2 / sigma^2)``, sigma = 3 px [docs/QUIRKS.md #13]; offsets and flows are (row, col) pixel
displacements, 255 = ignore; the flow of frame f-1 is measured by warping frame f's instance map into frame f-1
(ego motion removed) with the official warp operator; the last frame's flow is always 255 [docs/QUIRKS.md #14].
"""
from __future__ import annotations

import math
from typing import Sequence

import cv2
import numpy as np
import torch
from shapely.geometry import LineString, box

from beverse.config import BEVGrid, CLASS_NAMES
from beverse.data.augmentation import box_bottom_corners
from beverse.data.map_vectors import MapVector, line_parts
from beverse.geometry import invert_rigid, pose_vec_to_mat, warp_bev

__all__ = [
    "IGNORE_INDEX",
    "MAP_LINE_WIDTH_M",
    "MAP_FILTER_WIDTH_M",
    "VEHICLE_CLASSES",
    "map_line_thickness",
    "drawn_width",
    "rasterize_map",
    "motion_labels",
    "align_motion_labels",
    "MOTION_LABEL_KEYS",
]

IGNORE_INDEX = 255
MAP_LINE_WIDTH_M = 1.05  # drawn width of the official thickness-5 line at 0.15 m (7 px)
MAP_FILTER_WIDTH_M = 1.65  # drawn width of the official thickness-9 filter at 0.15 m (11 px)
NUM_MAP_VECTOR_CLASSES = 3
CENTERNESS_SIGMA_PX = 3.0
VEHICLE_CLASSES: tuple[str, ...] = ("car", "truck", "construction_vehicle", "bus", "trailer", "motorcycle", "bicycle")
LOWEST_KEPT_VISIBILITY = 2
MOTION_LABEL_KEYS: tuple[str, ...] = (
    "motion_segmentation", "motion_instance", "instance_centerness", "instance_offset", "instance_flow",
)


# ----------------------------------------------------------------------------------------------------------------
# Semantic map
# ----------------------------------------------------------------------------------------------------------------

def drawn_width(thickness: int) -> int:
    """Pixels across a straight OpenCV polyline of ``thickness`` (1 -> 1, 2 -> 3, 3/4 -> 5, 5/6 -> 7, ...)."""
    return 1 if thickness <= 1 else 2 * ((thickness + 1) // 2) + 1


def _thickness_for_width(width: int) -> int:
    """OpenCV thickness drawing an odd ``width`` (the official 5 for 7 px and 9 for 11 px)."""
    return {1: 1, 3: 2}.get(width, width - 2)


def _nearest_odd(x: float) -> int:
    return max(1, 2 * int(math.floor((x - 1.0) / 2.0 + 0.5)) + 1)


def map_line_thickness(grid: BEVGrid) -> tuple[int, int]:
    """OpenCV (line, filter) thickness for a map grid: the official (5, 9) at 0.15 m, the same metric drawn widths
    elsewhere (module docstring)."""
    res = min(grid.dx[0], grid.dx[1])
    line_w = _nearest_odd(MAP_LINE_WIDTH_M / res)
    filt_w = max(line_w + 2, _nearest_odd(MAP_FILTER_WIDTH_M / res))
    return _thickness_for_width(line_w), _thickness_for_width(filt_w)


def _draw_class(lines: list[LineString], grid: BEVGrid, thickness: int, start_idx: int | None
                ) -> tuple[np.ndarray, int]:
    """Draw lines on a uint8 canvas [H, W]; value = running index from ``start_idx`` (or constant 1 if None)."""
    h, w = grid.shape
    x0, x1 = grid.xbound[0], grid.xbound[1]
    y0, y1 = grid.ybound[0], grid.ybound[1]
    rect = box(x0, y0, x1, y1)
    sx, sy = w / (x1 - x0), h / (y1 - y0)
    canvas = np.zeros((h, w), np.uint8)
    idx = 1 if start_idx is None else start_idx
    for line in lines:
        clipped = line.intersection(rect)
        for part in line_parts(clipped):
            xy = np.asarray(part.coords)[:, :2]
            pix = np.stack([(xy[:, 0] - x0) * sx, (xy[:, 1] - y0) * sy], -1).astype(np.int32)
            if len(pix) < 2:
                continue
            color = 1 if start_idx is None else min(idx, 255)
            cv2.polylines(canvas, [pix.reshape(-1, 1, 2)], False, color=int(color), thickness=thickness)
            idx += 1
    return canvas, idx


def rasterize_map(vectors: Sequence[MapVector], grid: BEVGrid) -> np.ndarray:
    """Semantic map indices [H, W] int64 (0 background, 1 divider, 2 ped crossing, 3 boundary) from ego-frame
    vectors (already BEV-augmented)."""
    per_class: list[list[LineString]] = [[] for _ in range(NUM_MAP_VECTOR_CLASSES)]
    for v in vectors:
        if len(v.points) >= 2:
            per_class[v.label].append(LineString(v.points[:, :2]))
    line_px, filter_px = map_line_thickness(grid)
    idx = 1
    instances, filters = [], []
    for c in range(NUM_MAP_VECTOR_CLASSES):
        inst, idx = _draw_class(per_class[c], grid, line_px, idx)
        filt, _ = _draw_class(per_class[c], grid, filter_px, None)
        instances.append(inst)
        filters.append(filt)
    inst_stack = np.stack(instances)
    for c in range(NUM_MAP_VECTOR_CLASSES - 1, 0, -1):
        inst_stack[:c, filters[c] != 0] = 0
    semantic = np.zeros(grid.shape, np.int64)
    for c in range(NUM_MAP_VECTOR_CLASSES):
        semantic[inst_stack[c] != 0] = c + 1
    return semantic


# ----------------------------------------------------------------------------------------------------------------
# Motion
# ----------------------------------------------------------------------------------------------------------------

def _rasterize_boxes(boxes: np.ndarray, ids: list[int], grid: BEVGrid) -> tuple[np.ndarray, np.ndarray]:
    h, w = grid.shape
    seg = np.zeros((h, w), np.uint8)
    inst = np.zeros((h, w), np.int32)
    if len(boxes) == 0:
        return seg, inst
    corners = box_bottom_corners(boxes)  # [n, 4, 2] (x, y)
    lower = np.array([grid.xbound[0], grid.ybound[0]])
    res = np.array([grid.dx[0], grid.dx[1]])
    pix = np.round((corners - lower) / res).astype(np.int32)  # (col, row) = cv2 (x, y)
    for poly, iid in zip(pix, ids):
        cv2.fillPoly(seg, [poly.reshape(-1, 1, 2)], 1)
        cv2.fillPoly(inst, [poly.reshape(-1, 1, 2)], int(iid))
    return seg, inst


def motion_labels(frames: Sequence[dict | None], future_egomotions: torch.Tensor, aug_transform: torch.Tensor | None,
                  grid: BEVGrid, class_names: Sequence[str] = CLASS_NAMES) -> dict[str, torch.Tensor]:
    """Raw per-frame motion labels (docs/PAPER_TO_CODE.md §7.6).

    Args:
        frames: T label frames (present first); each None (invalid frame) or a dict with ``boxes`` [n, 9] (ego frame
            of that label frame, augmented), ``labels`` [n] global class ids, ``instance_tokens`` (n str),
            ``visibility`` [n] ints 1..4.
        future_egomotions: [F, 6] pose vectors of the whole window; the label frames are its last T entries, so
            the motion from label frame k to k+1 is entry ``F - T + k``.
        aug_transform: [4, 4] BEV augmentation A (None = identity).
        grid: the motion grid.

    Returns dict with ``motion_segmentation`` [T, H, W] long, ``motion_instance`` [T, H, W] long,
    ``instance_centerness`` [T, 1, H, W], ``instance_offset`` [T, 2, H, W], ``instance_flow`` [T, 2, H, W] float32.
    """
    t_len = len(frames)
    h, w = grid.shape
    present = future_egomotions.shape[0] - t_len
    vehicle_ids = {class_names.index(c) for c in VEHICLE_CLASSES if c in class_names}
    id_of: dict[str, int] = {}
    seg = np.full((t_len, h, w), IGNORE_INDEX, np.int64)
    inst = np.full((t_len, h, w), IGNORE_INDEX, np.int64)
    for f, fr in enumerate(frames):
        if fr is None:
            continue
        labels = np.asarray(fr["labels"])
        keep = np.array([int(lb) in vehicle_ids for lb in labels], bool) & (np.asarray(fr["visibility"])
                                                                              >= LOWEST_KEPT_VISIBILITY)
        boxes = np.asarray(fr["boxes"], np.float64)[keep] if len(labels) else np.zeros((0, 9))
        tokens = [t for t, k in zip(fr["instance_tokens"], keep) if k]
        ids = [id_of.setdefault(t, len(id_of) + 1) for t in tokens]
        s, i = _rasterize_boxes(boxes, ids, grid)
        seg[f], inst[f] = s, i

    rows, cols = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    center = np.zeros((t_len, 1, h, w), np.float64)
    offset = np.full((t_len, 2, h, w), float(IGNORE_INDEX))
    flow = np.full((t_len, 2, h, w), float(IGNORE_INDEX))
    valid = [fr is not None for fr in frames]
    centres: list[dict[int, tuple[float, float, np.ndarray]]] = [{} for _ in range(t_len)]
    for f in range(t_len):
        if not valid[f]:
            center[f] = IGNORE_INDEX
            continue
        for iid in range(1, len(id_of) + 1):
            mask = inst[f] == iid
            if not mask.any():
                continue
            rc = float(np.round(rows[mask].mean()))
            cc = float(np.round(cols[mask].mean()))
            off_r, off_c = rc - rows, cc - cols
            center[f, 0] = np.maximum(center[f, 0], np.exp(-(off_r ** 2 + off_c ** 2) / CENTERNESS_SIGMA_PX ** 2))
            offset[f, 0][mask] = off_r[mask]
            offset[f, 1][mask] = off_c[mask]
            centres[f][iid] = (rc, cc, mask)

    a = None if aug_transform is None else torch.as_tensor(aug_transform, dtype=torch.float32)
    for f in range(1, t_len):
        if not (valid[f] and valid[f - 1]) or not centres[f] or not centres[f - 1]:
            continue
        motion = pose_vec_to_mat(future_egomotions[present + f - 1].to(torch.float32))
        transform = invert_rigid(motion)
        if a is not None:
            transform = a @ transform @ torch.linalg.inv(a)
        src = torch.from_numpy(inst[f].astype(np.float32))[None, None]
        warped = warp_bev(src, transform[None], grid, mode="nearest")[0, 0].numpy()
        for iid, (rc, cc, mask) in centres[f - 1].items():
            if iid not in centres[f]:
                continue
            wmask = warped == iid
            if not wmask.any():
                continue
            flow[f - 1, 0][mask] = float(np.round(rows[wmask].mean())) - rc
            flow[f - 1, 1][mask] = float(np.round(cols[wmask].mean())) - cc

    return {
        "motion_segmentation": torch.from_numpy(seg),
        "motion_instance": torch.from_numpy(inst),
        "instance_centerness": torch.from_numpy(center.astype(np.float32)),
        "instance_offset": torch.from_numpy(offset.astype(np.float32)),
        "instance_flow": torch.from_numpy(flow.astype(np.float32)),
    }


def align_motion_labels(labels: dict[str, torch.Tensor], future_egomotions: torch.Tensor,
                        aug_transform: torch.Tensor | None, grid: BEVGrid) -> dict[str, torch.Tensor]:
    """Warp raw per-frame motion labels into the present frame (docs/PAPER_TO_CODE.md §7.6, done by the official motion head).

    Args:
        labels: any of ``MOTION_LABEL_KEYS`` with shape [B, T, H, W] or [B, T, C, H, W].
        future_egomotions: [B, F, 6]; label frame k's motion to k+1 is entry ``F - T + k``.
        aug_transform: [B, 4, 4] BEV augmentation (None = identity; identity at test).
        grid: the motion grid.

    Frame 0 is returned unchanged; frame f is warped with ``A C_f inv(A)``, C_f = inv(M_0) ... inv(M_{f-1}), nearest
    sampling with the official warp operator; out-of-view pixels become 0 and offset/flow vectors are not rotated
    [docs/QUIRKS.md #14]. Returns the same keys, shapes and dtypes.
    """
    out: dict[str, torch.Tensor] = {}
    if not labels:
        return out
    first = next(iter(labels.values()))
    b, t_len = first.shape[:2]
    present = future_egomotions.shape[1] - t_len
    motions = pose_vec_to_mat(future_egomotions.to(torch.float32))  # [B, F, 4, 4]
    transforms = [torch.eye(4).expand(b, 4, 4)]
    acc = torch.eye(4).expand(b, 4, 4)
    for k in range(t_len - 1):
        acc = acc @ invert_rigid(motions[:, present + k])
        transforms.append(acc)
    if aug_transform is not None:
        a = aug_transform.to(torch.float32)
        a_inv = torch.linalg.inv(a)
        transforms = [a @ c @ a_inv for c in transforms]
    for key, x in labels.items():
        frames = [x[:, 0]]
        for f in range(1, t_len):
            xf = x[:, f]
            flat = xf.reshape(b, -1, *xf.shape[-2:]).to(torch.float32)
            warped = warp_bev(flat, transforms[f], grid, mode="nearest")
            frames.append(warped.reshape(xf.shape).to(x.dtype))
        out[key] = torch.stack(frames, 1)
    return out
