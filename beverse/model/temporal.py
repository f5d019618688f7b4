"""Spatio-temporal BEV encoder (docs/PAPER_TO_CODE.md §4.4): ego-motion alignment of past BEV maps + Temporal3DConvModel.

Input BEV maps ``[B, S, C, H=y, W=x]`` for frames t-S+1 .. t, each in its own (augmented) ego frame.
Output: the present BEV feature ``[B, C, H, W]`` in the present ego frame.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from beverse.config import BEVGrid, TemporalConfig
from beverse.geometry import invert_rigid, pose_vec_to_mat, warp_bev


class ConvBN3d(nn.Module):
    """Conv3d (no bias) + BatchNorm3d + ReLU, causal in time (left zero-padding of ``kt - 1`` frames).

    Names ``conv`` / ``norm`` as the official CausalConv3d / 1x1x1 blocks. ``[B, C, T, H, W] -> [B, C', T, H, W]``.
    The convolution is computed as one conv2d over stacked time slices: exact, and on CPU much faster than the
    small-channel Conv3d kernels (equality: ``tests/test_temporal.py::test_causal_conv_equals_conv3d``).
    """

    def __init__(self, cin: int, cout: int, kernel: tuple[int, int, int] = (1, 1, 1), relu: bool = True):
        super().__init__()
        self.conv = nn.Conv3d(cin, cout, kernel, bias=False)
        self.norm = nn.BatchNorm3d(cout)
        self.relu = relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.norm(causal_conv3d(x, self.conv.weight)))

    def act(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x, inplace=True) if self.relu else x


def causal_conv3d(x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Causal 3D convolution ``[B, C, T, H, W]`` with ``weight [Co, C, kt, kh, kw]`` (spatial 'same' zero padding,
    ``kt - 1`` zero frames on the left), computed as a conv2d on stacked time slices."""
    b, c, t, h, w = x.shape
    co, _, kt, kh, kw = weight.shape
    if kt > 1:
        x = F.pad(x, (0, 0, 0, 0, kt - 1, 0))
    xs = torch.stack([x[:, :, j:j + t] for j in range(kt)], 1)  # [B, kt, C, T, H, W]
    xs = xs.permute(0, 3, 1, 2, 4, 5).reshape(b * t, kt * c, h, w)
    w2 = weight.permute(0, 2, 1, 3, 4).reshape(co, kt * c, kh, kw)
    y = F.conv2d(xs, w2, padding=(kh // 2, kw // 2))
    return y.view(b, t, co, h, w).permute(0, 2, 1, 3, 4)


class PyramidPooling(nn.Module):
    """One-level temporal pyramid pooling: per time step, the spatial mean of steps t-1 and t (padding excluded),
    a 1x1x1 ConvBN-ReLU, broadcast back over H x W. ``[B, C, T, H, W] -> [B, C', T, H, W]``."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.features = nn.ModuleList([nn.Module()])
        self.features[0].conv_bn_relu = ConvBN3d(cin, cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        m = x.mean((3, 4), keepdim=True)  # [B, C, T, 1, 1]
        pooled = torch.cat([m[:, :, :1], 0.5 * (m[:, :, :-1] + m[:, :, 1:])], 2)
        y = self.features[0].conv_bn_relu(pooled)
        return y.expand(-1, -1, -1, x.shape[3], x.shape[4])


class TemporalBlock(nn.Module):
    """FIERY TemporalBlock: three conv paths + pyramid pooling, 1x1x1 aggregation, residual (docs/PAPER_TO_CODE.md §4.4 (d))."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        h = cin // 2
        self.convolution_paths = nn.ModuleList([
            nn.Sequential(ConvBN3d(cin, h), ConvBN3d(h, h, (2, 3, 3))),
            nn.Sequential(ConvBN3d(cin, h), ConvBN3d(h, h, (1, 3, 3))),
            ConvBN3d(cin, h),
        ])
        self.pyramid_pooling = PyramidPooling(cin, cin // 3)
        self.aggregation = nn.Sequential(ConvBN3d(3 * h + cin // 3, cout))
        self.projection = None
        if cin != cout:
            self.projection = nn.Sequential(nn.Conv3d(cin, cout, 1, bias=False), nn.BatchNorm3d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        paths = [p(x) for p in self.convolution_paths] + [self.pyramid_pooling(x)]
        out = self.aggregation(torch.cat(paths, 1))
        skip = x if self.projection is None else self.projection[1](causal_conv3d(x, self.projection[0].weight))
        return skip + out


def align_past_frames(x: torch.Tensor, future_egomotions: torch.Tensor, grid: BEVGrid,
                      aug_transform: torch.Tensor | None = None) -> torch.Tensor:
    """Warp past BEV maps into the present ego frame.

    x ``[B, S, C, H, W]``; future_egomotions ``[B, >=S, 6]`` (entry k: motion of frame k -> k+1).
    Frame S-1 (present) is untouched; frame k uses ``C_k = F_k @ F_{k+1} @ ... @ F_{S-2}``, which for S = 3 is the
    official ``F_0 @ F_1`` [docs/QUIRKS.md #2: the geometric composition would be F_1 @ F_0], conjugated by the BEV
    augmentation ``A C inv(A)``.
    """
    b, s = x.shape[:2]
    out = [x[:, s - 1]]
    acc = torch.eye(4, dtype=torch.float32, device=x.device).expand(b, 4, 4)
    for k in range(s - 2, -1, -1):
        acc = pose_vec_to_mat(future_egomotions[:, k].float()) @ acc
        mat = acc if aug_transform is None else aug_transform @ acc @ torch.linalg.inv(aug_transform)
        out.insert(0, warp_bev(x[:, k], mat, grid))
    return torch.stack(out, 1)


class Temporal3DConvModel(nn.Module):
    """Ego-motion alignment, ego-pose channels, invalid-frame fill, two TemporalBlocks and the skip connection.

    State dict: ``model.{0,1}.*`` (docs/PAPER_TO_CODE.md §5.2). forward -> present ``[B, C, H, W]``.
    """

    def __init__(self, channels: int, grid: BEVGrid, cfg: TemporalConfig):
        super().__init__()
        self.cfg, self.grid = cfg, grid
        cin = channels + (6 if cfg.input_egopose else 0)
        self.model = nn.Sequential(TemporalBlock(cin, channels), TemporalBlock(channels, channels))

    def forward(self, x: torch.Tensor, future_egomotions: torch.Tensor, img_is_valid: torch.Tensor | None = None,
                aug_transform: torch.Tensor | None = None, align: bool = True) -> torch.Tensor:
        """x ``[B, S, C, H, W]``; ``align=False`` skips the ego-motion warp (for the studio's ablation toggle)."""
        x0 = x
        b, s, _, h, w = x.shape
        if align:
            x = align_past_frames(x, future_egomotions, self.grid, aug_transform)
        if self.cfg.input_egopose:
            # [docs/QUIRKS.md #3] frame k gets the raw (un-augmented) motion of frame k-1; frame 0 gets zeros
            poses = torch.cat([torch.zeros_like(future_egomotions[:, :1]), future_egomotions[:, : s - 1]], 1)
            poses = poses[:, :, :, None, None].to(x.dtype).expand(b, s, 6, h, w)
            x = torch.cat([x, poses], 2)
        if img_is_valid is not None:
            x = fill_invalid_past(x, img_is_valid[:, :s])
        y = self.model(x.permute(0, 2, 1, 3, 4))[:, :, -1]  # [B, C, S, H, W] -> present frame [B, C, H, W]
        return y + x0[:, -1] if self.cfg.skip_connection else y


def fill_invalid_past(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """[docs/QUIRKS.md #4] For samples with an invalid input frame, overwrite frames 0..v with frame v+1, v = first invalid
    index. x ``[B, S, C, H, W]``, valid ``[B, S]`` bool."""
    if bool(valid.all()):
        return x
    x = x.clone()
    for i in range(x.shape[0]):
        bad = torch.nonzero(~valid[i]).flatten()
        if bad.numel():
            v = int(bad[0])
            if v + 1 < x.shape[1]:
                x[i, : v + 1] = x[i, v + 1].unsqueeze(0)
    return x


class TemporalIdentity(nn.Module):
    """Single-frame model: take the last (present) frame. ``[B, S, C, H, W] -> [B, C, H, W]``."""

    def forward(self, x: torch.Tensor, *args, **kwargs) -> torch.Tensor:
        return x[:, -1]


__all__ = ["Temporal3DConvModel", "TemporalIdentity", "align_past_frames", "causal_conv3d", "invert_rigid"]
