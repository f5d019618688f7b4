"""Depth distributions of the view transformer: summaries per pixel, the probe at one pixel, GT depth images.

The depth net predicts, per feature cell ``(i, j)`` of a ``[fH, fW]`` map, a distribution over D bins. The LSS
frustum places cell ``j`` at network-input column ``u_j = j (W - 1) / (fW - 1)`` (docs/QUIRKS.md #6) and row ``i`` at
``v_i = i (H - 1) / (fH - 1)``; a pixel is probed at its nearest cell.
"""
from __future__ import annotations


import numpy as np

from viewers.frame import DepthProbe



class PixelOutsideImage(ValueError):
    """The probed pixel is not inside the network-input image."""


def expected_depth(depth: np.ndarray, bins: np.ndarray) -> np.ndarray:
    """``[..., D, fH, fW]`` probabilities -> expected depth ``[..., fH, fW]`` metres."""
    return np.tensordot(np.moveaxis(depth, -3, -1), bins, axes=([-1], [0])).astype(np.float32)


def entropy(depth: np.ndarray) -> np.ndarray:
    """``[..., D, fH, fW]`` probabilities -> entropy ``[..., fH, fW]`` nats."""
    p = np.clip(depth, 1e-12, 1.0)
    return (-(p * np.log(p)).sum(-3)).astype(np.float32)


def pixel_cell(u: float, v: float, image_size: tuple[int, int], feature_size: tuple[int, int]) -> tuple[int, int]:
    """Nearest feature cell (row, col) of a network-input pixel; raises :class:`PixelOutsideImage`."""
    h, w = image_size
    fh, fw = feature_size
    if not (0 <= u <= w - 1 and 0 <= v <= h - 1) or not (np.isfinite(u) and np.isfinite(v)):
        raise PixelOutsideImage(f"pixel (u={u}, v={v}) is outside the {w}x{h} network-input image "
                                f"(u in [0, {w - 1}], v in [0, {h - 1}])")
    col = int(round(u * (fw - 1) / max(w - 1, 1)))
    row = int(round(v * (fh - 1) / max(h - 1, 1)))
    return row, col


def probe(camera: str, depth: np.ndarray, ray_points: np.ndarray, bins: np.ndarray, u: float, v: float,
          image_size: tuple[int, int], gt_depth: np.ndarray | None = None) -> DepthProbe:
    """The distribution at pixel (u, v) of one camera.

    depth ``[D, fH, fW]`` probabilities; ray_points ``[D, fH, fW, 3]`` ego-frame frustum points; bins ``[D]``;
    gt_depth ``[H, W]`` metres at network-input pixels (0 = unknown) or None.
    """
    row, col = pixel_cell(u, v, image_size, depth.shape[-2:])
    p = depth[:, row, col].astype(np.float64)
    gt = None
    if gt_depth is not None:
        patch = gt_depth[max(int(round(v)) - 1, 0): int(round(v)) + 2, max(int(round(u)) - 1, 0): int(round(u)) + 2]
        vals = patch[patch > 0]
        gt = float(np.median(vals)) if vals.size else None
    pc = np.clip(p, 1e-12, 1.0)
    return DepthProbe(camera=camera, u=float(u), v=float(v), cell=(row, col), bins=np.asarray(bins, np.float32),
                      probabilities=p.astype(np.float32), expected_depth=float((p * bins).sum()),
                      entropy=float(-(pc * np.log(pc)).sum()), ray=ray_points[:, row, col].astype(np.float32),
                      gt_depth=gt)


