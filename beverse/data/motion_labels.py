"""A batch's motion labels in the present frame (docs/PAPER_TO_CODE.md §7.6): the one place training (augmented)
and evaluation (un-augmented) get their motion targets from."""
from __future__ import annotations

from typing import Any, Mapping

import torch

from beverse.batch import AUG_TRANSFORM, FUTURE_EGOMOTIONS, RAW_MOTION_KEYS
from beverse.config import BEVerseConfig
from beverse.data.labels import align_motion_labels


def aligned_motion_labels(batch: Mapping[str, Any], cfg: BEVerseConfig, augmented: bool = True
                          ) -> dict[str, torch.Tensor]:
    """The batch's raw motion labels (``motion_segmentation / motion_instance / instance_centerness /
    instance_offset / instance_flow``, ``[B, T, ...]`` on the motion grid) warped into the present frame, keyed as
    in the batch; ``{}`` when the batch has none or the config no motion head.

    ``augmented``: conjugate by the batch's ``aug_transform`` (training); evaluation targets use the identity.
    """
    raw = {k: batch[k] for k in RAW_MOTION_KEYS if k in batch}
    if not raw or cfg.head.motion is None:
        return {}
    aug = batch.get(AUG_TRANSFORM) if augmented else None
    return align_motion_labels(raw, batch[FUTURE_EGOMOTIONS], aug, cfg.head.motion.grid)
