"""Ground-truth depth images: reading the dataroot's depth PNGs, resampling them onto network-input pixels, and
per-feature-cell depth targets for the optional auxiliary depth loss.

Depth PNGs live at ``depth/<CAM>/<image stem>.png`` (the synthetic world writes them; see
``beverse.synth.writer``): uint16 millimetres of camera-frame z, 0 = no depth.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from beverse.geometry import make_frustum

DEPTH_PNG_SCALE = 1000.0
"""Depth PNGs (uint16) store millimetres; 0 = no depth. Float (32-bit) images are read as metres."""


def read_depth_png(path: str | Path | None) -> np.ndarray | None:
    """A depth PNG -> ``[H, W]`` float32 metres (0 = unknown); None if missing or unreadable."""
    if path is None or not Path(path).is_file():
        return None
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    if img.ndim == 3:
        img = img[..., 0]
    if img.dtype == np.uint16 or img.dtype == np.uint8:
        return img.astype(np.float32) / DEPTH_PNG_SCALE
    return img.astype(np.float32)


def depth_to_network_input(depth: np.ndarray, post_rot: np.ndarray, post_trans: np.ndarray,
                           image_size: tuple[int, int]) -> np.ndarray:
    """Resample a stored-image depth map ``[h, w]`` onto the network-input pixels ``(H, W)`` through the inverse
    image-view transform (p_net = P p_orig + b); nearest, 0 outside."""
    h, w = image_size
    P = np.asarray(post_rot, np.float64)[:2, :2]
    b = np.asarray(post_trans, np.float64)[:2]
    inv = np.linalg.inv(P)
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    src = (np.stack([uu, vv], -1) - b) @ inv.T
    map_x, map_y = src[..., 0].astype(np.float32), src[..., 1].astype(np.float32)
    return cv2.remap(depth.astype(np.float32), map_x, map_y, interpolation=cv2.INTER_NEAREST,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def feature_cell_pixels(image_size: tuple[int, int], downsample: int) -> tuple[np.ndarray, np.ndarray]:
    """Network-input (rows ``[fH]``, cols ``[fW]``) integer pixels that the LSS frustum puts feature cells at
    (the frustum's own u, v: ``u_j = j (W - 1) / (fW - 1)``, docs/QUIRKS.md #6), rounded."""
    uvd = make_frustum(image_size, downsample, (1.0, 2.0, 1.0))[0].double().numpy()  # one depth: [fH, fW, 3]
    return np.rint(uvd[:, 0, 1]).astype(np.int64), np.rint(uvd[0, :, 0]).astype(np.int64)


def cell_depth_targets(net_depth: np.ndarray, downsample: int) -> np.ndarray:
    """``[H, W]`` network-input depth (metres, 0 = none) -> ``[fH, fW]`` depth of the pixel each frustum ray of
    the feature grid passes through (0 where that pixel has no depth)."""
    rows, cols = feature_cell_pixels(net_depth.shape, downsample)
    return np.ascontiguousarray(net_depth[np.ix_(rows, cols)], dtype=np.float32)


def depth_bin_targets(cell_depth: torch.Tensor, dbound: tuple[float, float, float]
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth (metres, any shape, tensor) -> (bin index ``long``, valid ``bool``): the frustum depth ``d0 + k step``
    nearest to it; invalid where the depth is 0 or outside ``[d0 - step/2, d0 + (D - 1/2) step)``."""
    d0, d1, step = dbound
    n_bins = int(round((d1 - d0) / step))
    k = torch.round((cell_depth - d0) / step).long()
    valid = (cell_depth > 0) & (k >= 0) & (k < n_bins)
    return k.clamp(0, n_bins - 1), valid
