"""2D camera panels for the GUI: the network-input image with projected boxes, beside its expected-depth and
depth-entropy images (turbo colours, upsampled from the ``[fH, fW]`` depth-net grid)."""
from __future__ import annotations

import cv2
import numpy as np

from viewers.colors import GT_BOX_COLOR, class_colors, colormap
from viewers.frame import Boxes, CameraView
from viewers.geometry3d import projected_box_segments

MAX_DEPTH = 60.0
MAX_ENTROPY = float(np.log(59.0))
SEPARATOR = 4


def draw_boxes(image: np.ndarray, cam: CameraView, boxes: Boxes, color: tuple[int, int, int] | None) -> np.ndarray:
    """Projected wireframes on a copy of ``image`` (class colours when ``color`` is None)."""
    out = np.ascontiguousarray(image.copy())
    segs, owner = projected_box_segments(boxes.centers, boxes.sizes, boxes.yaw, cam.cam_to_ego, cam.intrinsic,
                                         image.shape[:2])
    cols = class_colors(boxes.labels[owner]) if color is None else np.tile(color, (len(segs), 1))
    for (a, b), c in zip(segs, cols):
        pa = (int(np.clip(a[0], -1e4, 1e4)), int(np.clip(a[1], -1e4, 1e4)))
        pb = (int(np.clip(b[0], -1e4, 1e4)), int(np.clip(b[1], -1e4, 1e4)))
        cv2.line(out, pa, pb, tuple(int(x) for x in c), 1, cv2.LINE_AA)
    return out


def camera_panel(cam: CameraView, pred: Boxes, gt: Boxes | None, probe_uv: tuple[float, float] | None = None
                 ) -> np.ndarray:
    """``[H, 3 W + 2 sep, 3]`` uint8: image (GT blue, predictions by class, probe pixel as a ring), expected depth,
    entropy."""
    h, w = cam.image.shape[:2]
    img = cam.image
    if gt is not None:
        img = draw_boxes(img, cam, gt, GT_BOX_COLOR)
    img = draw_boxes(img, cam, pred, None)
    if probe_uv is not None:
        cv2.circle(img, (int(round(probe_uv[0])), int(round(probe_uv[1]))), 5, (255, 0, 255), 2)
    exp_d = cv2.resize(colormap(cam.expected_depth, 0.0, MAX_DEPTH), (w, h), interpolation=cv2.INTER_NEAREST)
    ent = cv2.resize(colormap(cam.entropy, 0.0, MAX_ENTROPY), (w, h), interpolation=cv2.INTER_NEAREST)
    sep = np.full((h, SEPARATOR, 3), 255, np.uint8)
    return np.concatenate([img, sep, exp_d, sep, ent], 1)
