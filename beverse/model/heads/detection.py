"""Detection decoder: CenterPoint head (CenterHeadv1 + SeparateHead, docs/PAPER_TO_CODE.md §1.4 and §4.6).

Decoding, losses and targets live elsewhere; this module only maps the 3D-detection BEV feature to the raw
per-group prediction maps.
"""
from __future__ import annotations

import torch
from torch import nn

from beverse.config import DetHeadConfig
from beverse.model.layers import ConvModule

COMMON_HEADS: tuple[tuple[str, int], ...] = (("reg", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2))
"""Regression sub-heads in official order with their output channels; ``heatmap`` (n_cls) follows them."""

HEATMAP = "heatmap"
HEATMAP_INIT_BIAS = -2.19
"""Intended CenterPoint heatmap bias (-log((1 - 0.1) / 0.1)); not applied by the official run (docs/QUIRKS.md #20)."""


class SeparateHead(nn.Module):
    """One CenterPoint task group: sub-heads reg, height, dim, rot, vel, heatmap (in that order).

    Each sub-head = ConvModule 3x3 (in -> head_conv, no bias, BN, ReLU) ``{h}.0`` then Conv3x3 (head_conv -> out,
    bias) ``{h}.1``. ``[B, in_channels, H, W] -> {reg [B,2,H,W], height [B,1], dim [B,3], rot [B,2], vel [B,2],
    heatmap [B,num_classes,H,W]}``; ``dim`` is the log size, ``rot`` (sin, cos) of the yaw, heatmap raw logits.
    """

    def __init__(self, in_channels: int, head_conv: int, num_classes: int) -> None:
        super().__init__()
        self.head_names = tuple(name for name, _ in COMMON_HEADS) + (HEATMAP,)
        for name, out_channels in COMMON_HEADS + ((HEATMAP, num_classes),):
            self.add_module(name, nn.Sequential(
                ConvModule(in_channels, head_conv, 3),
                nn.Conv2d(head_conv, out_channels, 3, padding=1),
            ))

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return {name: getattr(self, name)(x) for name in self.head_names}


class CenterHead(nn.Module):
    """CenterHeadv1: ``shared_conv`` (ConvModule 3x3 in -> share) then one :class:`SeparateHead` per class group.

    ``[B, in_channels, H, W] -> list`` (one dict per group of ``cfg.tasks``, see :class:`SeparateHead`).
    Tiny (in 256, share 64, head_conv 64, 6 groups): 1,519,686 parameters.

    Init: PyTorch defaults, which is what the official run effectively used (docs/QUIRKS.md #20: mmcv's init never reaches the
    decoders). Call :meth:`init_heatmap_bias` to get CenterPoint's intended -2.19 for training from scratch.
    """

    def __init__(self, in_channels: int, cfg: DetHeadConfig) -> None:
        super().__init__()
        self.class_groups = cfg.tasks
        self.shared_conv = ConvModule(in_channels, cfg.share_conv_channels, 3)
        self.task_heads = nn.ModuleList(
            SeparateHead(cfg.share_conv_channels, cfg.head_conv, len(group)) for group in cfg.tasks
        )

    @torch.no_grad()
    def init_heatmap_bias(self, value: float = HEATMAP_INIT_BIAS) -> None:
        """Set the bias of every group's final heatmap conv to ``value`` (focal-loss prior, CenterPoint init)."""
        for head in self.task_heads:
            getattr(head, HEATMAP)[-1].bias.fill_(value)

    def forward(self, x: torch.Tensor) -> list[dict[str, torch.Tensor]]:
        x = self.shared_conv(x)
        return [head(x) for head in self.task_heads]
