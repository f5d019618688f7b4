"""The batch contract between the data layer and the model: its keys, ``collate``, ``to_device`` and the camera
geometry of a batch. Every producer (``beverse.data.dataset``) and consumer (the model, ``beverse.train``,
``beverse.evaluate``, the studio) names batch entries through the constants here.

Shapes (B batch, S input frames, N = 6 cameras, T = S + n_future frames of ego motion):

* model inputs: ``imgs [B, S, N, 3, H, W]`` (ImageNet-normalised), calibration ``rots [B, S, N, 3, 3]``
  (camera -> ego rotation), ``trans [B, S, N, 3]`` (camera position in the ego frame, m), ``intrins [B, S, N, 3, 3]``,
  ``post_rots [B, S, N, 3, 3]`` / ``post_trans [B, S, N, 3]`` (image-view augmentation), ``future_egomotions
  [B, T, 6]`` (frame k -> k+1 ego motion: translation m, rotation rad), ``img_is_valid [B, T]`` bool,
  ``aug_transform [B, 4, 4]`` (BEV augmentation, present ego frame);
* labels: ``gt_boxes`` / ``gt_labels`` (lists of B tensors ``[n_i, 9]`` / ``[n_i]``, present ego frame),
  ``semantic_indices [B, H_map, W_map]``, raw motion labels ``motion_segmentation / motion_instance /
  instance_centerness / instance_offset / instance_flow [B, T, (k,) H_mot, W_mot]`` (each frame in its own ego frame),
  optional ``gt_depth [B, N, fH, fW]``;
* bookkeeping: ``meta`` (list of B dicts), ``has_invalid_frame [B]`` bool.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch

from beverse.model.view_transformer import CameraGeometry

IMGS = "imgs"
ROTS, TRANS, INTRINS, POST_ROTS, POST_TRANS = "rots", "trans", "intrins", "post_rots", "post_trans"
CALIBRATION_KEYS: tuple[str, ...] = (ROTS, TRANS, INTRINS, POST_ROTS, POST_TRANS)
"""In the order of :class:`CameraGeometry`'s fields."""
FUTURE_EGOMOTIONS, IMG_IS_VALID, AUG_TRANSFORM = "future_egomotions", "img_is_valid", "aug_transform"
GT_BOXES, GT_LABELS, SEMANTIC_INDICES, GT_DEPTH = "gt_boxes", "gt_labels", "semantic_indices", "gt_depth"
MOTION_SEGMENTATION, MOTION_INSTANCE = "motion_segmentation", "motion_instance"
INSTANCE_CENTERNESS, INSTANCE_OFFSET, INSTANCE_FLOW = "instance_centerness", "instance_offset", "instance_flow"
RAW_MOTION_KEYS: tuple[str, ...] = (MOTION_SEGMENTATION, MOTION_INSTANCE, INSTANCE_CENTERNESS, INSTANCE_OFFSET,
                                    INSTANCE_FLOW)
META, HAS_INVALID_FRAME = "meta", "has_invalid_frame"

STACKED_KEYS: tuple[str, ...] = (IMGS, *CALIBRATION_KEYS, FUTURE_EGOMOTIONS, IMG_IS_VALID, AUG_TRANSFORM,
                                 SEMANTIC_INDICES, *RAW_MOTION_KEYS, GT_DEPTH)
"""Item tensors that :func:`collate` stacks on a new dim 0 (those present in the items)."""
LISTED_KEYS: tuple[str, ...] = (GT_BOXES, GT_LABELS, META)
"""Item entries that :func:`collate` keeps as lists (variable sizes)."""


def collate(items: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Batch dataset items: :data:`STACKED_KEYS` stacked on a new dim 0, ``has_invalid_frame`` -> ``[B]`` bool,
    :data:`LISTED_KEYS` as lists."""
    if not items:
        raise ValueError("collate needs at least one item")
    batch: dict[str, Any] = {k: torch.stack([it[k] for it in items]) for k in STACKED_KEYS if k in items[0]}
    batch[HAS_INVALID_FRAME] = torch.tensor([bool(it[HAS_INVALID_FRAME]) for it in items], dtype=torch.bool)
    for k in LISTED_KEYS:
        batch[k] = [it[k] for it in items]
    return batch


def to_device(obj: Any, device: torch.device | str) -> Any:
    """Every tensor of a (nested) batch moved to ``device`` (other values as they are)."""
    if isinstance(obj, torch.Tensor):
        return obj.to(device, non_blocking=True)
    if isinstance(obj, Mapping):
        return {k: to_device(v, device) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_device(v, device) for v in obj)
    return obj


def camera_geometry(batch: Mapping[str, torch.Tensor]) -> CameraGeometry:
    """Calibration tensors of a batch (leading dims ``[B, S, N]``) as a :class:`CameraGeometry`."""
    return CameraGeometry(*(batch[k] for k in CALIBRATION_KEYS))
