"""Geometry shared by the model, the labels and the viewers.

Conventions (docs/PAPER_TO_CODE.md §2):
* ego / BEV frame: x forward, y left, z up, metres.
* BEV tensors are laid out ``[..., H = y cells, W = x cells]``; row 0 is the most negative y, col 0 the most
  negative x.
* 6-DoF pose vectors ``(tx, ty, tz, rx, ry, rz)`` with ``R = Rx(rx) @ Ry(ry) @ Rz(rz)`` (FIERY convention).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from beverse.config import BEVGrid

__all__ = [
    "pose_vec_to_mat",
    "mat_to_pose_vec",
    "invert_rigid",
    "warp_bev",
    "make_frustum",
]


def pose_vec_to_mat(vec: torch.Tensor) -> torch.Tensor:
    """6-DoF vectors ``[..., 6]`` -> homogeneous matrices ``[..., 4, 4]`` (R = Rx Ry Rz, t = vec[:3])."""
    t, r = vec[..., :3], vec[..., 3:]
    cx, cy, cz = torch.cos(r[..., 0]), torch.cos(r[..., 1]), torch.cos(r[..., 2])
    sx, sy, sz = torch.sin(r[..., 0]), torch.sin(r[..., 1]), torch.sin(r[..., 2])
    one, zero = torch.ones_like(cx), torch.zeros_like(cx)
    rx = torch.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], -1).reshape(*cx.shape, 3, 3)
    ry = torch.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], -1).reshape(*cx.shape, 3, 3)
    rz = torch.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one], -1).reshape(*cx.shape, 3, 3)
    out = torch.zeros(*vec.shape[:-1], 4, 4, dtype=vec.dtype, device=vec.device)
    out[..., :3, :3] = rx @ ry @ rz
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def mat_to_pose_vec(mat: torch.Tensor) -> torch.Tensor:
    """Homogeneous matrices ``[..., 4, 4]`` -> 6-DoF vectors ``[..., 6]`` (inverse of :func:`pose_vec_to_mat`
    away from ry = +-pi/2)."""
    r = mat[..., :3, :3]
    rx = torch.atan2(-r[..., 1, 2], r[..., 2, 2])
    ry = torch.atan2(r[..., 0, 2], torch.sqrt(r[..., 1, 2] ** 2 + r[..., 2, 2] ** 2))
    rz = torch.atan2(-r[..., 0, 1], r[..., 0, 0])
    return torch.cat([mat[..., :3, 3], torch.stack([rx, ry, rz], -1)], -1)


def invert_rigid(mat: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms ``[..., 4, 4]`` (R^T, -R^T t)."""
    out = torch.zeros_like(mat)
    rt = mat[..., :3, :3].transpose(-1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ mat[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def _warp_grid_axes(grid: BEVGrid, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Metric coordinates of the warp operator's output pixels.

    [docs/QUIRKS.md #1] ``linspace(first cell centre, upper bound, n)`` rather than up to the last cell centre, exactly as the
    official FeatureWarper; returns (gx [W], gy [H]).
    """
    gx = torch.linspace(grid.bx[0], grid.xbound[1], grid.nx[0], dtype=dtype, device=device)
    gy = torch.linspace(grid.bx[1], grid.ybound[1], grid.nx[1], dtype=dtype, device=device)
    return gx, gy


def warp_bev(x: torch.Tensor, transform: torch.Tensor, grid: BEVGrid, mode: str = "bilinear") -> torch.Tensor:
    """Resample BEV maps from a source ego frame into a target ego frame (the official warp operator).

    Args:
        x: ``[B, C, H=y, W=x]`` maps in the source frame, laid out on ``grid``.
        transform: ``[B, 4, 4]`` source -> target rigid transform acting on column vectors (metric ego coords).
        grid: the BEV grid of ``x`` (det grid for features, motion grid for labels).
        mode: ``"bilinear"`` for features, ``"nearest"`` for labels.

    Returns ``[B, C, H, W]`` in the target frame; outside the source map is zero.
    [docs/QUIRKS.md #1] even an identity transform resamples with a ~0.5-pixel shift at the low end.
    """
    b, _, h, w = x.shape
    gx, gy = _warp_grid_axes(grid, torch.float32, x.device)
    yy, xx = torch.meshgrid(gy, gx, indexing="ij")
    pts = torch.stack([xx, yy, torch.ones_like(xx)], -1).reshape(1, h * w, 3)  # (x, y, 1)
    inv = torch.linalg.inv(transform.to(torch.float32))
    aff = inv[:, :2][:, :, [0, 1, 3]]  # [B, 2, 3]
    src = pts @ aff.transpose(1, 2)  # [B, HW, 2] metric
    norm = torch.stack([src[..., 0] / grid.xbound[1], src[..., 1] / grid.ybound[1]], -1)
    sample = norm.reshape(b, h, w, 2).to(x.dtype)
    return F.grid_sample(x, sample, mode=mode, padding_mode="zeros", align_corners=True)


def make_frustum(image_size: tuple[int, int], downsample: int, dbound: tuple[float, float, float]) -> torch.Tensor:
    """LSS frustum ``[D, fH, fW, 3]`` of (u, v, d) in network-input pixels and metres.

    [docs/QUIRKS.md #6] u = linspace(0, W-1, W/ds), v = linspace(0, H-1, H/ds): not the stride cell centres.
    """
    h, w = image_size
    fh, fw = h // downsample, w // downsample
    ds = torch.arange(dbound[0], dbound[1], dbound[2], dtype=torch.float32)
    d = ds.numel()
    ds = ds.view(d, 1, 1).expand(d, fh, fw)
    xs = torch.linspace(0, w - 1, fw, dtype=torch.float32).view(1, 1, fw).expand(d, fh, fw)
    ys = torch.linspace(0, h - 1, fh, dtype=torch.float32).view(1, fh, 1).expand(d, fh, fw)
    return torch.stack([xs, ys, ds], -1)


def yaw_from_rotation(rot: torch.Tensor) -> torch.Tensor:
    """Yaw (rad) of row-vector rotation matrices ``[..., 3, 3]``: atan2(M[1, 0], M[0, 0])."""
    return torch.atan2(rot[..., 1, 0], rot[..., 0, 0])


def deg2rad(a: float) -> float:
    return a * math.pi / 180.0
