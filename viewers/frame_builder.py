"""Model results of one keyframe -> the pieces of a :class:`viewers.frame.StudioFrame` (post-processing included).

A frame is a per-sample :class:`viewers.frame.CameraPart` (:func:`camera_part`; its item-only half, the frustum
geometry, de-normalised images and GT depth maps, is :func:`camera_inputs`, which needs no model output) plus one
:class:`viewers.frame.TaskLayer` per task (:func:`task_layer`: the detection / map / motion post-processing and
layer colouring of that task only), put together by :func:`compose_frame`. The frame pipeline
(:mod:`viewers.pipeline`) caches each piece by what it depends on; :func:`build_frame` builds all at once.

Inputs are one dataset item (unbatched tensors, docs/PAPER_TO_CODE.md §7.3 layout) and a :class:`beverse.model.beverse.StageOutputs`
with batch 1 whose ``depth`` holds the **present frame only** (``[1, 1, N, D, fH, fW]``), ``bev_frames``
``[1, S, C, H, W]`` and the decoder ``outputs`` of the tasks that ran, on ``outputs.grids``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any, Mapping

import numpy as np
import torch

from beverse.config import CAMERA_NAMES, MAP_CLASSES, BEVGrid
from beverse.metrics.map_iou import IntersectionOverUnion
from beverse.model.beverse import BEVerse, StageOutputs
from beverse.model.view_transformer import CameraGeometry
from beverse.postprocess.detection import decode_detections
from beverse.postprocess.display import DISPLAY_DEDUP_OFF, DisplayDedupConfig, dedupe_for_display
from beverse.postprocess.motion import motion_postprocess
from beverse.postprocess.semantic_map import semantic_indices
from viewers import bev_layers
from beverse.data.depth import depth_to_network_input, read_depth_png
from viewers.depth import entropy, expected_depth, probe
from viewers.frame import (BevImage, BevLayer, Boxes, CameraPart, CameraView, DepthProbe, LiftedPoints,
                           StudioFrame, TaskLayer, Trajectory)
from viewers.geometry3d import pixel_to_metric

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
PROBE_CAMERA = "CAM_FRONT"
TRAJECTORY_HEIGHT = 0.5
"""z (metres) at which motion trajectories are drawn."""


@dataclass(frozen=True)
class FrameOptions:
    """How much of the lifted frustum to keep: points with a bin probability >= ``point_threshold``, at most
    ``max_points`` (highest probabilities first); ``display_dedup``: the studio's display-only duplicate removal
    applied to the decoded boxes (:mod:`beverse.postprocess.display`; on by default, ``beverse serve --raw-boxes``
    turns it off; ``beverse eval`` never uses this module)."""

    point_threshold: float = 0.05
    max_points: int = 40_000
    display_dedup: DisplayDedupConfig = DisplayDedupConfig(enabled=True)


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


@dataclass(frozen=True)
class CameraInputs:
    """What the camera part takes from the dataset item alone (no model output): the present frame's frustum
    ``geometry [N, D, fH, fW, 3]`` (ego metres), de-normalised ``images [N, H, W, 3]`` uint8, per-camera network
    intrinsics ``[3, 3]`` and camera-to-ego ``[4, 4]``, GT depth maps (network-input pixels, metres, or None) and the
    GT boxes. Built by :func:`camera_inputs` (the frame pipeline starts it while the image encoder runs)."""

    geometry: np.ndarray
    images: np.ndarray
    intrinsics: list[np.ndarray]
    cam_to_ego: list[np.ndarray]
    gt_depth: list[np.ndarray | None]
    gt_boxes: Boxes | None


def camera_inputs(model: BEVerse, item: Mapping[str, Any]) -> CameraInputs:
    """The item-only half of :func:`camera_part` (see :class:`CameraInputs`)."""
    image_size = tuple(model.cfg.image_encoder.image_size)
    device = model.transformer.depth_values.device
    with torch.no_grad():
        cams = present_geometry(item)
        cams = CameraGeometry(*(t.to(device) for t in (cams.rots, cams.trans, cams.intrins, cams.post_rots,
                                                        cams.post_trans)))
        geometry = _np(model.transformer.geometry(cams)[0]).astype(np.float32)  # [N, D, fH, fW, 3]
    rots, trans = _np(item["rots"])[-1], _np(item["trans"])[-1]
    intrins, post_rots, post_trans = _np(item["intrins"])[-1], _np(item["post_rots"])[-1], _np(item["post_trans"])[-1]
    n = len(CAMERA_NAMES)
    return CameraInputs(geometry=geometry, images=denormalize(item["imgs"][-1]),
                        intrinsics=[network_intrinsic(intrins[i], post_rots[i], post_trans[i]) for i in range(n)],
                        cam_to_ego=[cam_to_ego_matrix(rots[i], trans[i]) for i in range(n)],
                        gt_depth=gt_depth_images(item, image_size), gt_boxes=gt_boxes_of(item))


def camera_part(model: BEVerse, item: Mapping[str, Any], depth: torch.Tensor, bev_frames: torch.Tensor | None,
                context: SampleContext = SampleContext(), options: FrameOptions = FrameOptions(),
                random_weights: bool = False, inputs: CameraInputs | None = None) -> CameraPart:
    """The per-sample part: depth ``[N, D, fH, fW]`` (or ``[1, 1, N, D, fH, fW]``) of the present frame, the
    frames' BEV ``[1, S, C, H, W]`` (feature-norm layer; None to skip); ``inputs``: :func:`camera_inputs` of
    ``item`` when already built."""
    cfg = model.cfg
    meta = item.get("meta", {}) or {}
    image_size = tuple(cfg.image_encoder.image_size)
    bins = _np(model.transformer.depth_values).astype(np.float32)
    d = _np(depth)
    d = d.reshape(d.shape[-4:])  # [N, D, fH, fW]
    inp = inputs if inputs is not None else camera_inputs(model, item)
    geometry, gts = inp.geometry, inp.gt_depth
    exp_d, ent = expected_depth(d, bins), entropy(d)
    cameras = [CameraView(name, inp.images[i], inp.intrinsics[i], inp.cam_to_ego[i], exp_d[i], ent[i], gts[i])
               for i, name in enumerate(CAMERA_NAMES)]
    norm = None
    if bev_frames is not None:
        norm = BevImage(BevLayer.BEV_FEATURE_NORM, bev_layers.feature_norm_rgb(_np(bev_frames)[0]),
                        cfg.view_transformer.grid)
    front = CAMERA_NAMES.index(PROBE_CAMERA)
    centre_probe = probe(PROBE_CAMERA, d[front], geometry[front], bins, (image_size[1] - 1) / 2,
                         (image_size[0] - 1) / 2, image_size, gts[front])
    ts = float(meta.get("timestamp", 0.0))
    return CameraPart(
        sample_token=str(meta.get("sample_token", "")), scene_token=str(meta.get("scene_token", "")),
        scene_name=context.scene_name, index_in_scene=context.index_in_scene,
        timestamp=ts / 1e6 if ts > 1e11 else ts, cameras=cameras, depth=d.astype(np.float32), geometry=geometry,
        bins=bins, image_size=image_size, points=lifted_points(geometry, d, options), gt_boxes=inp.gt_boxes,
        feature_norm=norm, centre_probe=centre_probe, n_future=cfg.n_future, random_weights=random_weights)


def part_probe(part: CameraPart, camera: str, u: float, v: float) -> DepthProbe:
    """The depth distribution at network-input pixel (u, v) of ``camera`` (no model call: the part holds the
    distributions, the frustum and the GT depth). Raises ``KeyError`` for an unknown camera and
    :class:`viewers.depth.PixelOutsideImage`."""
    ci = part.camera_index(camera)
    return probe(camera, part.depth[ci], part.geometry[ci], part.bins, u, v, part.image_size,
                 part.cameras[ci].gt_depth)


def task_layer(model: BEVerse, task: str, output: Any, grid: BEVGrid, item: Mapping[str, Any],
               dedup: DisplayDedupConfig = DISPLAY_DEDUP_OFF) -> TaskLayer:
    """Post-process one task's decoder output on ``grid`` into its layer (``item``: GT of the map task; ``dedup``:
    the display de-duplication of the decoded boxes, off by default)."""
    t0 = time.perf_counter()
    cfg = model.cfg
    layer = TaskLayer(task=task, grid=grid)
    if task == "3dod":
        decoded = decode_detections(output, replace(cfg.head.det, grid=grid))[0]
        dets = dedupe_for_display(decoded, dedup)
        layer.duplicates_removed = int(decoded.scores.shape[0] - dets.scores.shape[0])
        layer.boxes = Boxes.from_bottom_boxes(_np(dets.boxes), _np(dets.labels), _np(dets.scores))
        heat = np.max(np.concatenate([_np(torch.sigmoid(g["heatmap"].float()))[0] for g in output]), 0)
        layer.bev[BevLayer.DET_HEATMAP] = BevImage(BevLayer.DET_HEATMAP, bev_layers.heatmap_rgb(heat)[None], grid)
    elif task == "map":
        pred = _np(semantic_indices(output))[0]
        layer.bev[BevLayer.MAP_PRED] = BevImage(BevLayer.MAP_PRED, bev_layers.map_rgb(pred)[None], grid)
        if item.get("semantic_indices") is not None:
            gt = bev_layers.resample_labels(_np(item["semantic_indices"]).astype(np.int64), cfg.head.map.grid, grid)
            layer.bev[BevLayer.MAP_GT] = BevImage(BevLayer.MAP_GT, bev_layers.map_rgb(gt)[None], grid)
            layer.bev[BevLayer.MAP_DIFF] = BevImage(BevLayer.MAP_DIFF, bev_layers.map_diff_rgb(pred, gt)[None], grid)
            layer.map_iou = map_iou(pred, gt)
    elif task == "motion":
        seg, inst = motion_postprocess(output)
        seg, inst = _np(seg)[0, :, 0], _np(inst)[0]
        layer.bev[BevLayer.MOTION_SEGMENTATION] = BevImage(BevLayer.MOTION_SEGMENTATION,
                                                           bev_layers.segmentation_rgb(seg == 1), grid)
        layer.bev[BevLayer.MOTION_INSTANCES] = BevImage(BevLayer.MOTION_INSTANCES, bev_layers.instances_rgb(inst),
                                                        grid)
        centre = _np(torch.sigmoid(output["instance_center"].float()))[0, :, 0]
        layer.bev[BevLayer.MOTION_CENTERNESS] = BevImage(BevLayer.MOTION_CENTERNESS,
                                                         bev_layers.centerness_rgb(centre), grid)
        if "instance_flow" in output:
            layer.bev[BevLayer.MOTION_FLOW] = BevImage(BevLayer.MOTION_FLOW,
                                                       bev_layers.flows_rgb(_np(output["instance_flow"].float())[0]),
                                                       grid)
        layer.trajectories = trajectories(inst, grid)
    else:
        raise ValueError(f"unknown task {task!r}")
    layer.build_s = time.perf_counter() - t0
    return layer


def compose_frame(part: CameraPart, layers: Mapping[str, TaskLayer], timings: Mapping[str, float] | None = None,
                  counters: Mapping[str, object] | None = None) -> StudioFrame:
    """A :class:`StudioFrame` of a camera part and task layers (no copies: references to the pieces)."""
    bev: dict[BevLayer, BevImage] = {}
    for layer in layers.values():
        bev.update(layer.bev)
    if part.feature_norm is not None:
        bev[BevLayer.BEV_FEATURE_NORM] = part.feature_norm
    det = layers.get("3dod")
    motion = layers.get("motion")
    maps = layers.get("map")
    return StudioFrame(
        sample_token=part.sample_token, scene_token=part.scene_token, scene_name=part.scene_name,
        index_in_scene=part.index_in_scene, timestamp=part.timestamp, cameras=part.cameras,
        pred_boxes=det.boxes if det is not None and det.boxes is not None else Boxes.empty(),
        gt_boxes=part.gt_boxes, points=part.points, bev=bev,
        trajectories=motion.trajectories if motion is not None else [],
        map_iou=maps.map_iou if maps is not None else None, n_future=part.n_future,
        grids={t: l.grid for t, l in layers.items()}, probe=part.centre_probe, timings=dict(timings or {}),
        counters=dict(counters or {}), random_weights=part.random_weights, part=part, layers=dict(layers))


def build_frame(model: BEVerse, item: Mapping[str, Any], out: StageOutputs, context: SampleContext = SampleContext(),
                options: FrameOptions = FrameOptions(), random_weights: bool = False) -> StudioFrame:
    """Everything the viewers draw for one keyframe at once (see the module docstring for the inputs); ``out`` is
    a whole forward's outputs: depth ``[1, S, N, D, fH, fW]`` of which the present (last) frame is drawn."""
    part = camera_part(model, item, out.depth[:, -1], out.bev_frames, context, options, random_weights)
    layers = {task: task_layer(model, task, output, out.grids[task], item, options.display_dedup)
              for task, output in out.outputs.items()}
    return compose_frame(part, layers, out.timings)
