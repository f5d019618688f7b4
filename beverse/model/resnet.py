"""ResNet-18/34 image backbone (BasicBlock) with mmdet module names, the light CPU-preset alternative to Swin.

Names: ``conv1``, ``bn1``, ``layer{1..4}.{k}.{conv1,bn1,conv2,bn2,downsample.0,downsample.1}``; torchvision uses
the same names, plus the classifier ``fc`` that the backbone does not have.
"""
from __future__ import annotations

from torch import Tensor, nn

from beverse.config import ResNetConfig

BLOCKS_PER_STAGE: dict[int, tuple[int, int, int, int]] = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3)}
STEM_STRIDE = 4
"""conv1 (stride 2) + max pool (stride 2); layer i then runs at stride 4 * 2^i."""


class BasicBlock(nn.Module):
    """``relu(bn2(conv2(relu(bn1(conv1(x))))) + shortcut(x))``; conv1 carries the stride.

    ``[B, in, H, W]`` -> ``[B, out, H / stride, W / stride]``; ``downsample`` = 1x1 conv + BN when shape changes.
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Sequential | None = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False), nn.BatchNorm2d(out_channels))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """BasicBlock ResNet: ``[B, 3, H, W]`` -> ``[B, base * 2^i, H / 2^(i+2), W / 2^(i+2)]`` for i in out_indices.

    Default out_indices (2, 3): layer3 at stride 16 and layer4 at stride 32.
    """

    def __init__(self, cfg: ResNetConfig):
        super().__init__()
        if cfg.depth not in BLOCKS_PER_STAGE:
            raise ValueError(f"unsupported ResNet depth {cfg.depth}; choose one of {sorted(BLOCKS_PER_STAGE)}")
        if any(not 0 <= i < 4 for i in cfg.out_indices):
            raise ValueError(f"out_indices {cfg.out_indices} out of range for 4 stages")
        self.out_indices = tuple(cfg.out_indices)
        self.out_channels: tuple[int, ...] = cfg.out_channels
        base = cfg.base_channels
        self.conv1 = nn.Conv2d(3, base, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(base)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        in_channels = base
        for i, num_blocks in enumerate(BLOCKS_PER_STAGE[cfg.depth]):
            out_channels = base * 2 ** i
            stride = 1 if i == 0 else 2
            blocks = [BasicBlock(in_channels, out_channels, stride)]
            blocks += [BasicBlock(out_channels, out_channels) for _ in range(num_blocks - 1)]
            self.add_module(f"layer{i + 1}", nn.Sequential(*blocks))
            in_channels = out_channels
        self.reset_parameters()

    @property
    def layers(self) -> list[nn.Sequential]:
        """``[layer1, layer2, layer3, layer4]``."""
        return [getattr(self, f"layer{i + 1}") for i in range(4)]

    def reset_parameters(self) -> None:
        """Kaiming-normal (fan_out, relu) convolutions, BN weight 1 / bias 0."""
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def forward(self, x: Tensor) -> list[Tensor]:
        """``[B, 3, H, W]`` -> list of feature maps, one per out_index (in that order)."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        outs: dict[int, Tensor] = {}
        last = max(self.out_indices)
        for i, layer in enumerate(self.layers[: last + 1]):
            x = layer(x)
            if i in self.out_indices:
                outs[i] = x
        return [outs[i] for i in self.out_indices]


TORCHVISION_CLASSIFIER_PREFIX = "fc."


def convert_torchvision_resnet(state_dict: dict[str, Tensor]) -> dict[str, Tensor]:
    """torchvision ImageNet ResNet state dict -> :class:`ResNet` names: identical names, classifier ``fc.*`` dropped."""
    return {k: v for k, v in state_dict.items() if not k.startswith(TORCHVISION_CLASSIFIER_PREFIX)}
