"""Motion decoder: BEVerse IterativeFlow (multi-frame) and the single-frame MotionHead (docs/PAPER_TO_CODE.md §1.6, §4.8, §6.4).

Instance post-processing and the losses live elsewhere; this module produces the raw per-frame maps.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from beverse.config import MotionHeadConfig
from beverse.model.heads.distributions import DistributionModule
from beverse.model.heads.future_prediction import FuturePrediction, ResFuturePrediction
from beverse.model.layers import conv_bn_relu_head

SEGMENTATION = "segmentation"
INSTANCE_CENTER = "instance_center"
INSTANCE_OFFSET = "instance_offset"
INSTANCE_FLOW = "instance_flow"
PRESENT_MU, PRESENT_LOG_SIGMA = "present_mu", "present_log_sigma"
FUTURE_MU, FUTURE_LOG_SIGMA = "future_mu", "future_log_sigma"

SINGLE_FRAME_TASKS: tuple[tuple[str, int], ...] = ((SEGMENTATION, 2), (INSTANCE_CENTER, 1), (INSTANCE_OFFSET, 2))
MULTI_FRAME_TASKS: tuple[tuple[str, int], ...] = SINGLE_FRAME_TASKS + ((INSTANCE_FLOW, 2),)
FUTURE_LABEL_DIM = 6
"""Label channels per future frame fed to the future distribution: seg, centerness, offset (2), flow (2)."""
CENTER_INIT_BIAS = -2.19

ITERATIVE_FLOW = "iterative_flow"
FIERY = "fiery"


class MotionHead(nn.Module):
    """Motion decoder ``[B, C, H, W] -> dict of [B, T, k, H, W]`` with ``T = 1 + cfg.n_future``.

    * ``task_heads.{segmentation 2, instance_center 1, instance_offset 2, instance_flow 2}``: Conv3x3(C -> C) - BN -
      ReLU - Conv1x1(C -> k), shared over frames (no ``instance_flow`` when ``n_future == 0``).
    * ``n_future > 0`` (IterativeFlow): ``present_distribution`` (in C) and ``future_distribution``
      (in C + 6 n_future) spatial Gaussians at 1/4 resolution, and ``future_prediction``
      (:class:`ResFuturePrediction` for ``"iterative_flow"``, :class:`FuturePrediction` for ``"fiery"``).

    Tiny IterativeFlow (C 256, latent 32, 4 future): 8,140,021 parameters. PyTorch default init except
    ``offset_pred`` (as in the official run, docs/QUIRKS.md #20); :meth:`init_center_bias` gives the intended -2.19.
    """

    def __init__(self, in_channels: int, cfg: MotionHeadConfig) -> None:
        super().__init__()
        self.n_future = cfg.n_future
        self.latent_dim = cfg.latent_dim
        tasks = MULTI_FRAME_TASKS if cfg.n_future > 0 else SINGLE_FRAME_TASKS
        self.task_heads = nn.ModuleDict({key: conv_bn_relu_head(in_channels, in_channels, k) for key, k in tasks})
        if cfg.n_future == 0:
            return
        self.present_distribution = DistributionModule(in_channels, cfg.latent_dim)
        self.future_distribution = DistributionModule(in_channels + FUTURE_LABEL_DIM * cfg.n_future, cfg.latent_dim)
        if cfg.future_predictor == ITERATIVE_FLOW:
            self.future_prediction: nn.Module = ResFuturePrediction(
                in_channels, cfg.latent_dim, cfg.n_future, n_gru_blocks=cfg.n_gru_blocks)
        elif cfg.future_predictor == FIERY:
            self.future_prediction = FuturePrediction(
                in_channels, cfg.latent_dim, cfg.n_future, n_gru_blocks=cfg.n_gru_blocks)
        else:
            raise ValueError(f"unknown future_predictor {cfg.future_predictor!r}; use {ITERATIVE_FLOW!r} or {FIERY!r}")

    @torch.no_grad()
    def init_center_bias(self, value: float = CENTER_INIT_BIAS) -> None:
        """Set the final bias of the centerness head (intended FIERY/BEVerse init, for training from scratch)."""
        self.task_heads[INSTANCE_CENTER][-1].bias.fill_(value)

    def apply_task_heads(self, states: torch.Tensor) -> dict[str, torch.Tensor]:
        """``states [B, T, C, H, W] -> {key: [B, T, k, H, W]}``, heads shared over frames."""
        batch, frames = states.shape[:2]
        flat = states.flatten(0, 1)
        out = {}
        for key, head in self.task_heads.items():
            y = head(flat)
            out[key] = y.view(batch, frames, *y.shape[1:])
        return out

    def distribution_forward(self, present: torch.Tensor, future_distribution_inputs: torch.Tensor | None,
                             noise: torch.Tensor | None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Latent sample ``[B, L, h, w]`` (h, w = 1/4 of the BEV, ceil) and the distribution parameters.

        Training with labels: z = mu_future + exp(log_sigma_future) * noise (noise ~ N(0, 1) unless given), and the
        dict holds present/future mu and log_sigma. Otherwise the present distribution is used, with zero noise at
        inference (z = mu_present, docs/QUIRKS.md #10) and N(0, 1) noise in training; the dict is then empty.
        """
        present_mu, present_log_sigma = self.present_distribution(present)
        distributions: dict[str, torch.Tensor] = {}
        mu, log_sigma = present_mu, present_log_sigma
        if self.training and future_distribution_inputs is not None:
            labels = future_distribution_inputs
            if labels.dim() == 5:
                labels = labels.flatten(1, 2)
            expected = FUTURE_LABEL_DIM * self.n_future
            if labels.shape[1] != expected:
                raise ValueError(f"future_distribution_inputs has {labels.shape[1]} channels, expected {expected}")
            mu, log_sigma = self.future_distribution(torch.cat([present, labels.to(present.dtype)], dim=1))
            distributions = {PRESENT_MU: present_mu, PRESENT_LOG_SIGMA: present_log_sigma,
                             FUTURE_MU: mu, FUTURE_LOG_SIGMA: log_sigma}
        if noise is None:
            if not self.training:
                return mu, distributions
            # drawn in the standard layout: one seed gives one sample whatever the activations' memory format
            noise = torch.randn(mu.shape, dtype=mu.dtype, device=mu.device)
        return mu + torch.exp(log_sigma) * noise, distributions

    def forward(self, x: torch.Tensor, future_distribution_inputs: torch.Tensor | None = None,
                noise: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """``x [B, C, H, W]`` (present state), optional future labels ``[B, 6 n_future, H, W]`` (or
        ``[B, n_future, 6, H, W]``) and ``noise [B, L, h, w]`` ->

        segmentation [B, T, 2, H, W], instance_center [B, T, 1, H, W] (logits), instance_offset [B, T, 2, H, W],
        instance_flow [B, T, 2, H, W] (multi-frame only), plus present/future mu/log_sigma [B, L, h, w] in training
        when labels are given.
        """
        if self.n_future == 0:
            return self.apply_task_heads(x.unsqueeze(1))
        sample, distributions = self.distribution_forward(x, future_distribution_inputs, noise)
        latent = F.interpolate(sample, size=x.shape[-2:], mode="bilinear", align_corners=False)
        future_states = self.future_prediction(latent, x)
        states = torch.cat([x.unsqueeze(1), future_states], dim=1)
        return {**self.apply_task_heads(states), **distributions}
