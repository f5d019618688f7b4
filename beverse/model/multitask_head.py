"""Multi-task head (docs/PAPER_TO_CODE.md §4.5): per task, grid sampler -> task encoder -> task decoder.

With ``shared_feature`` (the official alternative, used by the CPU preset) one task encoder runs on the full BEV map
and the per-task grid samplers then re-sample that encoded map for each decoder.
State dict names: ``taskfeat_encoders.{map,3dod,motion | shared}.*`` and ``task_decoders.{map,3dod,motion}.*``.
"""
from __future__ import annotations

from typing import Any

import torch
import torch.nn as nn

from beverse.config import BEVGrid, HeadConfig
from beverse.model.grid_sampler import GridSampler
from beverse.model.heads.detection import CenterHead
from beverse.model.heads.motion import MotionHead
from beverse.model.heads.semantic_map import MapHead
from beverse.model.task_encoder import BevEncode

SHARED = "shared"


class MultiTaskHead(nn.Module):
    def __init__(self, cfg: HeadConfig, source_grid: BEVGrid):
        super().__init__()
        self.cfg = cfg
        self.tasks = cfg.tasks
        enc_names = (SHARED,) if cfg.shared_feature else self.tasks
        self.taskfeat_encoders = nn.ModuleDict({t: BevEncode(cfg.in_channels, cfg.task_encoder) for t in enc_names})
        c = cfg.task_encoder.out_channels
        # the official head registers its decoders in the order 3dod, map, motion (encoders: map, 3dod, motion)
        decoders = nn.ModuleDict()
        if cfg.det is not None:
            decoders["3dod"] = CenterHead(c, cfg.det)
        if cfg.map is not None:
            decoders["map"] = MapHead(c, cfg.map)
        if cfg.motion is not None:
            decoders["motion"] = MotionHead(c, cfg.motion)
        self.task_decoders = decoders
        self.grid_sampler = GridSampler(source_grid)

    def default_grids(self) -> dict[str, BEVGrid]:
        """Trained grid of each enabled task."""
        by_task = {"map": self.cfg.map, "3dod": self.cfg.det, "motion": self.cfg.motion}
        return {t: by_task[t].grid for t in self.tasks}

    def encode_shared(self, present: torch.Tensor) -> torch.Tensor | None:
        """Shared-feature variant: encode the full BEV map once ``[B, C, H, W] -> [B, C', H, W]``; else None."""
        return self.taskfeat_encoders[SHARED](present) if self.cfg.shared_feature else None

    def task_feature(self, task: str, present: torch.Tensor, shared: torch.Tensor | None, grid: BEVGrid) -> torch.Tensor:
        """The decoder input of one task on ``grid``: ``[B, C', H_t, W_t]``.

        Official order: grid sampler then task encoder; shared variant: sample the already-encoded map.
        """
        if self.cfg.shared_feature:
            assert shared is not None, "shared_feature head needs encode_shared() output"
            return self.grid_sampler(shared, grid)
        return self.taskfeat_encoders[task](self.grid_sampler(present, grid))

    def decode(self, task: str, feature: torch.Tensor, **motion_kwargs: Any) -> Any:
        """Run one task decoder: '3dod' -> list of per-group dicts, 'map' -> logits, 'motion' -> dict."""
        if task == "motion":
            return self.task_decoders[task](feature, **motion_kwargs)
        return self.task_decoders[task](feature)

    def forward(self, present: torch.Tensor, grids: dict[str, BEVGrid] | None = None,
                **motion_kwargs: Any) -> dict[str, Any]:
        grids = {**self.default_grids(), **(grids or {})}
        shared = self.encode_shared(present)
        return {t: self.decode(t, self.task_feature(t, present, shared, grids[t]), **(motion_kwargs if t == "motion" else {}))
                for t in self.tasks}
