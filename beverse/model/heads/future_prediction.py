"""Future predictors of the motion decoder: BEVerse's iterative flow (ResFuturePrediction) and FIERY's ConvGRU.

Both map (latent ``Z [B, L, H, W]``, present state ``P [B, C, H, W]``) to the future states
``[B, n_future, C, H, W]`` (t+1 ... t+n_future); the motion head stacks ``P`` in front of them.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from beverse.model.layers import Bottleneck, ConvBlock

OFFSET_PRED_INIT_STD = 0.02
GRU_BIAS_INIT = 0.0
FIERY_RES_LAYERS = 3
"""Bottlenecks after each ConvGRU in FIERY's predictor (FIERY's ``n_res_layers`` default; not in the config)."""


def warp_with_flow(x: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Backward-warp ``x [B, C, H, W]`` by a pixel flow ``flow [B, 2, H, W]`` (channel 0 = x/col, 1 = y/row).

    ``out[b, :, i, j] = x[b, :, i + flow[b, 1, i, j], j + flow[b, 0, i, j]]``, bilinear, zero outside
    (normalised as ``2 p / (size - 1) - 1`` with align_corners=True, docs/PAPER_TO_CODE.md §4.8 step 3).
    """
    _, _, height, width = x.shape
    rows = torch.arange(height, dtype=flow.dtype, device=flow.device).view(1, height, 1)
    cols = torch.arange(width, dtype=flow.dtype, device=flow.device).view(1, 1, width)
    grid_x = (cols + flow[:, 0]) * (2.0 / max(width - 1, 1)) - 1.0
    grid_y = (rows + flow[:, 1]) * (2.0 / max(height - 1, 1)) - 1.0
    grid = torch.stack([grid_x, grid_y], dim=-1)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


class ConvGRUCell(nn.Module):
    """FIERY spatial ConvGRU cell, one step: ``(x [B, Cx, H, W], h [B, Ch, H, W]) -> h' [B, Ch, H, W]``.

    u = sigmoid(conv_update([x, h])), r = sigmoid(conv_reset([x, h])) (3x3, bias, gate bias offset 0);
    h~ = conv_state_tilde([x, (1 - r) * h]) (ConvBlock 3x3); h' = (1 - u) * h + u * h~.
    The two gate convs run as one convolution with concatenated weights (same parameters and keys).
    """

    def __init__(self, input_size: int, hidden_size: int, gru_bias_init: float = GRU_BIAS_INIT) -> None:
        super().__init__()
        self.hidden_size = hidden_size
        self.gru_bias_init = gru_bias_init
        self.conv_update = nn.Conv2d(input_size + hidden_size, hidden_size, 3, padding=1)
        self.conv_reset = nn.Conv2d(input_size + hidden_size, hidden_size, 3, padding=1)
        self.conv_state_tilde = ConvBlock(input_size + hidden_size, hidden_size, 3)

    def forward(self, x: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        weight = torch.cat([self.conv_update.weight, self.conv_reset.weight])
        bias = torch.cat([self.conv_update.bias, self.conv_reset.bias])
        gates = F.conv2d(torch.cat([x, state], dim=1), weight, bias, padding=1)
        update, reset = torch.sigmoid(gates + self.gru_bias_init).split(self.hidden_size, dim=1)
        state_tilde = self.conv_state_tilde(torch.cat([x, (1.0 - reset) * state], dim=1))
        return (1.0 - update) * state + update * state_tilde


class ResFuturePrediction(nn.Module):
    """BEVerse iterative-flow future predictor (docs/PAPER_TO_CODE.md §4.8, docs/QUIRKS.md #9, #10).

    Per step n = 1..n_future, with ``s_0 = P``:
    flow = offset_pred(offset_conv([Z, s])) (latent first); warped = warp_with_flow(s, flow);
    g = gru_cells([warped, Z], hidden = s) (state first; hidden = the *unwarped* s);
    s_n = spatial_conv(g). ``s_n`` is output, and the next step uses it detached (``detach_state``).
    Keys: ``offset_conv``, ``offset_pred`` (init N(0, 0.02), bias 0), ``gru_cells.{k}``, ``spatial_conv``.
    ``forward(latent [B, L, H, W], state [B, C, H, W]) -> [B, n_future, C, H, W]``.
    """

    def __init__(self, in_channels: int, latent_dim: int, n_future: int, n_gru_blocks: int = 1,
                 detach_state: bool = True, flow_warp: bool = True) -> None:
        super().__init__()
        self.n_future = n_future
        self.detach_state = detach_state
        self.flow_warp = flow_warp
        if flow_warp:
            self.offset_conv = ConvBlock(in_channels + latent_dim, in_channels + latent_dim, 3)
            self.offset_pred = nn.Conv2d(in_channels + latent_dim, 2, kernel_size=1)
            nn.init.normal_(self.offset_pred.weight, mean=0.0, std=OFFSET_PRED_INIT_STD)
            nn.init.zeros_(self.offset_pred.bias)
        self.gru_cells = nn.ModuleList(
            ConvGRUCell(in_channels + latent_dim if k == 0 else in_channels, in_channels) for k in range(n_gru_blocks)
        )
        self.spatial_conv = ConvBlock(in_channels, in_channels, 3)

    def predict_flow(self, latent: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """``(Z [B, L, H, W], s [B, C, H, W]) -> flow [B, 2, H, W]`` in pixels (x, y)."""
        return self.offset_pred(self.offset_conv(torch.cat([latent, state], dim=1)))

    def forward(self, latent: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        future_states = []
        for _ in range(self.n_future):
            moved = warp_with_flow(state, self.predict_flow(latent, state)) if self.flow_warp else state
            x = torch.cat([moved, latent], dim=1)
            for cell in self.gru_cells:
                x = cell(x, state)
            new_state = self.spatial_conv(x)
            future_states.append(new_state)
            state = new_state.detach() if self.detach_state else new_state
        return torch.stack(future_states, dim=1)


class FuturePrediction(nn.Module):
    """FIERY's original future predictor (ablation alternative; its keys are not in the official checkpoint).

    ``n_gru_blocks`` stacks of [ConvGRU over time, ``FIERY_RES_LAYERS`` residual Bottlenecks per frame]. The first
    GRU receives the latent broadcast as its input at every step and the present state as initial hidden state;
    later GRUs receive the previous stack's sequence, again starting from the present state. No flow warp, no detach.
    Keys: ``spatial_grus.{i}.*`` (ConvGRUCell), ``res_blocks.{i}.{j}.*`` (Bottleneck).
    ``forward(latent [B, L, H, W], state [B, C, H, W]) -> [B, n_future, C, H, W]``.
    """

    def __init__(self, in_channels: int, latent_dim: int, n_future: int, n_gru_blocks: int = 1,
                 n_res_layers: int = FIERY_RES_LAYERS) -> None:
        super().__init__()
        self.n_future = n_future
        self.spatial_grus = nn.ModuleList(
            ConvGRUCell(latent_dim if i == 0 else in_channels, in_channels) for i in range(n_gru_blocks)
        )
        self.res_blocks = nn.ModuleList(
            nn.Sequential(*[Bottleneck(in_channels) for _ in range(n_res_layers)]) for _ in range(n_gru_blocks)
        )

    def forward(self, latent: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        inputs = [latent] * self.n_future
        for gru, res in zip(self.spatial_grus, self.res_blocks):
            hidden, outputs = state, []
            for x in inputs:
                hidden = gru(x, hidden)
                outputs.append(hidden)
            inputs = list(res(torch.cat(outputs, dim=0)).chunk(self.n_future, dim=0))
        return torch.stack(inputs, dim=1)
