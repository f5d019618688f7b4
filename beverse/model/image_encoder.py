"""Image-view encoder pieces (spec 4.1, 4.2): backbone factory and the FPN_LSS neck.

The top-level model holds ``img_backbone`` (from :func:`build_backbone`) and ``img_neck`` (:class:`FPN_LSS`)
directly, so the state-dict keys are ``img_backbone.*`` / ``img_neck.*`` as in the official checkpoint.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from beverse.config import ResNetConfig, SwinConfig
from beverse.model.resnet import ResNet
from beverse.model.swin import SwinTransformer

NECK_UPSAMPLE = 2
"""The stride-32 map is upsampled x2 to stride 16."""


def build_backbone(cfg: SwinConfig | ResNetConfig) -> SwinTransformer | ResNet:
    """Swin for a :class:`SwinConfig`, ResNet for a :class:`ResNetConfig`; both expose ``out_channels``."""
    if isinstance(cfg, SwinConfig):
        return SwinTransformer(cfg)
    if isinstance(cfg, ResNetConfig):
        return ResNet(cfg)
    raise TypeError(f"unsupported backbone config {type(cfg).__name__}")


class UpConcatConv(nn.Module):
    """Upsample the low-res map x2 (bilinear, align_corners=True), concat ``[high_res, upsampled]``, 2 x conv-BN-ReLU.

    ``conv`` = [Conv3x3(in -> out, no bias), BN, ReLU, Conv3x3(out -> out, no bias), BN, ReLU] (names conv.0/1/3/4).
    """

    def __init__(self, in_channels: int, out_channels: int, scale_factor: int = NECK_UPSAMPLE):
        super().__init__()
        self.scale_factor = scale_factor
        self.conv = nn.Sequential(
            nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )

    def forward(self, low_res: Tensor, high_res: Tensor) -> Tensor:
        """``low_res [B, C1, h, w]``, ``high_res [B, C0, 2h, 2w]`` -> ``[B, out, 2h, 2w]`` (C0 + C1 = in)."""
        up = F.interpolate(low_res, scale_factor=self.scale_factor, mode="bilinear", align_corners=True)
        return self.conv(torch.cat([high_res, up], dim=1))


class FPN_LSS(nn.Module):  # noqa: N801 (paper / checkpoint name)
    """FPN_LSS neck: ``[stride-16 map [B, C16, H/16, W/16], stride-32 map [B, C32, H/32, W/32]]`` -> ``[B, out, H/16, W/16]``.

    ``in_channels`` = C16 + C32 (1152 for Swin-T/S, 768 for ResNet-18/34).
    """

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.up = UpConcatConv(in_channels, out_channels)

    def forward(self, feats: list[Tensor] | tuple[Tensor, ...]) -> Tensor:
        """``feats = [stride-16 map, stride-32 map]`` -> ``[B, out, H/16, W/16]``."""
        if len(feats) != 2:
            raise ValueError(f"FPN_LSS expects [stride-16, stride-32] feature maps, got {len(feats)}")
        high_res, low_res = feats
        if high_res.shape[1] + low_res.shape[1] != self.in_channels:
            raise ValueError(f"channels {high_res.shape[1]} + {low_res.shape[1]} != in_channels {self.in_channels}")
        return self.up(low_res, high_res)
