"""Spatial Gaussian distribution modules of the motion decoder (FIERY, spatial variant; docs/PAPER_TO_CODE.md §4.8).

"Spatial" = no global pooling: the latent is a ``[B, latent_dim, H/4, W/4]`` map of diagonal Gaussians.
"""
from __future__ import annotations

import torch
from torch import nn

from beverse.model.layers import Bottleneck

LOG_SIGMA_MIN = -5.0
LOG_SIGMA_MAX = 5.0


class DistributionEncoder(nn.Module):
    """Two downsampling FIERY Bottlenecks: ``[B, in, H, W] -> [B, out, ceil(H/4), ceil(W/4)]`` (keys ``model.{0,1}``)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.model = nn.Sequential(
            Bottleneck(in_channels, out_channels, downsample=True),
            Bottleneck(out_channels, out_channels, downsample=True),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x)


class DistributionModule(nn.Module):
    """Spatial diagonal Gaussian ``[B, in, H, W] -> (mu, log_sigma)``, each ``[B, latent_dim, ceil(H/4), ceil(W/4)]``.

    ``encoder`` (compress to ``in // 2`` channels) then ``last_conv.0`` = Conv1x1(in // 2 -> 2 * latent_dim, bias);
    the first ``latent_dim`` channels are mu, the rest log_sigma (log std-dev) clamped to [-5, 5].
    """

    def __init__(self, in_channels: int, latent_dim: int) -> None:
        super().__init__()
        self.latent_dim = latent_dim
        compress_dim = in_channels // 2
        self.encoder = DistributionEncoder(in_channels, compress_dim)
        self.last_conv = nn.Sequential(nn.Conv2d(compress_dim, 2 * latent_dim, kernel_size=1))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        params = self.last_conv(self.encoder(x))
        mu, log_sigma = params.split(self.latent_dim, dim=1)
        return mu, log_sigma.clamp(LOG_SIGMA_MIN, LOG_SIGMA_MAX)
