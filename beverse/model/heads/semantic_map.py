"""Semantic map decoder (MapHead, docs/PAPER_TO_CODE.md §1.5 and §4.7)."""
from __future__ import annotations

import torch
from torch import nn

from beverse.config import MapHeadConfig
from beverse.model.layers import conv_bn_relu_head

SEMANTIC_SEG = "semantic_seg"


class MapHead(nn.Module):
    """``[B, in_channels, H, W] -> logits [B, cfg.num_classes, H, W]``.

    One task head ``task_heads.semantic_seg``: Conv3x3(in -> in, no bias) - BN - ReLU - Conv1x1(in -> classes, bias).
    Classes: 0 background, 1 divider, 2 pedestrian crossing, 3 boundary; inference is argmax (docs/PAPER_TO_CODE.md §8.2).
    Tiny (in 256): 591,364 parameters. PyTorch default init (as in the official run).
    """

    def __init__(self, in_channels: int, cfg: MapHeadConfig) -> None:
        super().__init__()
        self.task_heads = nn.ModuleDict({SEMANTIC_SEG: conv_bn_relu_head(in_channels, in_channels, cfg.num_classes)})

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.task_heads[SEMANTIC_SEG](x)
