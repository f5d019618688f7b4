"""Image-view encoder pieces (docs/PAPER_TO_CODE.md §4.1, §4.2): backbone factory and the FPN_LSS neck.

The top-level model holds ``img_backbone`` (from :func:`build_backbone`) and ``img_neck`` (:class:`FPN_LSS`)
directly, so the state-dict keys are ``img_backbone.*`` / ``img_neck.*`` as in the official checkpoint.
"""
from __future__ import annotations

from torch import Tensor, nn

from beverse.config import ResNetConfig, SwinConfig
from beverse.model.resnet import ResNet
from beverse.model.swin import SwinTransformer
from beverse.model.task_encoder import Up


def build_backbone(cfg: SwinConfig | ResNetConfig) -> SwinTransformer | ResNet:
    """Swin for a :class:`SwinConfig`, ResNet for a :class:`ResNetConfig`; both expose ``out_channels``."""
    if isinstance(cfg, SwinConfig):
        return SwinTransformer(cfg)
    if isinstance(cfg, ResNetConfig):
        return ResNet(cfg)
    raise TypeError(f"unsupported backbone config {type(cfg).__name__}")


class FPN_LSS(nn.Module):  # noqa: N801 (paper / checkpoint name)
    """FPN_LSS neck: ``[stride-16 map [B, C16, H/16, W/16], stride-32 map [B, C32, H/32, W/32]]`` -> ``[B, out, H/16, W/16]``.

    ``in_channels`` = C16 + C32 (1152 for Swin-T/S, 768 for ResNet-18/34).
    """

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.up = Up(in_channels, out_channels)  # x2 for input sizes divisible by 32, size-matched otherwise

    def forward(self, feats: list[Tensor] | tuple[Tensor, ...]) -> Tensor:
        """``feats = [stride-16 map, stride-32 map]`` -> ``[B, out, H/16, W/16]``."""
        if len(feats) != 2:
            raise ValueError(f"FPN_LSS expects [stride-16, stride-32] feature maps, got {len(feats)}")
        high_res, low_res = feats
        if high_res.shape[1] + low_res.shape[1] != self.in_channels:
            raise ValueError(f"channels {high_res.shape[1]} + {low_res.shape[1]} != in_channels {self.in_channels}")
        return self.up(low_res, high_res)
