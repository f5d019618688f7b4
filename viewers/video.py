"""A stakeholder video of a scene: per keyframe one composed picture, encoded as a browser-playable MP4.

``beverse export-video --scene scene-0655 --out scene-0655.mp4`` runs the model over the scene's keyframes (the
studio's frame pipeline, :class:`viewers.pipeline.FramePipeline`) and writes, per keyframe (2 per second of
scene time at the default ``--fps 2``, i.e. real time):

* a title line: scene, keyframe index, time since the first exported keyframe, model / weights;
* the 6 cameras (network-input images, upscaled) with the boxes projected into them
  (:func:`viewers.camera_panels.draw_boxes`): predictions solid in their class colour, GT dashed in the
  lighter GT colour of the class (:mod:`viewers.legend`);
* a top-down render (ego frame, forward up, ego left on the left, as every BEV picture of the studio): a metric
  grid with metre labels, the predicted map underneath, GT and predicted box footprints with headings, the ego
  car, and class + score labels of the highest-scoring boxes that do not overlap;
* BEV layers (detection heatmap, map prediction, map vs GT, motion instances with their future tracks), each with
  an ego marker and metre ticks;
* the legend of everything shown (:func:`viewers.legend.legend_sheet`).

Encoding: H.264 (``libx264``, ``yuv420p``, ``+faststart``) through the ffmpeg binary that ships inside the
``imageio-ffmpeg`` wheel; without it, OpenCV's ``mp4v`` (MPEG-4 part 2: plays in VLC, not in most browsers) with
a warning. The file is written beside ``--out`` and renamed when complete.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import cv2
import numpy as np

from beverse.config import BEVGrid
from viewers import bev_layers
from viewers import legend as lg
from viewers.camera_panels import draw_gt_and_predictions
from viewers.colors import class_colors
from viewers.frame import BevLayer, Boxes, CameraView, StudioFrame
from viewers.geometry3d import box_corners, front_centers

FONT = cv2.FONT_HERSHEY_SIMPLEX
BACKGROUND = (255, 255, 255)
TEXT = (20, 20, 20)
GAP = 6
TITLE_H = 40
TILE_TITLE_H = 22
TOPDOWN_BG = (34, 36, 42)
TOPDOWN_GRID = (70, 74, 84)
TOPDOWN_TEXT = (200, 204, 212)
EGO_COLOR = (255, 255, 255)
HALO = (205, 208, 215)
"""Outline under predicted footprints in the top-down render."""
EGO_SIZE_M = (4.6, 1.9)
"""Length and width of the ego marker (metres)."""
CAMERA_TITLES = {"CAM_FRONT_LEFT": "front left", "CAM_FRONT": "front", "CAM_FRONT_RIGHT": "front right",
                 "CAM_BACK_LEFT": "back left", "CAM_BACK": "back", "CAM_BACK_RIGHT": "back right"}


@dataclass(frozen=True)
class VideoOptions:
    """How pictures are composed: ``camera_width`` px per camera tile; ``bev_height`` px of the BEV tiles;
    ``topdown_range_m`` half-size of the top-down render (metres around the ego); boxes below
    ``score_threshold`` hidden; at most ``max_labels`` box labels (never overlapping)."""

    camera_width: int = 380
    bev_height: int = 420
    topdown_range_m: float = 51.2
    score_threshold: float = 0.3
    max_labels: int = 8
    legend_column_width: int = 236


@dataclass
class Composed:
    """A composed picture ``image [H, W, 3]`` RGB uint8 (H, W even) and where its parts are: name -> (x, y, w, h)
    (``title``, ``cameras``, ``topdown``, ``bev/<layer>``, ``legend``)."""

    image: np.ndarray
    regions: dict[str, tuple[int, int, int, int]] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------------------------
# drawing helpers


def _text(img: np.ndarray, s: str, org: tuple[int, int], scale: float = 0.5, color=TEXT, thickness: int = 1) -> None:
    cv2.putText(img, s, (int(org[0]), int(org[1])), FONT, scale, tuple(int(c) for c in color), thickness, cv2.LINE_AA)


def _line(img: np.ndarray, a, b, color, thickness: int) -> None:
    pa = (int(round(np.clip(a[0], -1e4, 1e4))), int(round(np.clip(a[1], -1e4, 1e4))))
    pb = (int(round(np.clip(b[0], -1e4, 1e4))), int(round(np.clip(b[1], -1e4, 1e4))))
    cv2.line(img, pa, pb, tuple(int(c) for c in color), thickness, cv2.LINE_AA)


def _scaled_intrinsic(k: np.ndarray, s: float) -> np.ndarray:
    """Intrinsic of an image resized by ``s`` (pixel centres kept: u' = s (u + 0.5) - 0.5)."""
    out = np.asarray(k, np.float64).copy()
    out[:2, :2] *= s
    out[:2, 2] = s * (out[:2, 2] + 0.5) - 0.5
    return out


def camera_tile(cam: CameraView, pred: Boxes, gt: Boxes | None, width: int) -> np.ndarray:
    """One camera resized to ``width`` with projected boxes and its name."""
    h0, w0 = cam.image.shape[:2]
    s = width / w0
    height = int(round(h0 * s))
    img = cv2.resize(cam.image, (width, height), interpolation=cv2.INTER_LINEAR)
    img = draw_gt_and_predictions(img, cam.cam_to_ego, _scaled_intrinsic(cam.intrinsic, s), pred, gt, thickness=2)
    title = CAMERA_TITLES.get(cam.name, cam.name)
    tw = cv2.getTextSize(title, FONT, 0.5, 1)[0][0]
    cv2.rectangle(img, (0, 0), (tw + 12, 22), (0, 0, 0), -1)
    _text(img, title, (6, 16), 0.5, (255, 255, 255))
    return img


def camera_grid(cams: Sequence[CameraView], pred: Boxes, gt: Boxes | None, width: int) -> np.ndarray:
    """The 6 cameras as 2 rows of 3 (front row: front left, front, front right; back row as the model orders)."""
    tiles = [camera_tile(c, pred, gt, width) for c in cams]
    h = tiles[0].shape[0]
    rows = []
    for r in range(0, len(tiles), 3):
        row = tiles[r:r + 3] + [np.full((h, width, 3), 255, np.uint8)] * (3 - len(tiles[r:r + 3]))
        gap = np.full((h, GAP, 3), 255, np.uint8)
        rows.append(np.concatenate([row[0], gap, row[1], gap, row[2]], 1))
    out = rows[0]
    for r in rows[1:]:
        out = np.concatenate([out, np.full((GAP, out.shape[1], 3), 255, np.uint8), r], 0)
    return out


class TopDown:
    """Ego-frame metres -> pixels of a square top-down picture of ``size`` px covering ``+-range_m`` (forward up,
    ego left on the left: column grows with -y, row grows with -x)."""

    def __init__(self, size: int, range_m: float) -> None:
        self.size, self.range_m = int(size), float(range_m)
        self.ppm = self.size / (2.0 * self.range_m)

    def px(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, np.float64)
        col = (self.range_m - xy[..., 1]) * self.ppm
        row = (self.range_m - xy[..., 0]) * self.ppm
        return np.stack([col, row], -1)


def _nice_step(range_m: float) -> float:
    for s in (5.0, 10.0, 20.0, 25.0, 50.0):
        if range_m / s <= 6:
            return s
    return 100.0


def _ego_polygon(view: TopDown) -> np.ndarray:
    length, width = EGO_SIZE_M
    body = np.array([[length / 2, -width / 2], [length / 2, width / 2], [-length / 2, width / 2],
                     [-length / 2, -width / 2]])
    return view.px(body).round().astype(np.int32)


def draw_ego(img: np.ndarray, view: TopDown, color=EGO_COLOR) -> None:
    """The ego car: its outline (to scale, at least 10 px long) and an arrow pointing forward."""
    length = max(EGO_SIZE_M[0], 10.0 / view.ppm)
    scale = length / EGO_SIZE_M[0]
    l2, w2 = EGO_SIZE_M[0] * scale / 2, EGO_SIZE_M[1] * scale / 2
    body = view.px(np.array([[l2, -w2], [l2, w2], [-l2, w2], [-l2, -w2]])).round().astype(np.int32)
    cv2.fillPoly(img, [body], (90, 90, 90), cv2.LINE_AA)
    cv2.polylines(img, [body], True, color, 2, cv2.LINE_AA)
    tip = view.px(np.array([l2 + 1.5 * scale, 0.0]))
    base_l, base_r = view.px(np.array([l2 - 0.6 * scale, w2])), view.px(np.array([l2 - 0.6 * scale, -w2]))
    cv2.fillPoly(img, [np.array([tip, base_l, base_r]).round().astype(np.int32)], color, cv2.LINE_AA)


def _tag(img: np.ndarray, s: str, org: tuple[int, int], scale: float = 0.38) -> None:
    """Small light text on a dark box with its top-left at ``org``."""
    (tw, th), _ = cv2.getTextSize(s, FONT, scale, 1)
    x, y = int(org[0]), int(org[1])
    cv2.rectangle(img, (x, y), (x + tw + 4, y + th + 5), TOPDOWN_BG, -1)
    _text(img, s, (x + 2, y + th + 2), scale, TOPDOWN_TEXT)


def _footprints(boxes: Boxes) -> np.ndarray:
    return box_corners(boxes.centers, boxes.sizes, boxes.yaw)[:, :4, :2]


def topdown_render(frame: StudioFrame, pred: Boxes, gt: Boxes | None, size: int, range_m: float,
                   max_labels: int = 8) -> np.ndarray:
    """Top-down picture ``[size, size, 3]``: metric grid with metre labels, the map prediction underneath, GT
    footprints (dashed, GT colours) and predictions (solid, class colours, heading tick), the ego car and
    non-overlapping ``class score`` labels of the highest-scoring predictions."""
    view = TopDown(size, range_m)
    img = np.empty((size, size, 3), np.uint8)
    img[:] = TOPDOWN_BG
    # map prediction underneath (its non-background cells, dimmed)
    mp = frame.bev.get(BevLayer.MAP_PRED)
    if mp is not None:
        g = mp.grid
        pic = bev_layers.forward_up(mp.at(0))  # rows: x descending, cols: y descending
        x0, y0 = view.px(np.array([g.xbound[1], g.ybound[1]]))  # top-left corner (max x, max y)
        x1, y1 = view.px(np.array([g.xbound[0], g.ybound[0]]))
        w, h = int(round(x1 - x0)), int(round(y1 - y0))
        if w > 0 and h > 0:
            tile = cv2.resize(pic, (w, h), interpolation=cv2.INTER_NEAREST)
            fg = ~(tile == 255).all(-1)
            xi, yi = int(round(x0)), int(round(y0))
            xa, ya, xb, yb = max(xi, 0), max(yi, 0), min(xi + w, size), min(yi + h, size)
            if xb > xa and yb > ya:
                sub = img[ya:yb, xa:xb]
                t = tile[ya - yi: yb - yi, xa - xi: xb - xi]
                m = fg[ya - yi: yb - yi, xa - xi: xb - xi]
                sub[m] = (0.45 * sub[m] + 0.55 * t[m]).astype(np.uint8)
    # metric grid
    step = _nice_step(range_m)
    ticks = np.arange(-np.floor(range_m / step) * step, range_m + 1e-6, step)
    for t in ticks:
        c = view.px(np.array([0.0, t]))[0]
        r = view.px(np.array([t, 0.0]))[1]
        thick = 2 if abs(t) < 1e-6 else 1
        cv2.line(img, (int(round(c)), 0), (int(round(c)), size - 1), TOPDOWN_GRID, thick)
        cv2.line(img, (0, int(round(r))), (size - 1, int(round(r))), TOPDOWN_GRID, thick)
        if abs(t) > 1e-6 and abs(t) < range_m - 0.1 * range_m:
            _tag(img, f"x {t:.0f} m", (3, int(round(r)) - 7))  # x (forward) along the left edge
            _tag(img, f"y {t:.0f}", (int(round(c)) - 14, size - 18))  # y (left) along the bottom edge
    # GT footprints, dashed
    if gt is not None and len(gt):
        fp = _footprints(gt)
        segs = np.stack([fp, np.roll(fp, -1, axis=1)], 2).reshape(-1, 2, 2)  # [n * 4, 2, 2] metres
        owner = np.repeat(np.arange(len(gt)), 4)
        dash, dgap = lg.GT_DASH_M
        dashes, downer = lg.dashed_segments(segs, dash * 1.5, dgap * 1.5, owner=owner)
        for (a, b), c in zip(dashes, lg.gt_class_colors(gt.labels[downer]) if len(downer) else []):
            _line(img, view.px(a), view.px(b), c, 2)
    # predictions, solid, with a heading tick from the centre to the front face
    if len(pred):
        fp = _footprints(pred)
        fronts = front_centers(pred.centers, pred.sizes, pred.yaw)
        cols = class_colors(pred.labels)
        for i in range(len(pred)):
            poly = view.px(fp[i]).round().astype(np.int32)
            c = tuple(int(v) for v in cols[i])
            front = fronts[i]
            # a light halo first: dark class colours (traffic cone, pedestrian) stay visible on the dark ground
            cv2.polylines(img, [poly], True, HALO, 4, cv2.LINE_AA)
            _line(img, view.px(pred.centers[i, :2]), view.px(front), HALO, 4)
            cv2.polylines(img, [poly], True, c, 2, cv2.LINE_AA)
            _line(img, view.px(pred.centers[i, :2]), view.px(front), c, 2)
    draw_ego(img, view)
    # labels: highest scores first, skipped where they would overlap a placed one
    if len(pred):
        texts = [lg.box_label(int(l), float(sc)) for l, sc in zip(pred.labels, pred.scores)]
        sizes = np.array([np.add(cv2.getTextSize(t, FONT, 0.4, 1)[0], (6, 6)) for t in texts])
        for i, (x, y, w, h) in lg.place_labels(view.px(pred.centers[:, :2]), sizes, pred.scores, (size, size),
                                               max_labels):
            chip = tuple(int(v) for v in class_colors(pred.labels[i:i + 1])[0])
            cv2.rectangle(img, (x - 4, y), (x + w, y + h), (0, 0, 0), -1)
            cv2.rectangle(img, (x - 4, y), (x - 1, y + h), chip, -1)
            _text(img, texts[i], (x + 3, y + h - 4), 0.4, (255, 255, 255))
    return img


def bev_tile(image: np.ndarray, grid: BEVGrid, height: int, title: str) -> np.ndarray:
    """A tensor-layout BEV image ``[H = y, W = x, 3]`` shown forward up at ``height`` px with an ego marker, metre
    ticks along the left (x) and bottom (y) edges and a title line above."""
    pic = bev_layers.forward_up(image)
    scale = height / pic.shape[0]
    width = max(int(round(pic.shape[1] * scale)), 1)
    pic = np.ascontiguousarray(cv2.resize(pic, (width, height), interpolation=cv2.INTER_NEAREST))
    ppm_r, ppm_c = scale / grid.xbound[2], scale / grid.ybound[2]

    def px(x: float, y: float) -> tuple[float, float]:
        return (grid.ybound[1] - y) * ppm_c, (grid.xbound[1] - x) * ppm_r

    # ego marker: a black-outlined white triangle pointing forward, to scale (at least 9 px)
    half_l = max(EGO_SIZE_M[0] / 2, 4.5 / ppm_r)
    half_w = max(EGO_SIZE_M[1] / 2, 3.5 / ppm_c)
    tri = np.array([px(half_l, 0), px(-half_l, half_w), px(-half_l, -half_w)]).round().astype(np.int32)
    cv2.fillPoly(pic, [tri], (255, 255, 255), cv2.LINE_AA)
    cv2.polylines(pic, [tri], True, (0, 0, 0), 1, cv2.LINE_AA)
    # metre ticks
    span = max(grid.xbound[1] - grid.xbound[0], grid.ybound[1] - grid.ybound[0])
    step = _nice_step(span / 2)
    for x in np.arange(np.ceil(grid.xbound[0] / step) * step, grid.xbound[1] + 1e-6, step):
        c, r = px(x, grid.ybound[1])
        cv2.line(pic, (0, int(round(r))), (6, int(round(r))), (0, 0, 0), 1)
    for y in np.arange(np.ceil(grid.ybound[0] / step) * step, grid.ybound[1] + 1e-6, step):
        c, r = px(grid.xbound[0], y)
        cv2.line(pic, (int(round(c)), height - 1), (int(round(c)), height - 7), (0, 0, 0), 1)
    cv2.rectangle(pic, (0, 0), (width - 1, height - 1), (150, 150, 150), 1)
    head = np.full((TILE_TITLE_H, width, 3), 255, np.uint8)
    _text(head, title, (2, 15), 0.45)
    foot = np.full((16, width, 3), 255, np.uint8)
    _text(foot, f"{grid.xbound[1] - grid.xbound[0]:.0f} x {grid.ybound[1] - grid.ybound[0]:.0f} m, "
                f"ticks {step:.0f} m", (2, 12), 0.36, (90, 90, 90))
    return np.concatenate([head, pic, foot], 0)


def _motion_tile_image(frame: StudioFrame) -> np.ndarray | None:
    mi = frame.bev.get(BevLayer.MOTION_INSTANCES)
    if mi is None:
        return None
    img = mi.at(0).copy()
    g = mi.grid
    from viewers.colors import instance_colors
    for tr in frame.trajectories:
        if len(tr.points) < 2:
            continue
        pts = np.stack([(tr.points[:, 0] - g.xbound[0]) / g.xbound[2] - 0.5,
                        (tr.points[:, 1] - g.ybound[0]) / g.ybound[2] - 0.5], -1)  # tensor (col, row)
        c = tuple(int(v) for v in instance_colors(np.array([tr.instance_id]))[0] // 2)
        cv2.polylines(img, [pts.round().astype(np.int32)], False, c, 1, cv2.LINE_AA)
    return img


def _pad_to(img: np.ndarray, h: int, w: int) -> np.ndarray:
    out = np.full((h, w, 3), 255, np.uint8)
    out[: img.shape[0], : img.shape[1]] = img[:h, :w]
    return out


def _hstack(parts: Sequence[np.ndarray], gap: int = GAP) -> tuple[np.ndarray, list[int]]:
    h = max(p.shape[0] for p in parts)
    xs, out = [], []
    x = 0
    for i, p in enumerate(parts):
        if i:
            out.append(np.full((h, gap, 3), 255, np.uint8))
            x += gap
        xs.append(x)
        out.append(_pad_to(p, h, p.shape[1]))
        x += p.shape[1]
    return np.concatenate(out, 1), xs


def frame_legends(frame: StudioFrame) -> list[lg.Legend]:
    """The legends of what :func:`compose` shows: boxes, then the BEV layers present."""
    allg = lg.all_legends()
    keys = ["pred_boxes", "gt_boxes", BevLayer.DET_HEATMAP.value, BevLayer.MAP_PRED.value,
            BevLayer.MAP_DIFF.value, BevLayer.MOTION_INSTANCES.value]
    return [allg[k] for k in keys if k in ("pred_boxes", "gt_boxes") or BevLayer(k) in frame.bev]


HOW_TO_READ: tuple[str, ...] = (
    "How to read this picture",
    "Solid boxes: objects the model detected; dashed: the ground truth.",
    "Top-down: the same boxes from above (a line from the centre marks the front), the ego car (white) in the "
    "centre, the predicted map beneath.",
    "Heatmap: where object centres are likely (red = sure).",
    "Map: lane dividers, crossings, road edges the model drew; vs GT: green right, red extra, blue missed.",
    "Motion: objects predicted to move, with their tracks into the future.",
    "White triangles: the ego car, pointing forward. One frame = one keyframe (0.5 s).",
)


def _wrap(text: str, width: int, scale: float) -> list[str]:
    lines, cur = [], ""
    for word in text.split():
        trial = f"{cur} {word}".strip()
        if cur and cv2.getTextSize(trial, FONT, scale, 1)[0][0] > width:
            lines.append(cur)
            cur = word
        else:
            cur = trial
    return lines + ([cur] if cur else [])


def how_to_read(frame: StudioFrame, width: int, height: int) -> np.ndarray:
    """A short plain-language guide ``[height, width, 3]`` for people who have not seen the studio."""
    img = np.full((height, width, 3), 255, np.uint8)
    cv2.rectangle(img, (0, 0), (width - 1, height - 1), lg.BORDER_COLOR, 1)
    paragraphs = list(HOW_TO_READ)
    if frame.random_weights:
        paragraphs.append("RANDOM WEIGHTS: no checkpoint was loaded, the predictions are meaningless.")
    y = 20
    for i, par in enumerate(paragraphs):
        scale = 0.48 if i == 0 else 0.4
        for line in _wrap(par, width - 14, scale):
            if y > height - 6:
                return img
            _text(img, line, (7, y), scale, (0, 0, 0) if i == 0 else TEXT)
            y += 17
        y += 8 if i == 0 else 3
    return img


def title_text(frame: StudioFrame, n_total: int | None = None, t0: float | None = None,
               score_threshold: float = 0.3) -> str:
    """``scene   keyframe i / n-1   t = +x.x s   N predicted (score >= s), M GT boxes   map mIoU``."""
    idx = f"keyframe {frame.index_in_scene}" + (f" / {n_total - 1}" if n_total else "")
    t = "" if t0 is None else f"   t = {frame.timestamp - t0:+.1f} s"
    n_pred = len(frame.pred_boxes.above(score_threshold))
    boxes = f"   {n_pred} predicted boxes (score >= {score_threshold:.2f})"
    if frame.gt_boxes is not None:
        boxes += f", {len(frame.gt_boxes)} GT"
    miou = (frame.map_iou or {}).get("mean")
    m = "" if miou is None else f"   map mIoU {miou:.0f}%"
    weights = "   RANDOM WEIGHTS (no checkpoint)" if frame.random_weights else ""
    return f"{frame.scene_name or frame.scene_token}   {idx}{t}{boxes}{m}{weights}"


def compose(frame: StudioFrame, options: VideoOptions = VideoOptions(), n_total: int | None = None,
            t0: float | None = None) -> Composed:
    """The picture of one keyframe (see the module docstring); ``n_total`` keyframes in the scene, ``t0`` the
    timestamp that ``t = 0`` refers to."""
    pred = frame.pred_boxes.above(options.score_threshold)
    gt = frame.gt_boxes
    cams = camera_grid(frame.cameras, pred, gt, options.camera_width)
    tiles: list[tuple[str, np.ndarray]] = []
    shown = [lay for lay in (BevLayer.DET_HEATMAP, BevLayer.MAP_PRED, BevLayer.MAP_DIFF, BevLayer.MOTION_INSTANCES)
             if lay in frame.bev]
    aspect = sum(frame.bev[lay].images.shape[1] / frame.bev[lay].images.shape[2] for lay in shown)  # forward-up w/h
    bh = options.bev_height
    if shown:  # as tall as fits the camera grid's width, at most bev_height
        bh = int(min(bh, (cams.shape[1] - GAP * (len(shown) - 1) - 2 * len(shown)) / aspect))
    if BevLayer.DET_HEATMAP in frame.bev:
        b = frame.bev[BevLayer.DET_HEATMAP]
        tiles.append((BevLayer.DET_HEATMAP.value, bev_tile(b.at(0), b.grid, bh, "detection heatmap")))
    if BevLayer.MAP_PRED in frame.bev:
        b = frame.bev[BevLayer.MAP_PRED]
        tiles.append((BevLayer.MAP_PRED.value, bev_tile(b.at(0), b.grid, bh, "map prediction")))
    if BevLayer.MAP_DIFF in frame.bev:
        b = frame.bev[BevLayer.MAP_DIFF]
        miou = (frame.map_iou or {}).get("mean")
        tiles.append((BevLayer.MAP_DIFF.value, bev_tile(b.at(0), b.grid, bh, "map vs GT" + (
            f" (mIoU {miou:.0f}%)" if miou is not None else ""))))
    motion = _motion_tile_image(frame)
    if motion is not None:
        g = frame.bev[BevLayer.MOTION_INSTANCES].grid
        horizon = lg.horizon_label(frame.n_future) if frame.n_future else "now"
        tiles.append((BevLayer.MOTION_INSTANCES.value, bev_tile(motion, g, bh, f"motion, tracks to {horizon}")))
    bev_row, bev_xs = _hstack([t for _, t in tiles]) if tiles else (np.zeros((0, cams.shape[1], 3), np.uint8), [])
    left_w = max(cams.shape[1], bev_row.shape[1])
    left_h = cams.shape[0] + (GAP + bev_row.shape[0] if tiles else 0)
    td_size = left_h - TILE_TITLE_H
    td = topdown_render(frame, pred, gt, td_size, options.topdown_range_m, options.max_labels)
    td_head = np.full((TILE_TITLE_H, td_size, 3), 255, np.uint8)
    _text(td_head, f"top-down: forward up, ego left on the left, grid {_nice_step(options.topdown_range_m):.0f} m; "
                   f"boxes: solid = predicted, dashed = GT", (2, 15), 0.45)
    width = left_w + GAP + td_size
    legends = frame_legends(frame)
    cw = options.legend_column_width
    legend_w = min(width, len(legends) * (cw + 4) - 4)
    if width - legend_w - GAP < 300:  # no room for the guide: the legends take the whole width
        legend_w = width
    sheet, layout = lg.legend_sheet(legends, legend_w, column_width=cw)
    if legend_w < width:
        guide = how_to_read(frame, width - legend_w - GAP, sheet.shape[0])
        sheet = np.concatenate([sheet, np.full((sheet.shape[0], GAP, 3), 255, np.uint8), guide], 1)
    height = TITLE_H + left_h + GAP + sheet.shape[0]
    H, W = height + height % 2, width + width % 2
    img = np.full((H, W, 3), 255, np.uint8)
    regions: dict[str, tuple[int, int, int, int]] = {}
    # title
    img[:TITLE_H] = (24, 26, 32)
    _text(img, title_text(frame, n_total, t0, options.score_threshold), (10, 27), 0.65, (255, 255, 255), 1)
    regions["title"] = (0, 0, W, TITLE_H)
    y = TITLE_H
    img[y:y + cams.shape[0], :cams.shape[1]] = cams
    regions["cameras"] = (0, y, cams.shape[1], cams.shape[0])
    if tiles:
        yb = y + cams.shape[0] + GAP
        img[yb:yb + bev_row.shape[0], :bev_row.shape[1]] = bev_row
        for (name, t), x in zip(tiles, bev_xs):
            regions[f"bev/{name}"] = (x, yb, t.shape[1], t.shape[0])
    xt = left_w + GAP
    img[y:y + TILE_TITLE_H, xt:xt + td_size] = td_head
    img[y + TILE_TITLE_H:y + TILE_TITLE_H + td_size, xt:xt + td_size] = td
    regions["topdown"] = (xt, y + TILE_TITLE_H, td_size, td_size)
    yl = y + left_h + GAP
    img[yl:yl + sheet.shape[0], :sheet.shape[1]] = sheet
    regions["legend"] = (0, yl, sheet.shape[1], sheet.shape[0])
    return Composed(img, regions)


# ----------------------------------------------------------------------------------------------------------------
# encoding


def h264_available() -> bool:
    """True when the ``imageio-ffmpeg`` wheel (with its libx264 ffmpeg binary) is installed."""
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return False
    return True


class Mp4Writer:
    """Frames ``[H, W, 3]`` RGB uint8 (all the same even size) -> an MP4 at ``path``: H.264 / yuv420p / faststart
    via imageio-ffmpeg when installed (``codec = "h264"``), else OpenCV ``mp4v`` (``codec = "mp4v"``)."""

    def __init__(self, path: str | os.PathLike, fps: float, crf: int = 20) -> None:
        self.path, self.fps, self.crf = str(path), float(fps), int(crf)
        if self.fps <= 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.codec = "h264" if h264_available() else "mp4v"
        self._gen = None
        self._cv = None
        self.size: tuple[int, int] | None = None
        self.count = 0

    def _open(self, w: int, h: int) -> None:
        if self.codec == "h264":
            import imageio_ffmpeg

            self._gen = imageio_ffmpeg.write_frames(
                self.path, (w, h), fps=self.fps, codec="libx264", pix_fmt_in="rgb24", pix_fmt_out="yuv420p",
                macro_block_size=1, quality=None, ffmpeg_log_level="error",
                output_params=["-crf", str(self.crf), "-preset", "medium", "-movflags", "+faststart"])
            self._gen.send(None)
        else:
            warnings.warn("imageio-ffmpeg is not installed: writing MPEG-4 part 2 ('mp4v'), which most browsers "
                          "do not play; `pip install imageio-ffmpeg` for H.264", RuntimeWarning, stacklevel=3)
            self._cv = cv2.VideoWriter(self.path, cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
            if not self._cv.isOpened():
                raise OSError(f"OpenCV cannot write {self.path}")

    def write(self, rgb: np.ndarray) -> None:
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        h, w = rgb.shape[:2]
        if rgb.ndim != 3 or rgb.shape[2] != 3 or h % 2 or w % 2:
            raise ValueError(f"frames must be [H, W, 3] with even H and W, got {rgb.shape}")
        if self.size is None:
            self.size = (w, h)
            self._open(w, h)
        elif self.size != (w, h):
            raise ValueError(f"frame {self.count} is {w}x{h}, the video is {self.size[0]}x{self.size[1]}")
        if self._gen is not None:
            self._gen.send(rgb.tobytes())
        else:
            self._cv.write(rgb[..., ::-1].copy())
        self.count += 1

    def close(self) -> None:
        if self._gen is not None:
            self._gen.close()
            self._gen = None
        if self._cv is not None:
            self._cv.release()
            self._cv = None

    def __enter__(self) -> "Mp4Writer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class ExportResult:
    frames: int
    size: tuple[int, int]
    codec: str
    path: str


def export_video(frames: Iterable[StudioFrame], path: str | os.PathLike, fps: float = 2.0,
                 options: VideoOptions = VideoOptions(), n_total: int | None = None,
                 on_frame: Callable[[StudioFrame, Composed], None] | None = None) -> ExportResult:
    """Compose and encode every frame into ``path`` (written as a temp file beside it, renamed when complete; on
    any error the temp file is removed). ``t = 0`` is the first frame's timestamp. Every picture is padded to the
    size of the first (white)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp.mp4")
    os.close(fd)
    t0 = None
    try:
        with Mp4Writer(tmp, fps) as writer:
            for frame in frames:
                t0 = frame.timestamp if t0 is None else t0
                pic = compose(frame, options, n_total, t0)
                img = pic.image
                if writer.size is not None and (img.shape[1], img.shape[0]) != writer.size:
                    img = _pad_to(img, writer.size[1], writer.size[0])
                writer.write(img)
                if on_frame is not None:
                    on_frame(frame, pic)
            codec, size, count = writer.codec, writer.size, writer.count
        if count == 0:
            raise ValueError("no frames to export")
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return ExportResult(count, size or (0, 0), codec, str(path))


def write_docs_still(frame: StudioFrame, path: str | os.PathLike, options: VideoOptions = VideoOptions(),
                     n_total: int | None = None, t0: float | None = None) -> np.ndarray:
    """Write the composed picture of ``frame`` as a PNG (the docs still); returns it."""
    pic = compose(frame, options, n_total, t0).image
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(pic[..., ::-1])):
        raise OSError(f"could not write {path}")
    return pic


# ----------------------------------------------------------------------------------------------------------------
# beverse export-video


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from beverse.loading import add_runtime_arguments
    from viewers.record_cli import DEFAULT_CHECKPOINT, DEFAULT_DATAROOT, DEFAULT_VERSION

    parser.add_argument("--dataroot", type=Path, default=DEFAULT_DATAROOT)
    parser.add_argument("--version", default=DEFAULT_VERSION)
    parser.add_argument("--config", default="nano", help="model preset")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help=f"weights (default: {DEFAULT_CHECKPOINT} if it exists, else random weights)")
    parser.add_argument("--scene", default=None, help="scene name or token (default: the first scene)")
    parser.add_argument("--samples", default=":", help="keyframe index range A:B in the scene (Python slice)")
    parser.add_argument("--score-threshold", type=float, default=0.3, help="minimum score of drawn boxes")
    parser.add_argument("--fps", type=float, default=2.0, help="frames per second (2 = real time for keyframes)")
    parser.add_argument("--camera-width", type=int, default=VideoOptions.camera_width,
                        help="pixels per camera tile")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: up to 2)")
    parser.add_argument("--out", type=Path, required=True, help="the .mp4 file to write")
    add_runtime_arguments(parser, default_precision="fp32")


def main(args: argparse.Namespace) -> int:
    if args.out.suffix.lower() != ".mp4":
        print(f"error: --out {args.out} must end in .mp4", file=sys.stderr)
        return 2
    if args.fps <= 0 or args.camera_width < 64:
        print("error: --fps must be > 0 and --camera-width >= 64", file=sys.stderr)
        return 2
    import torch
    from tqdm import tqdm

    from beverse.checkpoint import CheckpointError
    from beverse.data.dataset import BEVerseDataset
    from beverse.loading import load_model
    from viewers.dataset_view import DatasetView
    from viewers.pipeline import FramePipeline
    from viewers.record_cli import DEFAULT_CHECKPOINT, parse_range

    torch.set_num_threads(args.threads or min(torch.get_num_threads(), 2))
    checkpoint = args.checkpoint or (DEFAULT_CHECKPOINT if DEFAULT_CHECKPOINT.is_file() else None)
    if checkpoint is None:
        print("WARNING: no checkpoint: exporting predictions of RANDOM WEIGHTS", file=sys.stderr)
    try:
        loaded = load_model(args.config, checkpoint, args.device, args.precision)
    except (KeyError, CheckpointError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        dataset = BEVerseDataset(args.dataroot, args.version, loaded.model.cfg, split=None, train=False)
    except Exception as exc:
        print(f"error: cannot open the dataset at {args.dataroot} ({args.version}): {exc}", file=sys.stderr)
        return 2
    view = DatasetView(dataset)
    try:
        scene = view.scenes()[0] if args.scene is None else view.scene(args.scene)
    except (KeyError, IndexError) as exc:
        names = ", ".join(s.name for s in view.scenes())
        print(f"error: unknown scene {args.scene!r} ({exc}); scenes: {names}", file=sys.stderr)
        return 2
    tokens_all = list(scene.sample_tokens)
    try:
        indices = parse_range(args.samples, len(tokens_all))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    tokens = [tokens_all[i] for i in indices]
    pipeline = FramePipeline(loaded.model, view, random_weights=loaded.random_weights, autocast=loaded.autocast)
    options = VideoOptions(camera_width=args.camera_width, score_threshold=args.score_threshold)
    with tqdm(total=len(tokens), unit="keyframe", desc=f"export-video {scene.name}") as bar:
        result = export_video((pipeline.frame(t) for t in tokens), args.out, args.fps, options,
                              n_total=len(tokens_all), on_frame=lambda *_: bar.update(1))
    print(f"wrote {args.out} ({result.frames} keyframes of {scene.name}, {result.size[0]}x{result.size[1]}, "
          f"{result.codec}, {args.out.stat().st_size / 2 ** 20:.1f} MiB)")
    if result.codec != "h264":
        print("note: not H.264 (install imageio-ffmpeg): browsers may not play it", file=sys.stderr)
    return 0
