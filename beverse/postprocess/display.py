"""Display-only clean-up of decoded detections for the studio viewers (NOT official, never used by evaluation).

Why (docs/DEMO_MODEL_DEFECTS.md, "duplicates"): the official CenterPoint / BEVerse test config
(:class:`beverse.postprocess.detection.DetTestConfig`) runs NMS per task group, with circle radii and scale-NMS
factors tuned for the official 0.8 m detection cell. On a coarser grid (the ``nano`` preset decodes 1.6 m cells)
the peaks of one object in neighbouring cells survive that NMS, and boxes of two groups on one object (car +
truck) are never compared. ``beverse eval`` keeps the official post-processing; the studio may additionally pass
its decoded boxes through :func:`dedupe_for_display` when :attr:`DisplayDedupConfig.enabled` is set.

Rule (greedy, highest score first, across all classes and groups): a box is dropped when a kept box
- overlaps it with BEV IoU > ``iou_threshold`` (the boxes' real sizes, any class), or
- has the same class and a BEV centre closer than ``same_class_distance`` metres.

Frames: boxes are the 9-vectors of :class:`beverse.postprocess.detection.Detections` (ego frame, metres);
only x, y, x_size, y_size and yaw are read.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from beverse.postprocess.detection import Detections, greedy_keep, pairwise_sq_dist, rotated_overlaps

__all__ = ["DisplayDedupConfig", "DISPLAY_DEDUP_OFF", "dedupe_for_display"]


@dataclass(frozen=True)
class DisplayDedupConfig:
    """Studio-only duplicate removal (off by default; evaluation never reads it).

    ``iou_threshold``: class-agnostic BEV IoU above which the lower-scored box goes.
    ``same_class_distance``: metres; same-class boxes with closer centres are one object (default: a little more
    than the 1.6 m cell of the ``nano`` detection grid, i.e. neighbouring-cell peaks).
    """

    enabled: bool = False
    iou_threshold: float = 0.1
    same_class_distance: float = 1.7


DISPLAY_DEDUP_OFF = DisplayDedupConfig()


def dedupe_for_display(det: Detections, cfg: DisplayDedupConfig) -> Detections:
    """``det`` without display duplicates (module docstring), in descending score order; ``det`` itself when
    ``cfg.enabled`` is False. Boxes ``[N, 9]``, scores ``[N]``, labels ``[N]`` keep their dtypes and device."""
    n = det.scores.shape[0]
    if not cfg.enabled or n < 2:
        return det
    order = torch.argsort(det.scores, descending=True, stable=True)
    boxes = det.boxes[order]
    labels = det.labels[order]
    bev = boxes[:, [0, 1, 3, 4, 6]].to(torch.float64)
    over = rotated_overlaps(bev, cfg.iou_threshold)  # upper triangle, exact IoU only where it can exceed
    close = (pairwise_sq_dist(bev[:, :2]) < cfg.same_class_distance ** 2).cpu().numpy()
    same = (labels[:, None] == labels[None, :]).cpu().numpy()
    dup = over | np.triu(close & same, k=1)
    keep = greedy_keep(dup)
    idx = order[torch.tensor(keep, dtype=torch.long, device=order.device)]
    return Detections(det.boxes[idx], det.scores[idx], det.labels[idx])
