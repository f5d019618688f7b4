"""BEV arrays -> RGB textures (numpy), one function per layer kind.

Input maps are in tensor layout ``[..., H = y, W = x]``; outputs ``[..., H, W, 3]`` uint8 in the same layout.
"""
from __future__ import annotations

import numpy as np

from beverse.config import BEVGrid
from viewers.colors import DIFF_COLORS, MAP_COLORS, colormap, flow_to_rgb, instance_colors
from viewers.geometry3d import cell_centers

IGNORE = 255
"""Map label value of cells without ground truth (outside the labelled grid)."""

MOTION_FOREGROUND_COLOR = (30, 110, 230)


def heatmap_rgb(heat: np.ndarray) -> np.ndarray:
    """Probabilities ``[H, W]`` in [0, 1] -> turbo colours."""
    return colormap(heat, 0.0, 1.0)


def map_rgb(indices: np.ndarray) -> np.ndarray:
    """Map class indices ``[H, W]`` (0..3, 255 = no label) -> class colours (no label = light grey)."""
    lut = np.zeros((256, 3), np.uint8)
    lut[:] = (200, 200, 200)
    lut[: len(MAP_COLORS)] = np.asarray(MAP_COLORS, np.uint8)
    return lut[np.asarray(indices, np.int64).clip(0, 255)]


def map_diff_rgb(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Prediction vs GT indices ``[H, W]`` -> agreement colours (see :data:`viewers.colors.DIFF_COLORS`)."""
    pred, gt = np.asarray(pred), np.asarray(gt)
    out = np.empty((*pred.shape, 3), np.uint8)
    out[:] = DIFF_COLORS["agree_background"]
    fg_p, fg_g = pred > 0, (gt > 0) & (gt != IGNORE)
    out[fg_p & fg_g & (pred == gt)] = DIFF_COLORS["true_positive"]
    out[fg_p & fg_g & (pred != gt)] = DIFF_COLORS["wrong_class"]
    out[fg_p & (gt == 0)] = DIFF_COLORS["false_positive"]
    out[~fg_p & fg_g] = DIFF_COLORS["false_negative"]
    out[gt == IGNORE] = (200, 200, 200)
    return out


def segmentation_rgb(fg: np.ndarray) -> np.ndarray:
    """Foreground mask ``[..., H, W]`` -> blue on white."""
    out = np.full((*fg.shape, 3), 255, np.uint8)
    out[np.asarray(fg, bool)] = MOTION_FOREGROUND_COLOR
    return out


def instances_rgb(ids: np.ndarray) -> np.ndarray:
    """Instance ids ``[..., H, W]`` -> instance colours, background white."""
    return instance_colors(ids)


def centerness_rgb(centerness: np.ndarray) -> np.ndarray:
    """Centerness probabilities ``[..., H, W]`` -> turbo colours."""
    return colormap(centerness, 0.0, 1.0)


def flows_rgb(flow: np.ndarray) -> np.ndarray:
    """Flows ``[T, 2, H, W]`` (row, col pixels) -> colour wheel ``[T, H, W, 3]`` with one shared magnitude scale."""
    mag = np.sqrt((np.asarray(flow, np.float32) ** 2).sum(1))
    norm = max(float(mag.max()) if mag.size else 0.0, 1e-6)
    return np.stack([flow_to_rgb(f, norm) for f in flow])


def feature_norm_rgb(bev_frames: np.ndarray) -> np.ndarray:
    """Per-frame BEV features ``[S, C, H, W]`` -> L2 norm over C, one shared colour scale ``[S, H, W, 3]``."""
    norm = np.sqrt((np.asarray(bev_frames, np.float32) ** 2).sum(1))
    hi = max(float(np.percentile(norm, 99.5)) if norm.size else 0.0, 1e-6)
    return colormap(norm, 0.0, hi, cmap=2)  # cv2.COLORMAP_JET


def resample_labels(labels: np.ndarray, source: BEVGrid, target: BEVGrid, fill: int = IGNORE) -> np.ndarray:
    """Nearest-neighbour resampling of a label map ``[H_s, W_s]`` from ``source`` onto ``target`` cell centres;
    target cells outside the source grid get ``fill``. Identity when the grids are equal."""
    if source == target:
        return np.asarray(labels).copy()
    xs, ys = cell_centers(target)
    cols = np.floor((xs - source.xbound[0]) / source.xbound[2]).astype(np.int64)
    rows = np.floor((ys - source.ybound[0]) / source.ybound[2]).astype(np.int64)
    h, w = labels.shape
    ok_c, ok_r = (cols >= 0) & (cols < w), (rows >= 0) & (rows < h)
    out = np.full((len(ys), len(xs)), fill, dtype=np.asarray(labels).dtype)
    sub = np.asarray(labels)[np.ix_(rows[ok_r], cols[ok_c])]
    out[np.ix_(np.nonzero(ok_r)[0], np.nonzero(ok_c)[0])] = sub
    return out


def forward_up(image: np.ndarray) -> np.ndarray:
    """Tensor-layout BEV image ``[H = y, W = x, ...]`` -> a picture with the ego's forward (+x) at the top and its
    left (+y) on the left: row r <-> x descending, column c <-> y descending. ``[W, H, ...]``."""
    return np.ascontiguousarray(np.swapaxes(np.asarray(image), 0, 1)[::-1, ::-1])
