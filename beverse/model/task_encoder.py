"""BevEncode: the task-private BEV encoder of BEVerse's multi-task head (docs/PAPER_TO_CODE.md §4.5).

Three stages of mmdet BasicBlocks (strides 2, 2, 2) followed by lssfpn-style upsampling:
``up1`` fuses the 1/8 map (upsampled) with the 1/2 map, ``up2`` returns to the input resolution.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from beverse.config import TaskEncoderConfig
from beverse.model.layers import BasicBlock


def _upsample_to(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear, align_corners=True resize of ``[B, C, h, w]`` to ``[B, C, *size]``.

    With align_corners=True the sampling positions only depend on (in, out) sizes, so for exact multiples this equals
    the official fixed ``scale_factor`` (x4 / x2) upsampling; other sizes (e.g. 100 -> 13 -> 50) are matched to the
    skip connection instead of failing.
    """
    return F.interpolate(x, size=size, mode="bilinear", align_corners=True)


class Up(nn.Module):
    """lssfpn ``Up``: upsample the deep map to the skip's size, concat ``[skip, deep]``, two ConvBNReLU.

    ``deep [B, C_deep, h, w], skip [B, C_skip, H, W] -> [B, out_channels, H, W]``. Keys ``conv.{0,1,3,4}``.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )

    def forward(self, deep: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        deep = _upsample_to(deep, skip.shape[-2:])
        x = torch.cat([skip, deep], dim=1)
        return self.conv(x)


class BevEncode(nn.Module):
    """Task encoder ``[B, in_channels, H, W] -> [B, cfg.out_channels, H, W]`` (docs/PAPER_TO_CODE.md §4.5).

    * ``layers.{s}.{k}``: stage s (channels ``cfg.stage_channels[s]``, ``cfg.blocks[s]`` BasicBlocks, the first of
      stride 2 with a biased 3x3 conv shortcut). Stage outputs at 1/2, 1/4, 1/8 resolution (ceil for odd sizes).
    * ``up1``: Up(c0 + c2 -> c2) on (1/8 map x4, 1/2 map).
    * ``up2``: x2 upsample (index 0), Conv3x3(c2 -> out, no bias) ``1`` - BN ``2`` - ReLU ``3`` - Conv1x1(out -> out,
      bias) ``4`` (linear output).

    Tiny: 64 -> (128, 256, 512) x (2, 2, 2) -> 256, 18,950,784 parameters.
    """

    def __init__(self, in_channels: int, cfg: TaskEncoderConfig) -> None:
        super().__init__()
        stages = []
        prev = in_channels
        for channels, n_blocks in zip(cfg.stage_channels, cfg.blocks):
            blocks = [BasicBlock(prev, channels, stride=2)]
            blocks += [BasicBlock(channels, channels) for _ in range(n_blocks - 1)]
            stages.append(nn.Sequential(*blocks))
            prev = channels
        self.layers = nn.Sequential(*stages)
        first, last = cfg.stage_channels[0], cfg.stage_channels[-1]
        self.up1 = Up(first + last, last)
        self.up2 = nn.Sequential(
            nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True),  # applied as a size-matched resize
            nn.Conv2d(last, cfg.out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(cfg.out_channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(cfg.out_channels, cfg.out_channels, 1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        feats = []
        for stage in self.layers:
            x = stage(x)
            feats.append(x)
        x = self.up1(feats[-1], feats[0])
        x = _upsample_to(x, size)
        return self.up2[1:](x)
