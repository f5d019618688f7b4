"""BEVerse (paper Figure 2): image-view encoder -> view transformer -> spatio-temporal BEV encoder ->
multi-task head (grid samplers, task encoders, decoders).

The forward can stop after any stage and returns every intermediate result in a :class:`StageOutputs`, so callers
(the studio) can cache stages and re-run from any of them.

Attribute names follow the official checkpoint (``img_backbone``, ``img_neck``, ``transformer``,
``temporal_model``, ``pts_bbox_head``) so official state dicts load strictly.
"""
from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn as nn

from beverse.batch import AUG_TRANSFORM, FUTURE_EGOMOTIONS, IMG_IS_VALID, IMGS, camera_geometry
from beverse.config import BEVerseConfig, BEVGrid
from beverse.model.image_encoder import FPN_LSS, build_backbone
from beverse.model.multitask_head import MultiTaskHead
from beverse.model.temporal import Temporal3DConvModel, TemporalIdentity
from beverse.model.view_transformer import CameraGeometry, TransformerLSS


class Stage(enum.IntEnum):
    """Stages of the forward, in order; ``stop_after`` takes one of these."""

    IMAGE_FEATURES = 1  # image-view encoder output per camera and frame
    LIFT = 2  # depth distributions + context per pixel
    BEV_FRAMES = 3  # per-frame BEV maps (each in its own ego frame)
    PRESENT_BEV = 4  # spatio-temporal fusion in the present ego frame
    TASK_FEATURES = 5  # per-task grid-sampled (and encoded) BEV
    HEADS = 6  # decoder outputs


@dataclass
class StageOutputs:
    """Intermediate results of one forward. Shapes (B batch, S frames, N cameras):

    image_features ``[B, S, N, C_neck, fH, fW]``; depth ``[B, S, N, D, fH, fW]``; context ``[B, S, N, C, fH, fW]``;
    bev_frames ``[B, S, C, H, W]``; present_bev ``[B, C, H, W]``; shared_feature ``[B, C', H, W]`` (shared head);
    task_features ``{task: [B, C', H_t, W_t]}``; outputs ``{task: decoder output}``; timings in seconds per stage.
    """

    image_features: torch.Tensor | None = None
    depth: torch.Tensor | None = None
    context: torch.Tensor | None = None
    bev_frames: torch.Tensor | None = None
    present_bev: torch.Tensor | None = None
    shared_feature: torch.Tensor | None = None
    task_features: dict[str, torch.Tensor] = field(default_factory=dict)
    outputs: dict[str, Any] = field(default_factory=dict)
    grids: dict[str, BEVGrid] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


class _Timer:
    def __init__(self, timings: dict[str, float], name: str):
        self.timings, self.name = timings, name

    def __enter__(self):
        self.t0 = time.perf_counter()

    def __exit__(self, *exc):
        self.timings[self.name] = self.timings.get(self.name, 0.0) + time.perf_counter() - self.t0


class BEVerse(nn.Module):
    def __init__(self, cfg: BEVerseConfig):
        super().__init__()
        self.cfg = cfg
        ie, vt = cfg.image_encoder, cfg.view_transformer
        self.img_backbone = build_backbone(ie.backbone)
        self.img_neck = FPN_LSS(sum(self.img_backbone.out_channels), ie.neck_channels)
        self.transformer = TransformerLSS(ie.neck_channels, ie.image_size, vt)
        if cfg.temporal.receptive_field > 1:
            self.temporal_model: nn.Module = Temporal3DConvModel(vt.context_channels, vt.grid, cfg.temporal)
        else:
            self.temporal_model = TemporalIdentity()
        self.pts_bbox_head = MultiTaskHead(cfg.head, vt.grid)
        self.past_frames_grad = True
        """Training only: ``False`` encodes the past frames' images without autograd (their BEV still reaches the
        temporal model; the image encoder learns from the present frame), as BEVDet4D-style trainers do to save
        about two thirds of the image encoder's backward. Inference is unaffected."""

    # ---- stages (paper names) -------------------------------------------------------------------------------
    def image_view_encoder(self, imgs: torch.Tensor) -> torch.Tensor:
        """``[..., 3, H, W]`` normalised images -> ``[..., C_neck, H/16, W/16]`` (Swin/ResNet + FPN_LSS)."""
        lead = imgs.shape[:-3]
        x = imgs.reshape(-1, *imgs.shape[-3:])
        x = self.img_neck(self.img_backbone(x))
        return x.view(*lead, *x.shape[1:])

    def lift(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Depth net: ``[..., C_neck, fH, fW]`` -> depth ``[..., D, fH, fW]`` (softmax), context ``[..., C, fH, fW]``."""
        return self.transformer.lift(features)

    def splat(self, depth: torch.Tensor, context: torch.Tensor, cams: CameraGeometry) -> torch.Tensor:
        """Pool lifted frustums into BEV: depth ``[B, S, N, D, fH, fW]`` -> ``[B, S, C, H, W]`` (own ego frames)."""
        b, s = depth.shape[:2]
        bev = self.transformer.splat(depth.flatten(0, 1), context.flatten(0, 1), cams.flatten_frames())
        return bev.view(b, s, *bev.shape[1:])

    def spatio_temporal(self, bev_frames: torch.Tensor, future_egomotions: torch.Tensor,
                        img_is_valid: torch.Tensor | None = None, aug_transform: torch.Tensor | None = None,
                        align: bool = True, temporal: bool = True) -> torch.Tensor:
        """Align past BEV maps by ego-motion and fuse: ``[B, S, C, H, W] -> [B, C, H, W]`` (present ego frame).

        ``temporal=False`` runs the model on the present frame repeated (the studio's "temporal off" toggle).
        """
        if not temporal:
            bev_frames = bev_frames[:, -1:].expand_as(bev_frames).contiguous()
            future_egomotions = torch.zeros_like(future_egomotions)
        return self.temporal_model(bev_frames, future_egomotions, img_is_valid, aug_transform, align=align)

    # ---- the forward of Figure 2 ----------------------------------------------------------------------------
    def forward(self, batch: dict[str, Any], stop_after: Stage = Stage.HEADS,
                grids: dict[str, BEVGrid] | None = None, motion_kwargs: dict[str, Any] | None = None,
                align: bool = True, temporal: bool = True) -> StageOutputs:
        """Run the stages up to ``stop_after``.

        batch: ``imgs [B, S, N, 3, H, W]``, ``rots/trans/intrins/post_rots/post_trans [B, S, N, ...]``,
        ``future_egomotions [B, F, 6]``, optional ``img_is_valid [B, F]`` and ``aug_transform [B, 4, 4]``.
        grids: per-task grid overrides (runtime grid-sampler ranges / resolutions).
        """
        out = StageOutputs()
        t = out.timings
        imgs = batch[IMGS]
        if imgs.dim() != 6 or tuple(imgs.shape[-3:]) != (3, *self.cfg.image_encoder.image_size):
            raise ValueError(f"imgs must be [B, S, N, 3, {self.cfg.image_encoder.image_size[0]}, "
                             f"{self.cfg.image_encoder.image_size[1]}] for preset {self.cfg.name}, got {tuple(imgs.shape)}")
        with _Timer(t, "image_encoder"):
            if self.training and not self.past_frames_grad and imgs.shape[1] > 1 and torch.is_grad_enabled():
                with torch.no_grad():
                    past = self.image_view_encoder(imgs[:, :-1])
                out.image_features = torch.cat([past, self.image_view_encoder(imgs[:, -1:])], dim=1)
            else:
                out.image_features = self.image_view_encoder(imgs)
        if stop_after <= Stage.IMAGE_FEATURES:
            return out
        with _Timer(t, "view_transformer"):
            out.depth, out.context = self.lift(out.image_features)
            if stop_after <= Stage.LIFT:
                return out
            out.bev_frames = self.splat(out.depth, out.context, camera_geometry(batch))
        if stop_after <= Stage.BEV_FRAMES:
            return out
        with _Timer(t, "temporal"):
            out.present_bev = self.spatio_temporal(out.bev_frames, batch[FUTURE_EGOMOTIONS],
                                                   batch.get(IMG_IS_VALID), batch.get(AUG_TRANSFORM),
                                                   align=align, temporal=temporal)
        if stop_after <= Stage.PRESENT_BEV:
            return out
        self.decode(out, grids, stop_after, motion_kwargs)
        return out

    def decode(self, out: StageOutputs, grids: dict[str, BEVGrid] | None = None, stop_after: Stage = Stage.HEADS,
               motion_kwargs: dict[str, Any] | None = None, tasks: tuple[str, ...] | None = None) -> StageOutputs:
        """Multi-task head from ``out.present_bev``: grid samplers, task encoders, decoders (in place on ``out``).

        ``tasks`` restricts the run to some tasks (a grid change re-runs only that task).
        """
        head = self.pts_bbox_head
        out.grids = {**head.default_grids(), **out.grids, **(grids or {})}
        t = out.timings
        if head.cfg.shared_feature and out.shared_feature is None:
            with _Timer(t, "task_encoder"):
                out.shared_feature = head.encode_shared(out.present_bev)
        for task in tasks or head.tasks:
            with _Timer(t, f"{task}_sampler_encoder"):
                out.task_features[task] = head.task_feature(task, out.present_bev, out.shared_feature, out.grids[task])
            if stop_after <= Stage.TASK_FEATURES:
                continue
            with _Timer(t, f"{task}_decoder"):
                kwargs = (motion_kwargs or {}) if task == "motion" else {}
                out.outputs[task] = head.decode(task, out.task_features[task], **kwargs)
        return out

    # ---- summaries ------------------------------------------------------------------------------------------
    def trainable_parameters(self) -> int:
        """Trainable parameters (the non-trainable frustum excluded, as in the paper)."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)


def build_model(cfg: BEVerseConfig) -> BEVerse:
    return BEVerse(cfg)
