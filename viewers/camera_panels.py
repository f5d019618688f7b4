"""2D camera panels for the GUI: the network-input image with projected boxes (predictions solid in their class
colour, GT dashed in the lighter GT colour of its class: :func:`viewers.legend.gt_class_colors`), beside its
expected-depth and depth-entropy images (turbo colours, upsampled from the ``[fH, fW]`` depth-net grid)."""
from __future__ import annotations

import cv2
import numpy as np

from viewers.colors import class_colors, colormap
from viewers.frame import Boxes, CameraView
from viewers.geometry3d import projected_box_segments

MAX_DEPTH = 60.0
MAX_ENTROPY = float(np.log(59.0))
SEPARATOR = 4


def draw_boxes(image: np.ndarray, boxes: Boxes, cam_to_ego: np.ndarray, intrinsic: np.ndarray, *,
               color: tuple[int, int, int] | None = None, gt: bool = False, thickness: int = 1) -> np.ndarray:
    """Wireframes of ``boxes`` (ego frame, metres) projected into a copy of the RGB ``image`` of the pinhole camera
    ``(cam_to_ego [4, 4], intrinsic [3, 3])``, anti-aliased lines ``thickness`` px wide: solid in class colours when
    ``color`` is None (one colour otherwise); ``gt``: dashed in the GT class colours (:data:`viewers.legend.GT_DASH_PX`).
    The one box drawer of every camera picture (GUI panels, video, README figures)."""
    from viewers import legend as lg  # legend reads this module's constants

    out = np.ascontiguousarray(image.copy())
    segs, owner = projected_box_segments(boxes.centers, boxes.sizes, boxes.yaw, cam_to_ego, intrinsic,
                                         image.shape[:2])
    if gt:
        segs, owner = lg.dashed_segments(segs, *lg.GT_DASH_PX, owner=owner)
    if not len(segs):
        return out
    if color is not None:
        cols = np.tile(np.asarray(color, np.uint8), (len(segs), 1))
    else:
        cols = lg.gt_class_colors(boxes.labels[owner]) if gt else class_colors(boxes.labels[owner])
    pts = np.clip(np.round(segs), -1e4, 1e4).astype(np.int32).reshape(-1, 2, 1, 2)  # [k, 2 ends, 1, xy]
    uniq, which = np.unique(cols.reshape(-1, 3), axis=0, return_inverse=True)
    for k, c in enumerate(uniq):
        cv2.polylines(out, list(pts[which.reshape(-1) == k]), False, tuple(int(x) for x in c), thickness,
                      cv2.LINE_AA)
    return out


def draw_gt_and_predictions(image: np.ndarray, cam_to_ego: np.ndarray, intrinsic: np.ndarray, pred: Boxes,
                            gt: Boxes | None, thickness: int = 1) -> np.ndarray:
    """:func:`draw_boxes` of ``gt`` (dashed, GT colours) and then of ``pred`` (solid, class colours) on top."""
    out = image if gt is None else draw_boxes(image, gt, cam_to_ego, intrinsic, gt=True, thickness=thickness)
    return draw_boxes(out, pred, cam_to_ego, intrinsic, thickness=thickness)


def gt_image(cam: CameraView, gt: Boxes | None) -> np.ndarray:
    """The camera's image with ``gt`` drawn (dashed), or the image itself when there is no GT."""
    return cam.image if gt is None else draw_boxes(cam.image, gt, cam.cam_to_ego, cam.intrinsic, gt=True)


def depth_strip(cam: CameraView) -> np.ndarray:
    """``[H, 2 W + 2 sep, 3]``: separator, expected depth, separator, entropy (turbo, upsampled to the image)."""
    h, w = cam.image.shape[:2]
    exp_d = cv2.resize(colormap(cam.expected_depth, 0.0, MAX_DEPTH), (w, h), interpolation=cv2.INTER_NEAREST)
    ent = cv2.resize(colormap(cam.entropy, 0.0, MAX_ENTROPY), (w, h), interpolation=cv2.INTER_NEAREST)
    sep = np.full((h, SEPARATOR, 3), 255, np.uint8)
    return np.concatenate([sep, exp_d, sep, ent], 1)


def camera_panel(cam: CameraView, pred: Boxes, gt: Boxes | None, probe_uv: tuple[float, float] | None = None,
                 strip: np.ndarray | None = None, base: np.ndarray | None = None) -> np.ndarray:
    """``[H, 3 W + 2 sep, 3]`` uint8: image (GT dashed in GT class colours, predictions solid by class, probe pixel
    as a ring), expected depth, entropy. ``strip``: :func:`depth_strip` of ``cam`` and ``base``: the image with
    ``gt`` drawn, when the caller keeps them (they depend on the sample only)."""
    img = base if base is not None else gt_image(cam, gt)
    img = draw_boxes(img, pred, cam.cam_to_ego, cam.intrinsic)
    if probe_uv is not None:
        cv2.circle(img, (int(round(probe_uv[0])), int(round(probe_uv[1]))), 5, (255, 0, 255), 2)
    return np.concatenate([img, strip if strip is not None else depth_strip(cam)], 1)
