"""Colours shared by the viser and rerun viewers: classes, map classes, instances, colour maps, flow wheel.

All colours are RGB ``uint8``. Functions take numpy arrays and return ``[..., 3]`` uint8 arrays.
"""
from __future__ import annotations

import cv2
import numpy as np

from beverse.config import CLASS_NAMES, MAP_CLASSES

CLASS_COLORS: dict[str, tuple[int, int, int]] = {
    "car": (255, 158, 0),
    "truck": (255, 99, 71),
    "construction_vehicle": (233, 150, 70),
    "bus": (255, 69, 0),
    "trailer": (255, 140, 0),
    "barrier": (112, 128, 144),
    "motorcycle": (255, 61, 99),
    "bicycle": (220, 20, 60),
    "pedestrian": (0, 0, 230),
    "traffic_cone": (47, 79, 79),
}
"""Detection class -> colour (nuScenes devkit palette)."""

GT_BOX_COLOR: tuple[int, int, int] = (61, 102, 255)
"""Ground-truth boxes (the official visualiser's blue)."""
PRED_BOX_COLOR: tuple[int, int, int] = (241, 101, 72)
"""Predicted boxes when not coloured by class (the official visualiser's orange-red)."""

MAP_COLORS: tuple[tuple[int, int, int], ...] = ((255, 255, 255), (230, 30, 30), (30, 180, 30), (30, 60, 230))
"""Map class index (background, divider, ped_crossing, boundary) -> colour (official: R, G, B on white)."""
assert len(MAP_COLORS) == len(MAP_CLASSES)

DIFF_COLORS: dict[str, tuple[int, int, int]] = {
    "agree_background": (255, 255, 255),
    "true_positive": (40, 170, 40),
    "false_positive": (230, 60, 40),
    "false_negative": (40, 90, 230),
    "wrong_class": (240, 180, 20),
}
"""Map prediction vs GT: agree on a class (green), prediction where GT is background (red), missed GT (blue),
both foreground but different classes (amber)."""


def class_color(label: int) -> tuple[int, int, int]:
    """Colour of a global class id (grey for ids outside the class list)."""
    if 0 <= int(label) < len(CLASS_NAMES):
        return CLASS_COLORS[CLASS_NAMES[int(label)]]
    return (128, 128, 128)


_CLASS_LUT = np.array([CLASS_COLORS[n] for n in CLASS_NAMES] + [(128, 128, 128)], np.uint8)  # last: unknown ids


def class_colors(labels: np.ndarray) -> np.ndarray:
    """``[n]`` class ids -> ``[n, 3]`` uint8 (grey for ids outside the class list, as :func:`class_color`)."""
    ids = np.asarray(labels).reshape(-1).astype(np.int64)
    return _CLASS_LUT[np.where((ids >= 0) & (ids < len(CLASS_NAMES)), ids, len(CLASS_NAMES))]


def instance_colors(ids: np.ndarray) -> np.ndarray:
    """Instance ids ``[...]`` -> ``[..., 3]`` uint8; 0 (background) is white, other ids a fixed golden-ratio hue."""
    ids = np.asarray(ids, dtype=np.int64)
    if ids.size == 0:
        return np.zeros((*ids.shape, 3), np.uint8)
    hue = (ids * 0.618033988749895) % 1.0
    hsv = np.stack([hue * 179.0, np.full(hue.shape, 200.0), np.full(hue.shape, 230.0)], -1).astype(np.uint8)
    rgb = cv2.cvtColor(hsv.reshape(-1, 1, 3), cv2.COLOR_HSV2RGB).reshape(*ids.shape, 3)
    rgb[ids == 0] = 255
    return rgb


def colormap(values: np.ndarray, vmin: float = 0.0, vmax: float = 1.0, cmap: int = cv2.COLORMAP_TURBO) -> np.ndarray:
    """Scalar map ``[...]`` -> ``[..., 3]`` uint8 through an OpenCV colour map (turbo by default). NaN -> black."""
    v = np.asarray(values, dtype=np.float32)
    if v.size == 0:
        return np.zeros((*v.shape, 3), np.uint8)
    span = max(vmax - vmin, 1e-12)
    scaled = np.nan_to_num((v - vmin) / span, nan=0.0).clip(0.0, 1.0)
    u8 = (scaled * 255.0).astype(np.uint8)
    bgr = cv2.applyColorMap(u8.reshape(-1, 1), cmap).reshape(*v.shape, 3)
    rgb = bgr[..., ::-1].copy()
    rgb[np.isnan(v)] = 0
    return rgb


def flow_to_rgb(flow: np.ndarray, max_norm: float | None = None) -> np.ndarray:
    """Flow ``[2, H, W]`` (channel 0 rows, channel 1 cols, pixels) -> colour wheel ``[H, W, 3]`` (hue = direction,
    saturation = magnitude / max_norm); zero flow is white."""
    dr, dc = np.asarray(flow[0], dtype=np.float32), np.asarray(flow[1], dtype=np.float32)
    mag = np.sqrt(dr ** 2 + dc ** 2)
    norm = float(max_norm) if max_norm else max(float(mag.max()), 1e-6)
    ang = (np.arctan2(dr, dc) + np.pi) / (2 * np.pi)
    hsv = np.stack([ang * 179.0, (mag / norm).clip(0, 1) * 255.0, np.full(mag.shape, 255.0)], -1).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
