"""Small convolution blocks shared by the BEVerse task encoder and decoders.

Each block reproduces the sub-module names of the official code so that state-dict keys match (docs/PAPER_TO_CODE.md §5.2):

* :class:`ConvModule` - mmcv naming ``conv`` / ``bn`` (CenterPoint shared conv and SeparateHead first convs).
* :class:`ConvBlock` - FIERY naming ``conv`` / ``norm`` (future predictor convs, ConvGRU state conv).
* :func:`conv_bn_relu_head` - index-named ``0`` conv, ``1`` BN, ``2`` ReLU, ``3`` 1x1 conv (map / motion task heads).
* :class:`BasicBlock` - mmdet ResNet BasicBlock (``conv1 bn1 conv2 bn2 downsample``).
* :class:`Bottleneck` - FIERY Bottleneck (``layers.*`` / ``projection.*``), optionally downsampling by 2.

All blocks take and return ``[B, C, H, W]`` tensors and work with either memory format (``channels_last`` inputs
give ``channels_last`` outputs, which is about 30 % faster for convolutions on CPU at the nano sizes).
"""
from __future__ import annotations

from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import nn


class ConvModule(nn.Module):
    """mmcv ``ConvModule`` with BN and ReLU: Conv (no bias) -> BatchNorm2d -> ReLU.

    ``[B, in_channels, H, W] -> [B, out_channels, H', W']`` (``H' = H`` for stride 1, odd kernel).
    State-dict keys: ``conv.weight``, ``bn.*``.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride, padding=kernel_size // 2, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)
        self.activate = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.activate(self.bn(self.conv(x)))


class ConvBlock(nn.Module):
    """FIERY ``ConvBlock``: Conv (no bias) -> BatchNorm2d -> ReLU; keys ``conv.weight``, ``norm.*``.

    ``[B, in_channels, H, W] -> [B, out_channels, H, W]`` (stride 1, "same" padding).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, padding=kernel_size // 2, bias=False)
        self.norm = nn.BatchNorm2d(out_channels)
        self.activation = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.activation(self.norm(self.conv(x)))


def conv_bn_relu_head(in_channels: int, mid_channels: int, out_channels: int) -> nn.Sequential:
    """Task head ``Conv3x3(in -> mid, no bias) - BN - ReLU - Conv1x1(mid -> out, bias)``.

    ``[B, in_channels, H, W] -> [B, out_channels, H, W]``; keys ``0.weight``, ``1.*`` (BN), ``3.weight``, ``3.bias``.
    """
    return nn.Sequential(
        nn.Conv2d(in_channels, mid_channels, 3, padding=1, bias=False),
        nn.BatchNorm2d(mid_channels),
        nn.ReLU(inplace=True),
        nn.Conv2d(mid_channels, out_channels, 1),
    )


class BasicBlock(nn.Module):
    """mmdet ResNet ``BasicBlock`` as used by BEVerse's BevEncode (docs/PAPER_TO_CODE.md §4.5).

    conv3x3(stride, no bias) - BN - ReLU - conv3x3 (no bias) - BN, plus shortcut, ReLU. With ``stride == 2`` the
    shortcut (``downsample``) is a plain Conv2d 3x3 stride 2 padding 1 **with bias and without BN** (official layout).
    ``[B, in_channels, H, W] -> [B, out_channels, ceil(H / stride), ceil(W / stride)]``.
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        needs_shortcut = stride != 1 or in_channels != out_channels
        self.downsample = nn.Conv2d(in_channels, out_channels, 3, stride, padding=1) if needs_shortcut else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """FIERY ``Bottleneck`` residual block (docs/PAPER_TO_CODE.md §4.8), optionally downsampling by 2.

    Residual branch (``layers``), with ``b = in_channels // 2``: 1x1 conv (in -> b) - BN - ReLU; 3x3 conv (b -> b,
    stride 2 when downsampling) - BN - ReLU; 1x1 conv (b -> out) - BN - ReLU; Dropout2d(0).
    Shortcut (``projection``, present when downsampling or ``in != out``): [MaxPool 2x2 s2 when downsampling],
    1x1 conv (in -> out, no bias), BN. Output = residual + shortcut (no activation after the sum). For odd H/W the
    shortcut input is zero-padded at the bottom/right so both branches give ``ceil(H / 2)``.
    ``[B, in, H, W] -> [B, out, H', W']`` with ``H' = ceil(H / 2)`` when downsampling, else ``H``.
    """

    def __init__(self, in_channels: int, out_channels: int | None = None, downsample: bool = False) -> None:
        super().__init__()
        out_channels = in_channels if out_channels is None else out_channels
        bottleneck = in_channels // 2
        self.downsample = downsample
        self.layers = nn.Sequential(OrderedDict([
            ("conv_down_project", nn.Conv2d(in_channels, bottleneck, 1, bias=False)),
            ("abn_down_project", nn.Sequential(nn.BatchNorm2d(bottleneck), nn.ReLU(inplace=True))),
            ("conv", nn.Conv2d(bottleneck, bottleneck, 3, stride=2 if downsample else 1, padding=1, bias=False)),
            ("abn", nn.Sequential(nn.BatchNorm2d(bottleneck), nn.ReLU(inplace=True))),
            ("conv_up_project", nn.Conv2d(bottleneck, out_channels, 1, bias=False)),
            ("abn_up_project", nn.Sequential(nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))),
            ("dropout", nn.Dropout2d(p=0.0)),
        ]))
        self.projection: nn.Sequential | None = None
        if downsample or in_channels != out_channels:
            skip: OrderedDict[str, nn.Module] = OrderedDict()
            if downsample:
                skip["pool_skip_proj"] = nn.MaxPool2d(kernel_size=2, stride=2)
            skip["conv_skip_proj"] = nn.Conv2d(in_channels, out_channels, 1, bias=False)
            skip["bn_skip_proj"] = nn.BatchNorm2d(out_channels)
            self.projection = nn.Sequential(skip)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        residual = self.layers(x)
        if self.projection is None:
            return residual + x
        if self.downsample:
            x = F.pad(x, (0, x.shape[-1] % 2, 0, x.shape[-2] % 2), value=0.0)
        return residual + self.projection(x)
