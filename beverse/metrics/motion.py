"""Future instance metrics (docs/PAPER_TO_CODE.md §9.3): vehicle IoU and video panoptic quality (VPQ) on two ranges.

Ranges are square crops applied as the same kind of slice on rows and cols of the motion grid: the central
``crop_m`` metres ('30x30': pixels 70..129 of the official 200-px, 0.5 m grid) and the full grid ('100x100').
"""
from __future__ import annotations

import torch

from beverse.config import BEVGrid
from beverse.metrics.map_iou import IntersectionOverUnion

__all__ = ["central_slice", "evaluation_ranges", "segment_iou", "PanopticMetric", "MotionMetrics"]

VEHICLE: int = 1
IOU_MATCH: float = 0.5
CENTRE_CROP_M: float = 30.0


def central_slice(n_cells: int, step: float, extent_m: float) -> slice:
    """Slice of the central ``extent_m`` metres of an axis of ``n_cells`` cells of size ``step``."""
    n = min(n_cells, int(round(extent_m / step)))
    start = (n_cells - n) // 2
    return slice(start, start + n)


def _range_name(extent_x: float, extent_y: float) -> str:
    return f"{extent_x:g}x{extent_y:g}"


def evaluation_ranges(grid: BEVGrid, crop_m: float = CENTRE_CROP_M) -> dict[str, tuple[slice, slice]]:
    """{name: (row slice, col slice)}: the central ``crop_m`` square and the full grid."""
    h, w = grid.shape
    full_x = grid.xbound[1] - grid.xbound[0]
    full_y = grid.ybound[1] - grid.ybound[0]
    return {
        _range_name(crop_m, crop_m): (central_slice(h, grid.ybound[2], crop_m),
                                      central_slice(w, grid.xbound[2], crop_m)),
        _range_name(full_x, full_y): (slice(0, h), slice(0, w)),
    }


def segment_iou(intersection: torch.Tensor, union: torch.Tensor) -> torch.Tensor:
    """IoU of pixel counts as FIERY's official metric computes it: float32 ``(i + 1e-9) / (u + 1e-9)`` where
    ``u > 0``, else 0 (so ``1 / 2`` gives exactly 0.5, which does not pass the ``> 0.5`` match)."""
    i32, u32 = intersection.to(torch.float32), union.to(torch.float32)
    return torch.where(union > 0, (i32 + 1e-9) / (u32 + 1e-9), torch.zeros_like(i32))


class PanopticMetric:
    """Video panoptic quality with classes {0 background (stuff), 1 vehicle (thing)} (docs/PAPER_TO_CODE.md §9.3).

    Per frame, segments are the background and each instance id; a GT and a predicted segment match when their
    IoU > 0.5 and their classes agree. The IoU is computed exactly as FIERY's official ``PanopticMetric``: in
    float32, ``(intersection + 1e-9) / (union + 1e-9)``. In float32 ``1 + 1e-9 == 1`` (the epsilon is below half an
    ulp of any count >= 1), so an exact one-half IoU stays 0.5 and does **not** match (it would in float64, where
    ``(1 + 1e-9) / (2 + 1e-9) > 0.5``); on a coarse motion grid such ties are common. The matched segments' float32
    IoUs are summed in float64 (the official sums in float32: the decisions and per-segment values are identical,
    the sum differs by float32 rounding only). Within a sequence a vehicle match whose GT instance was previously matched
    to a different predicted id counts one FP and one FN (and the mapping is updated) instead of a TP. Unmatched GT
    instances are FN, unmatched predicted instances (all of which overlap non-void GT here) are FP.
    PQ = sum IoU / max(TP + FP/2 + FN/2, 1), SQ = sum IoU / max(TP, 1), RQ = TP / max(TP + FP/2 + FN/2, 1).
    """

    n_classes = 2

    def __init__(self, temporally_consistent: bool = True) -> None:
        self.temporally_consistent = temporally_consistent
        self.reset()

    def reset(self) -> None:
        z = lambda: torch.zeros(self.n_classes, dtype=torch.float64)  # noqa: E731
        self.iou, self.tp, self.fp, self.fn = z(), z(), z(), z()

    def merge(self, other: "PanopticMetric") -> None:
        """Add the sums of ``other`` (another process's samples; every sample is scored on its own)."""
        self.iou += other.iou
        self.tp += other.tp
        self.fp += other.fp
        self.fn += other.fn

    def update(self, pred_instance: torch.Tensor, gt_instance: torch.Tensor) -> None:
        """``[B, T, H, W]`` instance ids (0 = background); each sample is one sequence."""
        if pred_instance.shape != gt_instance.shape:
            raise ValueError(f"shape mismatch {tuple(pred_instance.shape)} vs {tuple(gt_instance.shape)}")
        pred = pred_instance.detach().long().cpu()
        gt = gt_instance.detach().long().cpu()
        for b in range(gt.shape[0]):
            mapping: dict[int, int] = {}
            for t in range(gt.shape[1]):
                self._frame(pred[b, t], gt[b, t], mapping)

    def _frame(self, pred: torch.Tensor, gt: torch.Tensor, mapping: dict[int, int]) -> None:
        p, g = pred.reshape(-1), gt.reshape(-1)
        n = int(max(p.max(), g.max())) + 1  # segment 0 = background, i = instance i
        conf = torch.bincount(g * n + p, minlength=n * n).reshape(n, n)  # [gt, pred] pixel counts (int64)
        union = conf.sum(0, keepdim=True) + conf.sum(1, keepdim=True) - conf
        iou = segment_iou(conf, union)
        gt_present = conf.sum(1) > 0
        pred_present = conf.sum(0) > 0
        cls = torch.ones(n, dtype=torch.long)
        cls[0] = 0
        matches = (iou > IOU_MATCH) & (cls[:, None] == cls[None, :]) & gt_present[:, None] & pred_present[None, :]
        matched_gt, matched_pred = set(), set()
        for gi, pi in torch.nonzero(matches).tolist():
            c = int(cls[gi])
            if c == VEHICLE:
                matched_gt.add(gi)
                matched_pred.add(pi)
                if self.temporally_consistent and gi in mapping and mapping[gi] != pi:
                    self.fn[c] += 1
                    self.fp[c] += 1
                    mapping[gi] = pi
                    continue
                mapping[gi] = pi
            self.tp[c] += 1
            self.iou[c] += float(iou[gi, pi])
        for gi in range(1, n):
            if gt_present[gi] and gi not in matched_gt:
                self.fn[VEHICLE] += 1
        for pi in range(1, n):
            if pred_present[pi] and pi not in matched_pred:
                self.fp[VEHICLE] += 1

    def compute(self) -> dict[str, torch.Tensor]:
        """Per-class pq, sq, rq ``[2]`` in [0, 1]."""
        denom = (self.tp + self.fp / 2 + self.fn / 2).clamp(min=1)
        return {"pq": self.iou / denom, "sq": self.iou / self.tp.clamp(min=1), "rq": self.tp / denom}


class MotionMetrics:
    """Vehicle IoU and VPQ on every evaluation range of a motion grid, accumulated over samples."""

    def __init__(self, grid: BEVGrid, crop_m: float = CENTRE_CROP_M) -> None:
        self.ranges = evaluation_ranges(grid, crop_m)
        self.iou = {k: IntersectionOverUnion(2) for k in self.ranges}
        self.panoptic = {k: PanopticMetric() for k in self.ranges}

    def reset(self) -> None:
        for k in self.ranges:
            self.iou[k].reset()
            self.panoptic[k].reset()

    def merge(self, other: "MotionMetrics") -> None:
        for k in self.ranges:
            self.iou[k].merge(other.iou[k])
            self.panoptic[k].merge(other.panoptic[k])

    def update(self, pred_segmentation: torch.Tensor, gt_segmentation: torch.Tensor, pred_instance: torch.Tensor,
               gt_instance: torch.Tensor, sample_valid: torch.Tensor | None = None) -> None:
        """Accumulate a batch.

        Args:
            pred_segmentation, gt_segmentation: ``[B, T, H, W]`` or ``[B, T, 1, H, W]`` class ids (0/1).
            pred_instance, gt_instance: ``[B, T, H, W]`` ids (predictions temporally consistent).
            sample_valid: ``[B]`` bool; only these samples are evaluated (official: all 7 frames valid).
        """
        if pred_segmentation.dim() == 5:
            pred_segmentation = pred_segmentation[:, :, 0]
        if gt_segmentation.dim() == 5:
            gt_segmentation = gt_segmentation[:, :, 0]
        if sample_valid is not None:
            keep = sample_valid.bool().cpu()
            pred_segmentation, gt_segmentation = pred_segmentation.cpu()[keep], gt_segmentation.cpu()[keep]
            pred_instance, gt_instance = pred_instance.cpu()[keep], gt_instance.cpu()[keep]
        if gt_instance.shape[0] == 0:
            return
        for k, (rows, cols) in self.ranges.items():
            self.iou[k].update(pred_segmentation[..., rows, cols], gt_segmentation[..., rows, cols])
            self.panoptic[k].update(pred_instance[..., rows, cols], gt_instance[..., rows, cols])

    def compute(self) -> dict[str, dict[str, float]]:
        """{range: {"iou", "vpq", "sq", "rq"}} for the vehicle class, in percent."""
        out = {}
        for k in self.ranges:
            pan = self.panoptic[k].compute()
            out[k] = {"iou": float(self.iou[k].compute()[VEHICLE]) * 100.0,
                      "vpq": float(pan["pq"][VEHICLE]) * 100.0,
                      "sq": float(pan["sq"][VEHICLE]) * 100.0,
                      "rq": float(pan["rq"][VEHICLE]) * 100.0}
        return out
