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


class _CellsTimesPixels(torch.autograd.Function):
    """``out = M @ feat`` for the CSR matrix ``M [cells, pixels]`` of a :class:`PoolingPlan` with values ``vals``.

    Backward without materialising anything of frustum size: ``d feat = M^T @ d out`` (the transposed pattern,
    built once per plan) and ``d vals[k] = <d out[row_k], feat[col_k]>`` (one dot product per non-zero).
    """

    @staticmethod
    def forward(ctx, vals: torch.Tensor, feat: torch.Tensor, plan: "PoolingPlan") -> torch.Tensor:
        ctx.plan = plan
        ctx.save_for_backward(vals, feat)
        return plan.matrix(vals) @ feat

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        vals, feat = ctx.saved_tensors
        plan: PoolingPlan = ctx.plan
        grad_out = grad_out.contiguous()
        grad_vals = grad_feat = None
        if ctx.needs_input_grad[0]:
            grad_vals = (grad_out.index_select(0, plan.row) * feat.index_select(0, plan.col)).sum(1)
        if ctx.needs_input_grad[1]:
            grad_feat = plan.transposed_matrix(vals) @ grad_out
        return grad_vals, grad_feat, None


class PoolingPlan:
    """Precomputed (BEV cell x image pixel) sparse pattern of one camera rig: the BEV sum pooling of LSS.

    For fixed calibration, ``BEV[cell] = sum_pixel (sum_{d: (pixel, d) -> cell} depth[pixel, d]) * context[pixel]``:
    a CSR matrix ``[cells, N*fH*fW]`` whose values are gathered from the depth probabilities, times the context
    ``[N*fH*fW, C]``. The outer product depth x context is never materialised, neither in the forward nor in the
    backward (:class:`_CellsTimesPixels`), so the same plan serves inference and training.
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
        self.row = uniq // (n * hw)  # cell of each non-zero, ascending (CSR order)
        crow = torch.zeros(self.cells + 1, dtype=torch.long, device=ranks.device)
        crow[1:] = torch.bincount(self.row, minlength=self.cells).cumsum(0)
        self.depth_index, self.pair_index = kept, inv
        self.crow, self.col, self.n_pairs = crow, uniq % (n * hw), uniq.numel()
        self.pixels = n * hw
        self._transposed: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None

    def matrix(self, vals: torch.Tensor) -> torch.Tensor:
        """The CSR matrix ``[cells, pixels]`` with values ``vals [n_pairs]``."""
        return torch.sparse_csr_tensor(self.crow, self.col, vals, (self.cells, self.pixels), check_invariants=False)

    def transposed_matrix(self, vals: torch.Tensor) -> torch.Tensor:
        """``matrix(vals).T`` as a CSR matrix ``[pixels, cells]`` (its pattern built on first use)."""
        if self._transposed is None:
            order = torch.argsort(self.col * self.cells + self.row)
            crow = torch.zeros(self.pixels + 1, dtype=torch.long, device=self.col.device)
            crow[1:] = torch.bincount(self.col, minlength=self.pixels).cumsum(0)
            self._transposed = (order, crow, self.row[order])
        order, crow, col = self._transposed
        return torch.sparse_csr_tensor(crow, col, vals[order], (self.pixels, self.cells), check_invariants=False)

    def __call__(self, depth: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """depth ``[N, D, fH, fW]``, context ``[N, C, fH, fW]`` -> BEV ``[C*nz, H, W]`` (differentiable in both)."""
        c = context.shape[1]
        vals = depth.new_zeros(self.n_pairs).index_add(0, self.pair_index, depth.reshape(-1)[self.depth_index])
        feat = context.permute(0, 2, 3, 1).reshape(-1, c)
        if vals.requires_grad or feat.requires_grad:
            out = _CellsTimesPixels.apply(vals, feat, self)
        else:
            out = self.matrix(vals) @ feat
        out = out.view(*self.grid.nx[::-1], c)  # [nz, ny, nx, C]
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
            # normal (not inference-mode) tensors: a plan cached by the studio may later serve a gradient pass
            with torch.inference_mode(False), torch.no_grad():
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
        -> ``[F, C, H, W]`` in each frame's ego frame, through one :class:`PoolingPlan` per frame (cached by
        calibration; differentiable, so training and inference run the same pooling). The pooling always runs in
        float32 (under bf16 / fp16 autocast the inputs are cast up and autocast is off inside: the sparse-CSR matmul
        has no bf16 kernel, and sums of thousands of points need the mantissa); the output is float32.
        """
        kind = depth.device.type
        if kind == "meta":  # shapes only (the plan's sparsity pattern depends on the calibration's values)
            nx, ny, nz = self.grid.nx
            return context.new_empty(depth.shape[0], context.shape[2] * nz, ny, nx, dtype=torch.float32)
        with torch.autocast(kind, enabled=False) if kind in ("cpu", "cuda") else contextlib.nullcontext():
            depth, context = depth.float(), context.float()
            return torch.stack([self._plan(cams.frame(i))(depth[i], context[i]) for i in range(depth.shape[0])])
