"""Grid sampler (the official BevFeatureSlicer, docs/PAPER_TO_CODE.md §4.5): re-sample the shared BEV map onto a task's grid.

Task grids are runtime values (the studio changes them live). Bilinear, ``align_corners=True``, zero padding.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from beverse.config import BEVGrid


def task_sampling_grid(source: BEVGrid, target: BEVGrid, dtype=torch.float32, device=None) -> torch.Tensor:
    """Normalised sampling grid ``[H_t, W_t, 2]`` (x, y) taking ``target`` cell centres into ``source``.

    Cell centres ``arange(bx, upper, step)``, normalised by the source's first-cell-centre magnitude (50.8 m for the
    paper's det grid), so that +-1 are the centres of the first / last source cells (exact with align_corners=True).
    """
    xs = torch.arange(target.bx[0], target.xbound[1], target.xbound[2], dtype=dtype, device=device)
    ys = torch.arange(target.bx[1], target.ybound[1], target.ybound[2], dtype=dtype, device=device)
    xs, ys = xs[: target.nx[0]], ys[: target.nx[1]]
    # symmetric source grids: |first cell centre| = upper - step / 2
    half_x = (source.xbound[1] - source.xbound[0] - source.xbound[2]) / 2  # 50.8 for the paper's det grid
    half_y = (source.ybound[1] - source.ybound[0] - source.ybound[2]) / 2
    nx = (xs - (source.xbound[0] + source.xbound[1]) / 2) / half_x
    ny = (ys - (source.ybound[0] + source.ybound[1]) / 2) / half_y
    gy, gx = torch.meshgrid(ny, nx, indexing="ij")
    return torch.stack([gx, gy], -1)


class GridSampler(nn.Module):
    """Per-task crop / resample of a BEV map. No parameters.

    forward(x ``[B, C, H_s, W_s]`` on ``source``, target grid) -> ``[B, C, H_t, W_t]`` on ``target``.
    Identity when the grids are equal (the detection task in the paper).
    """

    def __init__(self, source: BEVGrid):
        super().__init__()
        self.source = source
        self._cache: dict[BEVGrid, torch.Tensor] = {}

    def forward(self, x: torch.Tensor, target: BEVGrid) -> torch.Tensor:
        if target == self.source:
            return x
        grid = self._cache.get(target)
        if grid is None or grid.device != x.device:
            grid = task_sampling_grid(self.source, target, device=x.device)
            self._cache = {target: grid, **{k: v for k, v in list(self._cache.items())[:7]}}
        g = grid.to(x.dtype).unsqueeze(0).expand(x.shape[0], -1, -1, -1)
        return F.grid_sample(x, g, mode="bilinear", padding_mode="zeros", align_corners=True)
