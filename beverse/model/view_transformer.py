"""View transformer (LSS, docs/PAPER_TO_CODE.md §4.3): depth net, frustum lifting and BEV pooling.

Frames: image pixels of the *network input* (after image-view augmentation) -> camera -> ego frame of the same
keyframe (BEV-augmented in training). BEV output layout ``[C, H = y cells, W = x cells]``.
"""
from __future__ import annotations

import contextlib

from collections import OrderedDict
from dataclasses import dataclass
import hashlib
import warnings

import torch
import torch.nn as nn

from beverse.config import BEVGrid, ViewTransformerConfig
from beverse.geometry import make_frustum

warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")


@dataclass
class CameraGeometry:
    """Calibration of one or more camera rigs, leading dims ``[..., N]`` (N cameras).

    rots/trans: camera -> ego (``[..., N, 3, 3]`` / ``[..., N, 3]``); intrins: pinhole K of the stored image;
    post_rots/post_trans: image-view augmentation (original pixel -> network-input pixel).
    """

    rots: torch.Tensor
    trans: torch.Tensor
    intrins: torch.Tensor
    post_rots: torch.Tensor
    post_trans: torch.Tensor

    def flatten_frames(self) -> "CameraGeometry":
        """Merge all leading dims before N into one frame dim: ``[F, N, ...]``."""
        n = self.rots.shape[-3]
        return CameraGeometry(
            self.rots.reshape(-1, n, 3, 3), self.trans.reshape(-1, n, 3), self.intrins.reshape(-1, n, 3, 3),
            self.post_rots.reshape(-1, n, 3, 3), self.post_trans.reshape(-1, n, 3),
        )

    def frame(self, i: int) -> "CameraGeometry":
        return CameraGeometry(self.rots[i], self.trans[i], self.intrins[i], self.post_rots[i], self.post_trans[i])

    def fingerprint(self) -> str:
        """Content hash (used to reuse a pooling plan while the calibration is unchanged)."""
        h = hashlib.sha1()
        for t in (self.rots, self.trans, self.intrins, self.post_rots, self.post_trans):
            h.update(t.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
        return h.hexdigest()


def frustum_to_ego(frustum: torch.Tensor, cams: CameraGeometry) -> torch.Tensor:
    """Lift frustum points into the ego frame.

    Args:
        frustum: ``[D, fH, fW, 3]`` (u, v, d) in network-input pixels / metres.
        cams: geometry with leading dims ``[F, N]``.
    Returns:
        ``[F, N, D, fH, fW, 3]`` ego-frame points (x forward, y left, z up).
    """
    f, n = cams.rots.shape[:2]
    pts = frustum.view(1, 1, *frustum.shape) - cams.post_trans.view(f, n, 1, 1, 1, 3)
    pts = (torch.linalg.inv(cams.post_rots).view(f, n, 1, 1, 1, 3, 3) @ pts.unsqueeze(-1))
    pts = torch.cat([pts[..., :2, :] * pts[..., 2:3, :], pts[..., 2:3, :]], -2)
    combine = cams.rots @ torch.linalg.inv(cams.intrins)
    pts = (combine.view(f, n, 1, 1, 1, 3, 3) @ pts).squeeze(-1)
    return pts + cams.trans.view(f, n, 1, 1, 1, 3)


def voxel_ranks(points: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """Flat BEV cell index ``iz * H * W + iy * W + ix`` of every point, or -1 outside the grid.

    [docs/QUIRKS.md #5] indices by truncation toward zero (``.long()``), not floor: points up to one cell below the lower bound
    land in cell 0. ``points [..., 3]`` -> ``[...]`` int64.
    """
    lower = torch.tensor([b[0] for b in (grid.xbound, grid.ybound, grid.zbound)], dtype=points.dtype, device=points.device)
    step = torch.tensor(grid.dx, dtype=points.dtype, device=points.device)
    idx = ((points - lower) / step).long()
    nx, ny, nz = grid.nx
    ix, iy, iz = idx.unbind(-1)
    kept = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & (iz >= 0) & (iz < nz)
    rank = (iz * ny + iy) * nx + ix
    return torch.where(kept, rank, torch.full_like(rank, -1))


def bev_pool_index_add(depth: torch.Tensor, context: torch.Tensor, ranks: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """Differentiable sum pooling (training path): lift the outer product, ``index_add_`` into cells.

    depth ``[F, N, D, fH, fW]``, context ``[F, N, C, fH, fW]``, ranks ``[F, N, D, fH, fW]`` -> ``[F, C*nz, H, W]``.
    Out-of-grid points go to a dummy row that is dropped.
    """
    f, n, d, fh, fw = depth.shape
    c = context.shape[2]
    nx, ny, nz = grid.nx
    cells = nx * ny * nz
    vol = depth.unsqueeze(3) * context.unsqueeze(2)  # [F, N, D, C, fH, fW]
    vol = vol.permute(0, 1, 2, 4, 5, 3).reshape(f, -1, c)
    offs = torch.arange(f, device=ranks.device).view(f, 1) * (cells + 1)
    r = ranks.reshape(f, -1)
    r = torch.where(r < 0, torch.full_like(r, cells), r) + offs
    out = vol.new_zeros(f * (cells + 1), c).index_add_(0, r.reshape(-1), vol.reshape(-1, c))
    out = out.view(f, cells + 1, c)[:, :cells].view(f, nz, ny, nx, c)
    return out.permute(0, 4, 1, 2, 3).reshape(f, c * nz, ny, nx)


class PoolingPlan:
    """Precomputed (BEV cell x image pixel) sparse pattern of one camera rig (inference fast path).

    For fixed calibration, ``BEV[cell] = sum_pixel (sum_{d: (pixel, d) -> cell} depth[pixel, d]) * context[pixel]``:
    a CSR matrix ``[cells, N*fH*fW]`` whose values are gathered from the depth probabilities, times the context
    ``[N*fH*fW, C]``. The outer product depth x context is never materialised.
    """

    def __init__(self, ranks: torch.Tensor, grid: BEVGrid):
        """ranks: ``[N, D, fH, fW]`` flat cell index or -1 (one frame)."""
        n, d, fh, fw = ranks.shape
        hw = fh * fw
        self.grid, self.shape = grid, (n, d, fh, fw)
        self.cells = grid.nx[0] * grid.nx[1] * grid.nx[2]
        flat = ranks.reshape(-1)
        kept = torch.nonzero(flat >= 0).squeeze(1)
        pixel = (kept // (d * hw)) * hw + kept % hw  # index into (N, fH, fW)
        pair = flat[kept] * (n * hw) + pixel
        uniq, inv = torch.unique(pair, return_inverse=True)
        crow = torch.zeros(self.cells + 1, dtype=torch.long)
        crow[1:] = torch.bincount(uniq // (n * hw), minlength=self.cells).cumsum(0)
        self.depth_index, self.pair_index = kept, inv
        self.crow, self.col, self.n_pairs = crow, uniq % (n * hw), uniq.numel()
        self.pixels = n * hw

    def __call__(self, depth: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """depth ``[N, D, fH, fW]``, context ``[N, C, fH, fW]`` -> BEV ``[C*nz, H, W]``."""
        c = context.shape[1]
        vals = depth.new_zeros(self.n_pairs).index_add_(0, self.pair_index, depth.reshape(-1)[self.depth_index])
        mat = torch.sparse_csr_tensor(self.crow, self.col, vals, (self.cells, self.pixels), check_invariants=False)
        feat = context.permute(0, 2, 3, 1).reshape(-1, c)
        out = (mat @ feat).view(*self.grid.nx[::-1], c)  # [nz, ny, nx, C]
        return out.permute(3, 0, 1, 2).reshape(c * self.grid.nx[2], self.grid.nx[1], self.grid.nx[0])


class TransformerLSS(nn.Module):
    """LSS view transformer: ``depthnet`` (1x1 conv to D + C), frustum, geometry and sum pooling.

    State dict: ``frustum`` [D, fH, fW, 3] (non-trainable parameter, [docs/QUIRKS.md #7]), ``depthnet.weight/bias``.
    """

    def __init__(self, in_channels: int, image_size: tuple[int, int], cfg: ViewTransformerConfig, plan_cache: int = 32):
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.grid
        self.depth_bins = cfg.depth_bins
        self.context_channels = cfg.context_channels
        self.frustum = nn.Parameter(make_frustum(image_size, cfg.downsample, cfg.dbound), requires_grad=False)
        self.depthnet = nn.Conv2d(in_channels, self.depth_bins + self.context_channels, kernel_size=1)
        self._plans: OrderedDict[str, PoolingPlan] = OrderedDict()
        self._plan_cache = plan_cache
        self.plan_stats = {"built": 0, "reused": 0}

    @property
    def depth_values(self) -> torch.Tensor:
        """Centres of the depth bins ``[D]`` in metres (1, 2, ..., 59 for the paper)."""
        return self.frustum[:, 0, 0, 2]

    def lift(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Depth distribution and context per pixel.

        features ``[..., Cin, fH, fW]`` -> depth ``[..., D, fH, fW]`` (softmax over D), context ``[..., C, fH, fW]``.
        """
        lead = features.shape[:-3]
        x = self.depthnet(features.reshape(-1, *features.shape[-3:]))
        depth = x[:, : self.depth_bins].softmax(dim=1)
        context = x[:, self.depth_bins:]
        return depth.view(*lead, *depth.shape[1:]), context.view(*lead, *context.shape[1:])

    def geometry(self, cams: CameraGeometry) -> torch.Tensor:
        """Ego-frame frustum points ``[F, N, D, fH, fW, 3]`` for geometry with leading dims ``[F, N]``."""
        return frustum_to_ego(self.frustum, cams)

    def _plan(self, cams: CameraGeometry) -> PoolingPlan:
        key = cams.fingerprint() + repr(self.grid) + repr(tuple(self.frustum.shape))
        plan = self._plans.get(key)
        if plan is None:
            ranks = voxel_ranks(self.geometry(CameraGeometry(*(t.unsqueeze(0) for t in (
                cams.rots, cams.trans, cams.intrins, cams.post_rots, cams.post_trans))))[0], self.grid)
            plan = PoolingPlan(ranks, self.grid)
            self._plans[key] = plan
            self.plan_stats["built"] += 1
            while len(self._plans) > self._plan_cache:
                self._plans.popitem(last=False)
        else:
            self._plans.move_to_end(key)
            self.plan_stats["reused"] += 1
        return plan

    def splat(self, depth: torch.Tensor, context: torch.Tensor, cams: CameraGeometry) -> torch.Tensor:
        """Pool lifted features into BEV.

        depth ``[F, N, D, fH, fW]``, context ``[F, N, C, fH, fW]``, cams with leading dims ``[F, N]``
        -> ``[F, C, H, W]`` in each frame's ego frame. Uses the cached sparse plan when no gradient is needed,
        the differentiable ``index_add_`` path otherwise; both sum the same points. The pooling always runs in
        float32 (under bf16 / fp16 autocast the inputs are cast up and autocast is off inside: the sparse-CSR matmul
        has no bf16 kernel, and sums of thousands of points need the mantissa); the output is float32.
        """
        kind = depth.device.type
        with torch.autocast(kind, enabled=False) if kind in ("cpu", "cuda") else contextlib.nullcontext():
            depth, context = depth.float(), context.float()
            if torch.is_grad_enabled() and (depth.requires_grad or context.requires_grad):
                ranks = voxel_ranks(self.geometry(cams), self.grid)
                return bev_pool_index_add(depth, context, ranks, self.grid)
            return torch.stack([self._plan(cams.frame(i))(depth[i], context[i]) for i in range(depth.shape[0])])
