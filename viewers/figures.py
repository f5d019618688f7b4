"""Static pictures for the docs: a sample of the data (GT boxes + map projected into the 6 cameras, BEV labels) and
a sample of the model's predictions (cameras with predicted boxes, BEV map and motion).

``python -m viewers.figures data --dataroot sample_data --out docs/data_sample.png``
``python -m viewers.figures predict --dataroot sample_data --checkpoint sample_data/checkpoints/nano.pth --out docs/prediction_sample.png``
``python -m viewers.figures training --log training/nano_ft10k_log.jsonl --total 10000 --out docs/training_nano_ft10k.png``
(loss curves of a training log: :mod:`viewers.training_curves`)
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np
import torch

from beverse.config import CAMERA_NAMES, MAP_CLASSES, BEVGrid, get_config
from viewers import bev_layers
from viewers.camera_panels import draw_boxes, draw_gt_and_predictions
from viewers.colors import class_color
from viewers.frame import Boxes, StudioFrame
from viewers.frame_builder import cam_to_ego_matrix, denormalize, gt_boxes_of, network_intrinsic
from viewers.geometry3d import box_corners, cell_centers, project_to_image

PANEL_GAP = 4
FONT = cv2.FONT_HERSHEY_SIMPLEX


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.rectangle(out, (0, 0), (min(out.shape[1], 9 * len(text) + 10), 20), (0, 0, 0), -1)
    cv2.putText(out, text, (5, 15), FONT, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def draw_map_points(img: np.ndarray, indices: np.ndarray, grid: BEVGrid, cam_to_ego: np.ndarray,
                    intrinsic: np.ndarray) -> np.ndarray:
    """Map label cells (class > 0) as ground points (z = 0, ego frame) projected into the image."""
    xs, ys = cell_centers(grid)
    rows, cols = np.nonzero((indices > 0) & (indices < len(MAP_CLASSES)))
    if rows.size == 0:
        return img
    pts = np.stack([xs[cols], ys[rows], np.zeros(rows.size)], -1)
    uv, z = project_to_image(pts, cam_to_ego, intrinsic)
    h, w = img.shape[:2]
    ok = (z > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    out = img.copy()
    colours = bev_layers.map_rgb(indices[rows[ok], cols[ok]])
    uu, vv = uv[ok, 0].astype(int), uv[ok, 1].astype(int)
    out[vv, uu] = (0.35 * out[vv, uu] + 0.65 * colours).astype(np.uint8)
    return out


def _camera_grid(panels: list[np.ndarray]) -> np.ndarray:
    h, w = panels[0].shape[:2]
    gap = np.full((h, PANEL_GAP, 3), 255, np.uint8)
    rows = [np.concatenate([panels[i], gap, panels[i + 1], gap, panels[i + 2]], 1) for i in (0, 3)]
    return np.concatenate([rows[0], np.full((PANEL_GAP, rows[0].shape[1], 3), 255, np.uint8), rows[1]], 0)


def _bev_boxes(img: np.ndarray, boxes: Boxes, grid: BEVGrid, colour: tuple[int, int, int] | None = None) -> np.ndarray:
    """Box footprints drawn on a BEV image in tensor layout ``[H = y, W = x]``."""
    out = img.copy()
    if len(boxes.centers) == 0:
        return out
    corners = box_corners(boxes.centers, boxes.sizes, boxes.yaw)[:, :4, :2]  # bottom 4 corners
    col = (corners[..., 0] - grid.xbound[0]) / grid.xbound[2]
    row = (corners[..., 1] - grid.ybound[0]) / grid.ybound[2]
    for i, (c, r) in enumerate(zip(col, row)):
        poly = np.stack([c, r], -1).round().astype(np.int32)
        cv2.polylines(out, [poly], True, colour or class_color(int(boxes.labels[i])), 1, cv2.LINE_AA)
    return out


def _fit(img: np.ndarray, height: int) -> np.ndarray:
    scale = height / img.shape[0]
    return cv2.resize(img, (int(round(img.shape[1] * scale)), height), interpolation=cv2.INTER_NEAREST)


def _cameras_of(item: Mapping[str, Any]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    images = denormalize(item["imgs"][-1])
    out = []
    for i in range(len(CAMERA_NAMES)):
        k = network_intrinsic(np.asarray(item["intrins"][-1][i]), np.asarray(item["post_rots"][-1][i]),
                              np.asarray(item["post_trans"][-1][i]))
        out.append((images[i], cam_to_ego_matrix(np.asarray(item["rots"][-1][i]), np.asarray(item["trans"][-1][i])), k))
    return out


def data_figure(item: Mapping[str, Any], map_grid: BEVGrid, motion_grid: BEVGrid) -> np.ndarray:
    """6 cameras with GT boxes and map labels projected, beside the BEV map labels and present motion instances."""
    gt = gt_boxes_of(item) or Boxes.empty()
    indices = np.asarray(item["semantic_indices"])
    panels = []
    for name, (img, c2e, k) in zip(CAMERA_NAMES, _cameras_of(item)):
        img = draw_map_points(img, indices, map_grid, c2e, k)
        panels.append(_label(draw_boxes(img, gt, c2e, k, thickness=2), name))
    cams = _camera_grid(panels)
    bev_map = _bev_boxes(bev_layers.map_rgb(indices), gt, map_grid)
    inst = np.asarray(item["motion_instance"])[0]
    bev_motion = _bev_boxes(bev_layers.instances_rgb(np.where(inst == 255, 0, inst)), gt, motion_grid)
    h = cams.shape[0]
    tiles = [_label(_fit(bev_layers.forward_up(bev_map), h), "map GT + boxes"),
             _label(_fit(bev_layers.forward_up(bev_motion), h), "motion GT (t)")]
    return _hstack([cams] + tiles)


def _hstack(parts: list[np.ndarray]) -> np.ndarray:
    h = max(p.shape[0] for p in parts)
    parts = [np.pad(p, ((0, h - p.shape[0]), (0, 0), (0, 0)), constant_values=255) for p in parts]
    gap = np.full((h, PANEL_GAP, 3), 255, np.uint8)
    out = [parts[0]]
    for p in parts[1:]:
        out += [gap, p]
    return np.concatenate(out, 1)


def prediction_figure(frame: StudioFrame, item: Mapping[str, Any], score_threshold: float = 0.3,
                      future_step: int | None = None) -> np.ndarray:
    """Cameras with predicted boxes (solid, class colours) and GT boxes (dashed, the lighter class colour), drawn as
    the studio and ``beverse export-video`` draw them; BEV map prediction vs GT; motion instances with future
    trajectories; the legends of all of it in a strip below."""
    from viewers import legend as lg
    from viewers.frame import BevLayer

    keep = frame.pred_boxes.scores >= score_threshold
    pred = Boxes(*(getattr(frame.pred_boxes, f)[keep] for f in ("centers", "sizes", "yaw", "velocity", "labels", "scores")))
    gt = frame.gt_boxes or Boxes.empty()
    panels = []
    for cam in frame.cameras:
        panels.append(_label(draw_gt_and_predictions(cam.image, cam.cam_to_ego, cam.intrinsic, pred, gt, thickness=2),
                             cam.name))
    cams = _camera_grid(panels)
    h = cams.shape[0]
    tiles = []
    if BevLayer.MAP_PRED in frame.bev:
        mp = frame.bev[BevLayer.MAP_PRED]
        tiles.append(_label(_fit(bev_layers.forward_up(_bev_boxes(mp.images[0], pred, mp.grid)), h), "map pred"))
        if BevLayer.MAP_GT in frame.bev:
            iou = frame.map_iou or {}
            title = "map GT" + (f" (mIoU {iou['miou']:.0f})" if "miou" in iou else "")
            tiles.append(_label(_fit(bev_layers.forward_up(frame.bev[BevLayer.MAP_GT].images[0]), h), title))
    if BevLayer.MOTION_INSTANCES in frame.bev:
        mi = frame.bev[BevLayer.MOTION_INSTANCES]
        img = mi.images[0 if future_step is None else future_step].copy()
        g = mi.grid
        for traj in frame.trajectories:
            pts = np.stack([(traj.points[:, 0] - g.xbound[0]) / g.xbound[2],
                            (traj.points[:, 1] - g.ybound[0]) / g.ybound[2]], -1).round().astype(np.int32)
            cv2.polylines(img, [pts], False, (0, 0, 0), 1, cv2.LINE_AA)
            cv2.circle(img, tuple(int(v) for v in pts[-1]), 1, (255, 0, 0), -1)
        tiles.append(_label(_fit(bev_layers.forward_up(img), h), "motion + trajectories"))
    top = _hstack([cams] + tiles)
    keys = ["pred_boxes", "gt_boxes"] + [k.value for k in (BevLayer.MAP_PRED, BevLayer.MOTION_INSTANCES)
                                         if k in frame.bev]
    legends = [lg.legend_for(k) for k in keys]
    if BevLayer.MOTION_INSTANCES in frame.bev:
        legends.append(lg.Legend("trajectories", "future trajectories", (lg.Swatch("path", (0, 0, 0), "solid"),
                                 lg.Swatch("last future step", (255, 0, 0), "fill")),
                                 note="instance centres over the future frames"))
    sheet, _ = lg.legend_sheet(legends, top.shape[1], column_width=300)
    gap = np.full((PANEL_GAP, top.shape[1], 3), 255, np.uint8)
    return np.concatenate([top, gap, sheet], 0)


def _dataset(args: argparse.Namespace, config_name: str):
    from beverse.data.dataset import BEVerseDataset
    from beverse.evaluate import resolve_version

    cfg = get_config(config_name)
    return cfg, BEVerseDataset(args.dataroot, resolve_version(args.dataroot, args.version), cfg, args.split, train=False)


def _write(path: str, rgb: np.ndarray) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
    print(f"wrote {path} ({rgb.shape[1]}x{rgb.shape[0]})")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m viewers.figures", description=__doc__.splitlines()[0])
    p.add_argument("kind", choices=["data", "predict", "training"])
    p.add_argument("--dataroot", default="sample_data")
    p.add_argument("--version", default=None)
    p.add_argument("--split", default=None)
    p.add_argument("--config", default=None, help="preset (data: tiny for full-size images; predict: nano)")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--index", type=int, default=20, help="sample index in the dataset")
    p.add_argument("--score", type=float, default=0.3)
    p.add_argument("--log", action="append", default=[], help="training: a log.jsonl (repeat to merge, oldest first)")
    p.add_argument("--total", type=int, default=None, help="training: the schedule length the x axes span")
    p.add_argument("--title", default=None, help="training: the picture's title")
    p.add_argument("--mark", action="append", default=[], metavar="ITER=LABEL",
                   help="training: a dashed vertical at ITER named LABEL (repeatable)")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    if args.kind == "training":
        from beverse.train_log import read_log
        from viewers.training_curves import training_figure

        if not args.log:
            p.error("training needs --log")
        try:
            marks = [(int(m.split("=", 1)[0]), m.split("=", 1)[1]) for m in args.mark]
        except (ValueError, IndexError):
            p.error("--mark takes ITER=LABEL, e.g. 400='24 scenes'")
        try:
            rows = read_log(*args.log)
            _write(args.out, training_figure(rows, args.total, args.title, marks=marks))
        except (OSError, ValueError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        return 0
    if args.kind == "data":
        cfg, ds = _dataset(args, args.config or "tiny")
        item = ds[args.index]
        _write(args.out, data_figure(item, cfg.head.map.grid, cfg.head.motion.grid))
        return 0
    from beverse.checkpoint import load_checkpoint
    from beverse.data.dataset import collate
    from beverse.model.beverse import BEVerse
    from viewers.frame_builder import SampleContext, build_frame

    cfg, ds = _dataset(args, args.config or "nano")
    model = BEVerse(cfg).eval()
    if args.checkpoint:
        load_checkpoint(model, args.checkpoint)
    item = ds[args.index]
    with torch.inference_mode():
        out = model(collate([item]))
    frame = build_frame(model, item, out, SampleContext(), random_weights=args.checkpoint is None)
    _write(args.out, prediction_figure(frame, item, args.score))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
