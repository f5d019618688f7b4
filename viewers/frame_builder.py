"""Model results of one keyframe -> :class:`viewers.frame.StudioFrame` (post-processing included).

Inputs are one dataset item (unbatched tensors, spec 7.3 layout) and a :class:`beverse.model.beverse.StageOutputs`
with batch 1 whose ``depth`` holds the **present frame only** (``[1, 1, N, D, fH, fW]``), ``bev_frames``
``[1, S, C, H, W]`` and the decoder ``outputs`` of the tasks that ran, on ``outputs.grids``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Mapping

import numpy as np
import torch

from beverse.config import CAMERA_NAMES, MAP_CLASSES, BEVGrid
from beverse.metrics.map_iou import IntersectionOverUnion
from beverse.model.beverse import BEVerse, StageOutputs
from beverse.model.view_transformer import CameraGeometry
from beverse.postprocess.detection import decode_detections
from beverse.postprocess.motion import motion_postprocess
from beverse.postprocess.semantic_map import semantic_indices
from viewers import bev_layers
from beverse.data.depth import depth_to_network_input, read_depth_png
from viewers.depth import entropy, expected_depth, probe
from viewers.frame import (BevImage, BevLayer, Boxes, CameraView, LiftedPoints, StudioFrame, Trajectory)
from viewers.geometry3d import pixel_to_metric

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
PROBE_CAMERA = "CAM_FRONT"
TRAJECTORY_HEIGHT = 0.5
"""z (metres) at which motion trajectories are drawn."""


@dataclass(frozen=True)
class FrameOptions:
    """How much of the lifted frustum to keep: points with a bin probability >= ``point_threshold``, at most
    ``max_points`` (highest probabilities first)."""

    point_threshold: float = 0.05
    max_points: int = 40_000


@dataclass(frozen=True)
class SampleContext:
    """Where a keyframe sits: scene name and its index in the scene."""

    scene_name: str = ""
    index_in_scene: int = 0


def _np(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def denormalize(imgs: torch.Tensor) -> np.ndarray:
    """ImageNet-normalised ``[..., 3, H, W]`` -> RGB uint8 ``[..., H, W, 3]``."""
    x = np.moveaxis(_np(imgs).astype(np.float32), -3, -1)
    return ((x * IMAGENET_STD + IMAGENET_MEAN).clip(0, 1) * 255.0 + 0.5).astype(np.uint8)


def network_intrinsic(intrin: np.ndarray, post_rot: np.ndarray, post_trans: np.ndarray) -> np.ndarray:
    """Pinhole K of the network-input image: ``post_rot @ K`` plus ``post_trans`` on the principal point."""
    k = np.asarray(post_rot, np.float64) @ np.asarray(intrin, np.float64)
    k[:2, 2] += np.asarray(post_trans, np.float64)[:2]
    return k.astype(np.float32)


def cam_to_ego_matrix(rot: np.ndarray, tran: np.ndarray) -> np.ndarray:
    m = np.eye(4, dtype=np.float32)
    m[:3, :3], m[:3, 3] = rot, tran
    return m


def present_geometry(item: Mapping[str, Any]) -> CameraGeometry:
    """Calibration of the present frame with leading dims ``[1, N]``."""
    return CameraGeometry(*(torch.as_tensor(item[k])[-1:].float()
                            for k in ("rots", "trans", "intrins", "post_rots", "post_trans")))


def depth_paths(meta: Mapping[str, Any]) -> list[str | None]:
    """Depth PNG path per camera (``CAMERA_NAMES`` order) of the present frame from a dataset item's meta
    (``depth_paths``: one ``{camera: path | None}`` per input frame, or one dict / list for the present frame)."""
    raw = meta.get("depth_paths") or {}
    if isinstance(raw, (list, tuple)) and raw and isinstance(raw[-1], Mapping):
        raw = raw[-1]  # one dict per input frame: the present frame is the last
    if isinstance(raw, Mapping):
        return [raw.get(c) for c in CAMERA_NAMES]
    raw = list(raw)
    return [raw[i] if i < len(raw) else None for i in range(len(CAMERA_NAMES))]


def gt_depth_images(item: Mapping[str, Any], image_size: tuple[int, int]) -> list[np.ndarray | None]:
    """GT depth of every camera resampled to network-input pixels (metres, 0 = unknown), None without a PNG."""
    out: list[np.ndarray | None] = []
    post_rots, post_trans = _np(item["post_rots"])[-1], _np(item["post_trans"])[-1]
    for i, path in enumerate(depth_paths(item.get("meta", {}))):
        d = read_depth_png(path) if path else None
        out.append(None if d is None else depth_to_network_input(d, post_rots[i], post_trans[i], image_size))
    return out


def lifted_points(geometry: np.ndarray, depth: np.ndarray, options: FrameOptions) -> LiftedPoints:
    """Frustum points ``[N, D, fH, fW, 3]`` and probabilities ``[N, D, fH, fW]`` -> kept points: every bin with
    probability >= ``point_threshold`` plus the most likely bin of each pixel, at most ``max_points``."""
    best = depth == depth.max(axis=1, keepdims=True)  # the most likely bin of every pixel is always kept
    prob = depth.reshape(-1)
    cam = np.broadcast_to(np.arange(depth.shape[0]).reshape(-1, 1, 1, 1), depth.shape).reshape(-1)
    keep = np.nonzero((prob >= options.point_threshold) | best.reshape(-1))[0]
    if keep.size > options.max_points:
        keep = keep[np.argpartition(-prob[keep], options.max_points - 1)[: options.max_points]]
    return LiftedPoints(geometry.reshape(-1, 3)[keep].astype(np.float32), prob[keep].astype(np.float32),
                        cam[keep].astype(np.int64))


def map_iou(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Per-class IoU (percent) of one sample, cells labelled :data:`bev_layers.IGNORE` left out; ``mean`` over the
    foreground classes."""
    metric = IntersectionOverUnion(len(MAP_CLASSES), ignore_index=bev_layers.IGNORE)
    metric.update(torch.as_tensor(pred, dtype=torch.long), torch.as_tensor(gt, dtype=torch.long))
    ious = metric.compute().numpy() * 100.0
    out = {name: float(v) for name, v in zip(MAP_CLASSES, ious)}
    out["mean"] = float(ious[1:].mean())
    return out


def trajectories(instance: np.ndarray, grid: BEVGrid) -> list[Trajectory]:
    """Consistent instance ids ``[T, H, W]`` -> centre track of every id of frame 0 (ego metres)."""
    out = []
    for iid in (int(i) for i in np.unique(instance[0]) if i != 0):
        steps, pts = [], []
        for t, frame in enumerate(instance):
            rows, cols = np.nonzero(frame == iid)
            if rows.size:
                xy = pixel_to_metric(rows.mean(), cols.mean(), grid)
                steps.append(t)
                pts.append([xy[0], xy[1], TRAJECTORY_HEIGHT])
        out.append(Trajectory(iid, np.asarray(pts, np.float32), np.asarray(steps, np.int64)))
    return out


def gt_boxes_of(item: Mapping[str, Any]) -> Boxes | None:
    if item.get("gt_boxes") is None:
        return None
    boxes = _np(item["gt_boxes"]).reshape(-1, 9)
    labels = _np(item.get("gt_labels", np.zeros(len(boxes), np.int64))).reshape(-1)
    keep = labels >= 0
    return Boxes.from_bottom_boxes(boxes[keep], labels[keep])


def build_frame(model: BEVerse, item: Mapping[str, Any], out: StageOutputs, context: SampleContext = SampleContext(),
                options: FrameOptions = FrameOptions(), random_weights: bool = False) -> StudioFrame:
    """Everything the viewers draw for one keyframe (see the module docstring for the inputs)."""
    cfg = model.cfg
    meta = item.get("meta", {}) or {}
    image_size = tuple(cfg.image_encoder.image_size)
    bins = model.transformer.depth_values.detach().cpu().numpy()
    depth = _np(out.depth)[0, -1]  # [N, D, fH, fW]
    with torch.no_grad():
        geometry = model.transformer.geometry(present_geometry(item))[0].cpu().numpy()  # [N, D, fH, fW, 3]
    images = denormalize(item["imgs"][-1])
    rots, trans = _np(item["rots"])[-1], _np(item["trans"])[-1]
    intrins, post_rots, post_trans = _np(item["intrins"])[-1], _np(item["post_rots"])[-1], _np(item["post_trans"])[-1]
    exp_d, ent = expected_depth(depth, bins), entropy(depth)
    gts = gt_depth_images(item, image_size)
    cameras = [CameraView(name, images[i], network_intrinsic(intrins[i], post_rots[i], post_trans[i]),
                          cam_to_ego_matrix(rots[i], trans[i]), exp_d[i], ent[i], gts[i])
               for i, name in enumerate(CAMERA_NAMES)]

    grids = dict(out.grids)
    bev: dict[BevLayer, BevImage] = {}
    pred_boxes = Boxes.empty()
    if "3dod" in out.outputs:
        det_grid = grids["3dod"]
        dets = decode_detections(out.outputs["3dod"], replace(cfg.head.det, grid=det_grid))[0]
        pred_boxes = Boxes.from_bottom_boxes(_np(dets.boxes), _np(dets.labels), _np(dets.scores))
        heat = np.max(np.concatenate([_np(torch.sigmoid(g["heatmap"]))[0] for g in out.outputs["3dod"]]), 0)
        bev[BevLayer.DET_HEATMAP] = BevImage(BevLayer.DET_HEATMAP, bev_layers.heatmap_rgb(heat)[None], det_grid)

    iou = None
    if "map" in out.outputs:
        map_grid = grids["map"]
        pred = _np(semantic_indices(out.outputs["map"]))[0]
        bev[BevLayer.MAP_PRED] = BevImage(BevLayer.MAP_PRED, bev_layers.map_rgb(pred)[None], map_grid)
        if item.get("semantic_indices") is not None:
            gt = bev_layers.resample_labels(_np(item["semantic_indices"]).astype(np.int64), cfg.head.map.grid, map_grid)
            bev[BevLayer.MAP_GT] = BevImage(BevLayer.MAP_GT, bev_layers.map_rgb(gt)[None], map_grid)
            bev[BevLayer.MAP_DIFF] = BevImage(BevLayer.MAP_DIFF, bev_layers.map_diff_rgb(pred, gt)[None], map_grid)
            iou = map_iou(pred, gt)

    trajs: list[Trajectory] = []
    if "motion" in out.outputs:
        mgrid = grids["motion"]
        preds = out.outputs["motion"]
        seg, inst = motion_postprocess(preds)
        seg, inst = _np(seg)[0, :, 0], _np(inst)[0]
        bev[BevLayer.MOTION_SEGMENTATION] = BevImage(BevLayer.MOTION_SEGMENTATION,
                                                     bev_layers.segmentation_rgb(seg == 1), mgrid)
        bev[BevLayer.MOTION_INSTANCES] = BevImage(BevLayer.MOTION_INSTANCES, bev_layers.instances_rgb(inst), mgrid)
        centre = _np(torch.sigmoid(preds["instance_center"]))[0, :, 0]
        bev[BevLayer.MOTION_CENTERNESS] = BevImage(BevLayer.MOTION_CENTERNESS, bev_layers.centerness_rgb(centre), mgrid)
        if "instance_flow" in preds:
            bev[BevLayer.MOTION_FLOW] = BevImage(BevLayer.MOTION_FLOW,
                                                 bev_layers.flows_rgb(_np(preds["instance_flow"])[0]), mgrid)
        trajs = trajectories(inst, mgrid)

    if out.bev_frames is not None:
        bev[BevLayer.BEV_FEATURE_NORM] = BevImage(BevLayer.BEV_FEATURE_NORM,
                                                  bev_layers.feature_norm_rgb(_np(out.bev_frames)[0]),
                                                  cfg.view_transformer.grid)

    front = CAMERA_NAMES.index(PROBE_CAMERA)
    centre_probe = probe(PROBE_CAMERA, depth[front], geometry[front], bins, (image_size[1] - 1) / 2,
                         (image_size[0] - 1) / 2, image_size, gts[front])
    ts = meta.get("timestamp", 0.0)
    return StudioFrame(
        sample_token=str(meta.get("sample_token", "")), scene_token=str(meta.get("scene_token", "")),
        scene_name=context.scene_name, index_in_scene=context.index_in_scene,
        timestamp=float(ts) / 1e6 if float(ts) > 1e11 else float(ts),
        cameras=cameras, pred_boxes=pred_boxes, gt_boxes=gt_boxes_of(item),
        points=lifted_points(geometry, depth, options), bev=bev, trajectories=trajs, map_iou=iou,
        n_future=cfg.n_future, grids=grids, probe=centre_probe, timings=dict(out.timings),
        random_weights=random_weights,
    )
